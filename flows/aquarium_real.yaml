# The aquarium on real footage: the shared clip of eight zebrafish (its tasks under zebra_, with the settings
# of flows/idtracker.params.yaml as each task's own 'with') and the synthetic pale koi (under koi_), in the
# zebrafish's tank. The fish keep their own sizes.
# fishflow run --flow flows/aquarium_real.yaml
flow: aquarium
tasks:
  - id: zebra_source
    run: source
    params: [source, synthetic]
    outputs: [frames, truth, truth_midline, truth_mask, info]
    with:
      source.path: ../../shared/data/idtracker_test_A.avi
  - id: zebra_background
    run: background
    inputs:
      frames: zebra_source.frames
    params: [background]
    outputs: [plate]
  - id: zebra_segment
    run: segment
    inputs:
      frames: zebra_source.frames
      plate: zebra_background.plate
    params: [segment, background.samples]
    outputs: [labels, blobs]
    with:
      segment.roi: [0, 0, 955, 938]
      segment.min_area: 100
  - id: zebra_track
    run: track
    inputs:
      labels: zebra_segment.labels
      blobs: zebra_segment.blobs
      truth: zebra_source.truth
      truth_mask: zebra_source.truth_mask
    params: [track]
    outputs: [fish, tracks]
    with:
      track.gate_px: 20.0
  - id: zebra_sprites
    run: sprites
    inputs:
      frames: zebra_source.frames
      labels: zebra_segment.labels
      fish: zebra_track.fish
    params: [sprites]
    outputs: [rgba, offset]
  - id: zebra_posture
    run: posture
    inputs:
      labels: zebra_segment.labels
      fish: zebra_track.fish
      frames: zebra_source.frames
      truth: zebra_source.truth
    params: [posture]
    outputs: [motion, backbone, ctrl, plot_area, plot_mode, contact]
  - id: zebra_features
    run: features
    inputs:
      rgba: zebra_sprites.rgba
      motion: zebra_posture.motion
    params: [features, loops.max_rotation_deg]
    outputs: [x, frames, mean, sq_norms]
  - id: zebra_distance_map
    run: distance_map
    inputs:
      x: zebra_features.x
      mean: zebra_features.mean
      sq_norms: zebra_features.sq_norms
      frames: zebra_features.frames
      motion: zebra_posture.motion
    params: [distance, loops.max_rotation_deg, loops.use_gate, loops.min_length, loops.neighbourhood]
    outputs: [full, gated, gate_order, knn, png_full, png_gated]
  - id: zebra_loops
    run: loops
    inputs:
      full: zebra_distance_map.full
      gated: zebra_distance_map.gated
      gate_order: zebra_distance_map.gate_order
      knn: zebra_distance_map.knn
      frames: zebra_features.frames
      x: zebra_features.x
      mean: zebra_features.mean
      sq_norms: zebra_features.sq_norms
      motion: zebra_posture.motion
    params: [loops, distance.filter_m, distance.area_threshold]
    outputs: [loops, plot_map, plot_arrows]
  - id: zebra_position_table
    run: position_table
    inputs:
      loops: zebra_loops.loops
      motion: zebra_posture.motion
    params: [loops.table_max_frames]
    outputs: [table, plot]
  - id: zebra_train_model
    run: train_model
    inputs:
      motion: zebra_posture.motion
    params: [model, posture.delta]
    outputs: [weights, plot_loss]
  - id: zebra_synth_db
    run: synth_db
    inputs:
      rgba: zebra_sprites.rgba
      motion: zebra_posture.motion
    params: [synth_db]
    outputs: [rgba, table, sheet]
  - id: zebra_gateways
    run: gateways
    inputs:
      db: zebra_synth_db.rgba
      db_table: zebra_synth_db.table
      x: zebra_features.x
      frames: zebra_features.frames
      motion: zebra_posture.motion
    params: [gateways, features, loops.max_rotation_deg]
    outputs: [table]
  - id: zebra_graph
    run: graph
    inputs:
      motion: zebra_posture.motion
      loops: zebra_loops.loops
      gateways: zebra_gateways.table
      db_table: zebra_synth_db.table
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
      graph: [zebra_graph.graph, koi_graph.graph]
      motion: [zebra_posture.motion, koi_posture.motion]
      loops: [zebra_loops.loops, koi_loops.loops]
      table: [zebra_position_table.table, koi_position_table.table]
      weights: [zebra_train_model.weights, koi_train_model.weights]
      db_table: [zebra_synth_db.table, koi_synth_db.table]
      info: [zebra_source.info, koi_source.info]
      rgba: [zebra_sprites.rgba, koi_sprites.rgba]
      db: [zebra_synth_db.rgba, koi_synth_db.rgba]
    params: [aquarium, plan, posture.delta, segment.roi, loops.max_rotation_deg]
    outputs: [play, goals, plot]
    with:
      segment.roi: [0, 0, 955, 938]
  - id: tank_render
    run: tank_render
    inputs:
      play: aquarium.play
      plate: zebra_background.plate
      rgba: [zebra_sprites.rgba, koi_sprites.rgba]
      db: [zebra_synth_db.rgba, koi_synth_db.rgba]
      info: zebra_source.info
    params: [render]
    outputs: [mp4, gif]
