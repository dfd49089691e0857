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
    params: [segment]
    outputs: [labels, blobs]
  - id: track
    run: track
    inputs: {labels: segment.labels, blobs: segment.blobs, truth: source.truth, truth_mask: source.truth_mask}
    params: [track]
    outputs: [fish, tracks, mask]
  - id: sprites
    run: sprites
    inputs: {frames: source.frames, mask: track.mask, fish: track.fish}
    params: [sprites]
    outputs: [rgba, offset]
