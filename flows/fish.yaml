# The fishflow DAG: each task names the registered task it runs, its inputs (other tasks' outputs as
# task.output), the params.yaml sections (or section.key) it reads, and its outputs.
flow: fish
tasks:
  - id: source
    run: source
    params: [source, synthetic]
    outputs: [frames, truth, truth_midline, truth_mask, info]
  - id: background
    run: background
    inputs: {frames: source.frames}
    params: [background]
    outputs: [plate]
  - id: segment
    run: segment
    inputs: {frames: source.frames, plate: background.plate}
    params: [segment, background.samples]
    outputs: [labels, blobs]
  - id: track
    run: track
    inputs: {labels: segment.labels, blobs: segment.blobs, truth: source.truth, truth_mask: source.truth_mask}
    params: [track]
    outputs: [fish, tracks]
  - id: sprites
    run: sprites
    inputs: {frames: source.frames, labels: segment.labels, fish: track.fish}
    params: [sprites]
    outputs: [rgba, offset]
  - id: posture
    run: posture
    inputs: {labels: segment.labels, fish: track.fish, frames: source.frames, truth: source.truth}
    params: [posture]
    outputs: [motion, backbone, ctrl, plot_area, plot_mode, contact]
  - id: features
    run: features
    inputs: {rgba: sprites.rgba, motion: posture.motion}
    params: [features, loops.max_rotation_deg]
    outputs: [x, frames, mean, sq_norms]
  - id: distance_map
    run: distance_map
    inputs: {x: features.x, mean: features.mean, sq_norms: features.sq_norms, frames: features.frames,
             motion: posture.motion}
    params: [distance, loops.max_rotation_deg, loops.use_gate, loops.min_length, loops.neighbourhood]
    outputs: [full, gated, gate_order, knn, png_full, png_gated]
  - id: loops
    run: loops
    inputs: {full: distance_map.full, gated: distance_map.gated, gate_order: distance_map.gate_order,
             knn: distance_map.knn, frames: features.frames, motion: posture.motion, x: features.x,
             mean: features.mean, sq_norms: features.sq_norms}
    params: [loops, distance.filter_m, distance.area_threshold]
    outputs: [loops, plot_map, plot_arrows]
  - id: position_table
    run: position_table
    inputs: {loops: loops.loops, motion: posture.motion}
    params: [loops.table_max_frames]
    outputs: [table, plot]
  - id: train_model
    run: train_model
    inputs: {motion: posture.motion}
    params: [model, posture.delta]
    outputs: [weights, plot_loss]
  - id: synth_db
    run: synth_db
    inputs: {rgba: sprites.rgba, motion: posture.motion}
    params: [synth_db]
    outputs: [rgba, table, sheet]
  - id: nn_play
    run: nn_play
    inputs: {weights: train_model.weights, db: synth_db.table, motion: posture.motion, info: source.info}
    params: [nn_play, plan.goals, plan.random_goals, plan.seed, plan.legal, plan.legal_margin, posture.delta,
             segment.roi]
    outputs: [play, plot]
  - id: gateways
    run: gateways
    inputs: {db: synth_db.rgba, db_table: synth_db.table, x: features.x, frames: features.frames,
             motion: posture.motion}
    params: [gateways, features, loops.max_rotation_deg]
    outputs: [table]
  - id: graph
    run: graph
    inputs: {motion: posture.motion, loops: loops.loops, gateways: gateways.table, db_table: synth_db.table}
    params: [graph]
    outputs: [graph, report]
  - id: plan
    run: plan
    inputs: {graph: graph.graph, motion: posture.motion, loops: loops.loops, table: position_table.table,
             weights: train_model.weights, db_table: synth_db.table, info: source.info}
    params: [plan, posture.delta, segment.roi, loops.max_rotation_deg]
    outputs: [play, plot, switches]
  - id: render
    run: render
    inputs: {play: plan.play, plate: background.plate, rgba: sprites.rgba, db: synth_db.rgba, info: source.info,
             motion: posture.motion}
    params: [render]
    outputs: [mp4, gif]
