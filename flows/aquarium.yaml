# The aquarium: fish from two sources in one tank, the synthetic dark fish (the default flow's tasks, same
# ids, so a store that ran flows/fish.yaml has them cached) and the synthetic pale koi (the same tasks under
# koi_, the koi's source with synthetic.color: koi). Each source's tasks run once; the aquarium and its
# render take each input as a list, one element per source (a fan-in).
# fishflow run --flow flows/aquarium.yaml
flow: aquarium
tasks:
  - id: source
    run: source
    params: [source, synthetic]
    outputs: [frames, truth, truth_midline, truth_mask, info]
  - id: background
    run: background
    inputs:
      frames: source.frames
    params: [background]
    outputs: [plate]
  - id: segment
    run: segment
    inputs:
      frames: source.frames
      plate: background.plate
    params: [segment, background.samples]
    outputs: [labels, blobs]
  - id: track
    run: track
    inputs:
      labels: segment.labels
      blobs: segment.blobs
      truth: source.truth
      truth_mask: source.truth_mask
    params: [track]
    outputs: [fish, tracks]
  - id: sprites
    run: sprites
    inputs:
      frames: source.frames
      labels: segment.labels
      fish: track.fish
    params: [sprites]
    outputs: [rgba, offset]
  - id: posture
    run: posture
    inputs:
      labels: segment.labels
      fish: track.fish
      frames: source.frames
      truth: source.truth
    params: [posture]
    outputs: [motion, backbone, ctrl, plot_area, plot_mode, contact]
  - id: features
    run: features
    inputs:
      rgba: sprites.rgba
      motion: posture.motion
    params: [features, loops.max_rotation_deg]
    outputs: [x, frames, mean, sq_norms]
  - id: distance_map
    run: distance_map
    inputs:
      x: features.x
      mean: features.mean
      sq_norms: features.sq_norms
      frames: features.frames
      motion: posture.motion
    params: [distance, loops.max_rotation_deg, loops.use_gate, loops.min_length, loops.neighbourhood]
    outputs: [full, gated, gate_order, knn, png_full, png_gated]
  - id: loops
    run: loops
    inputs:
      full: distance_map.full
      gated: distance_map.gated
      gate_order: distance_map.gate_order
      knn: distance_map.knn
      frames: features.frames
      x: features.x
      mean: features.mean
      sq_norms: features.sq_norms
      motion: posture.motion
    params: [loops, distance.filter_m, distance.area_threshold]
    outputs: [loops, plot_map, plot_arrows]
  - id: position_table
    run: position_table
    inputs:
      loops: loops.loops
      motion: posture.motion
    params: [loops.table_max_frames]
    outputs: [table, plot]
  - id: train_model
    run: train_model
    inputs:
      motion: posture.motion
    params: [model, posture.delta]
    outputs: [weights, plot_loss]
  - id: synth_db
    run: synth_db
    inputs:
      rgba: sprites.rgba
      motion: posture.motion
    params: [synth_db]
    outputs: [rgba, table, sheet]
  - id: gateways
    run: gateways
    inputs:
      db: synth_db.rgba
      db_table: synth_db.table
      x: features.x
      frames: features.frames
      motion: posture.motion
    params: [gateways, features, loops.max_rotation_deg]
    outputs: [table]
  - id: graph
    run: graph
    inputs:
      motion: posture.motion
      loops: loops.loops
      gateways: gateways.table
      db_table: synth_db.table
    params: [graph]
    outputs: [graph, report]
  - id: koi_source
    run: source
    params: [source, synthetic]
    outputs: [frames, truth, truth_midline, truth_mask, info]
    with:
      synthetic.color: koi
  - id: koi_background
    run: background
    inputs:
      frames: koi_source.frames
    params: [background]
    outputs: [plate]
  - id: koi_segment
    run: segment
    inputs:
      frames: koi_source.frames
      plate: koi_background.plate
    params: [segment, background.samples]
    outputs: [labels, blobs]
  - id: koi_track
    run: track
    inputs:
      labels: koi_segment.labels
      blobs: koi_segment.blobs
      truth: koi_source.truth
      truth_mask: koi_source.truth_mask
    params: [track]
    outputs: [fish, tracks]
  - id: koi_sprites
    run: sprites
    inputs:
      frames: koi_source.frames
      labels: koi_segment.labels
      fish: koi_track.fish
    params: [sprites]
    outputs: [rgba, offset]
  - id: koi_posture
    run: posture
    inputs:
      labels: koi_segment.labels
      fish: koi_track.fish
      frames: koi_source.frames
      truth: koi_source.truth
    params: [posture]
    outputs: [motion, backbone, ctrl, plot_area, plot_mode, contact]
  - id: koi_features
    run: features
    inputs:
      rgba: koi_sprites.rgba
      motion: koi_posture.motion
    params: [features, loops.max_rotation_deg]
    outputs: [x, frames, mean, sq_norms]
  - id: koi_distance_map
    run: distance_map
    inputs:
      x: koi_features.x
      mean: koi_features.mean
      sq_norms: koi_features.sq_norms
      frames: koi_features.frames
      motion: koi_posture.motion
    params: [distance, loops.max_rotation_deg, loops.use_gate, loops.min_length, loops.neighbourhood]
    outputs: [full, gated, gate_order, knn, png_full, png_gated]
  - id: koi_loops
    run: loops
    inputs:
      full: koi_distance_map.full
      gated: koi_distance_map.gated
      gate_order: koi_distance_map.gate_order
      knn: koi_distance_map.knn
      frames: koi_features.frames
      x: koi_features.x
      mean: koi_features.mean
      sq_norms: koi_features.sq_norms
      motion: koi_posture.motion
    params: [loops, distance.filter_m, distance.area_threshold]
    outputs: [loops, plot_map, plot_arrows]
  - id: koi_position_table
    run: position_table
    inputs:
      loops: koi_loops.loops
      motion: koi_posture.motion
    params: [loops.table_max_frames]
    outputs: [table, plot]
  - id: koi_train_model
    run: train_model
    inputs:
      motion: koi_posture.motion
    params: [model, posture.delta]
    outputs: [weights, plot_loss]
  - id: koi_synth_db
    run: synth_db
    inputs:
      rgba: koi_sprites.rgba
      motion: koi_posture.motion
    params: [synth_db]
    outputs: [rgba, table, sheet]
  - id: koi_gateways
    run: gateways
    inputs:
      db: koi_synth_db.rgba
      db_table: koi_synth_db.table
      x: koi_features.x
      frames: koi_features.frames
      motion: koi_posture.motion
    params: [gateways, features, loops.max_rotation_deg]
    outputs: [table]
  - id: koi_graph
    run: graph
    inputs:
      motion: koi_posture.motion
      loops: koi_loops.loops
      gateways: koi_gateways.table
      db_table: koi_synth_db.table
    params: [graph]
    outputs: [graph, report]
  - id: aquarium
    run: aquarium
    inputs:
      graph: [graph.graph, koi_graph.graph]
      motion: [posture.motion, koi_posture.motion]
      loops: [loops.loops, koi_loops.loops]
      table: [position_table.table, koi_position_table.table]
      weights: [train_model.weights, koi_train_model.weights]
      db_table: [synth_db.table, koi_synth_db.table]
      info: [source.info, koi_source.info]
      rgba: [sprites.rgba, koi_sprites.rgba]
      db: [synth_db.rgba, koi_synth_db.rgba]
    params: [aquarium, plan, posture.delta, segment.roi, loops.max_rotation_deg]
    outputs: [play, goals, plot]
  - id: tank_render
    run: tank_render
    inputs:
      play: aquarium.play
      plate: background.plate
      rgba: [sprites.rgba, koi_sprites.rgba]
      db: [synth_db.rgba, koi_synth_db.rgba]
      info: source.info
    params: [render]
    outputs: [mp4, gif]
