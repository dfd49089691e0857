# fishflow parameters: one section per task. Units are given with each key.
# Override any value on the command line: fishflow run -S segment.threshold=30

source:
  path: null          # video file (avi, mp4, mov, ...) or folder of numbered images; null = synthetic clip
  chunk: 32           # frames per zarr chunk and per dask task
  start: 0            # first frame to read
  stop: null          # frame after the last one to read; null = to the end

synthetic:            # the built-in synthetic clip (used when source.path is null)
  frames: 1200        # clip length, frames
  width: 640          # frame width, px
  height: 480         # frame height, px
  seed: 0             # random seed of the fish's path and of the noise
  color: dark         # fish colour scheme: dark (dark fish, light tank) or koi (pale fish, dark tank)
  fish_length: null   # body length, px; null = 0.18 x min(width, height)
  fps: 25.0           # frames per second

background:
  samples: 50         # evenly spaced frames whose median is the clean tank plate

segment:
  polarity: dark      # dark: fish darker than the tank; light: fish lighter than the tank
  threshold: 25       # grey-level difference from the plate that marks a fish pixel
  edge_fraction: 0.5  # refine each outline at this fraction of the blob's own contrast (0 = off)
  open_radius: 1      # morphological opening radius, px (removes noise specks)
  close_radius: 1     # morphological closing radius, px (fills small holes)
  min_area: 60        # smallest blob kept, px
  roi: null           # region of interest [x0, y0, x1, y1], px; null = the whole frame
  wall_margin: 2      # a blob within this many px of the ROI/frame border touches the wall (invalid)

track:
  fish: largest       # which fish: largest (per frame), longest (track), or a track id (integer)
  gate_px: 30.0       # largest centroid jump between consecutive frames within one track, px
  merge_area_factor: 1.6  # a blob this many times the typical single-fish area is merged fish

sprites:
  size: 0             # sprite side, px; 0 = 1.3 x the 90th-percentile blob extent, rounded up to 8
  feather: 1.0        # alpha feather (Gaussian sigma), px
