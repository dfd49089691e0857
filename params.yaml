# fishflow parameters: one section per task. Units are given with each key.
# Override any value on the command line: fishflow run -S segment.threshold=30

source:
  path: null          # video file (avi, mp4, mov, ...) or folder of numbered images; null = synthetic clip
  chunk: 32           # frames per zarr chunk and per dask task
  compress: false     # compress the stored frames (smaller store, about 2x slower ingest)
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
  rest_fraction: 0.0  # share of the time the fish rests (stops within 0.3 s, keeps its heading, only its
                      # tail and fins stir), in bouts of 2-5 s; 0 = it never rests (e.g. 0.5: half the time)

background:
  samples: 50         # evenly spaced frames whose median is the clean tank plate

segment:
  polarity: auto      # auto: decided from the frames sampled for the plate (background.samples), the
                      # decision and its evidence in the run log; dark: the fish is darker than the
                      # tank; light: the fish is lighter than the tank
  threshold: 25       # grey-level difference from the plate that marks a fish pixel
  edge_fraction: 0.5  # refine each outline at this fraction of the blob's own contrast (0 = off)
  open_radius: 1      # morphological opening radius, px (removes noise specks)
  close_radius: 1     # morphological closing radius, px (fills small holes)
  min_area: 60        # smallest blob kept, px
  roi: null           # region of interest [x0, y0, x1, y1], px; null = the whole frame
  wall_margin: 2      # a blob within this many px of the ROI/frame border touches the wall (invalid)

track:
  fish: all           # source material: all (every track's frames), largest (per frame), longest (the
                      # paper's one fish), or a track id (integer)
  min_frames: 10      # with fish all: tracks of fewer frames are left out (fragments, false blobs)
  gate_px: 30.0       # largest centroid jump between consecutive frames within one track, px
  max_gap: 2          # frames a track may go unseen (missed detection) and still continue
  merge_area_factor: 1.6  # a blob this many times the typical single-fish area is merged fish

sprites:
  size: 0             # sprite side, px; 0 = 1.3 x the 90th-percentile blob extent, rounded up to 8
  feather: 1.0        # alpha feather (Gaussian sigma), px

posture:
  method: skimage     # thinning: skimage (skeletonize) or opencv (cv2.ximgproc.thinning)
  delta: 5            # window of the swimming mode and the controls of Eq. 3, frames
  threshold_deg: 10.0 # heading change over delta that counts as turning, deg
  centred: true       # swimming mode from a window centred on the frame (false: forward window)
  fps_motion_px: 1.5  # speed above which the head must point along the motion, px/frame
  max_jump_deg: 90.0  # a frame whose heading turned more than this since the previous frame is not used, deg
  contact_frames: 12  # frames drawn on the contact sheet

features:
  size: 48            # side of the downsampled, alpha-masked sprite, px (feature length = size^2 x channels)
  channels: grey      # grey (alpha-weighted shading) or grey_alpha (shading plus silhouette)

distance:
  tile: 0             # tile side of the parallel full distance map, rows; 0 = auto (the fewest tiles that keep the workers evenly busy, at most 2240 rows; one tile up to 1024 rows; maps agree across cluster sizes to float rounding)
  gated_tile: 64      # tile side of the gated map, rows (smaller tiles skip more failing pairs)
  area_threshold: 0.02  # Eq. 6-c: largest motion-area difference of a compared pair (area / length^2)
  filter_m: 2         # dynamics filter half-window m: binomial weights over 2m frames (0 = off)
  method: auto        # transitions from: dense (the whole N x N map, stored: the paper's figures), knn (each
                      # row's cheapest cells of the filtered map, found tile by tile: memory O(N k), nothing of
                      # size N x N), auto = dense up to dense_max_rows rows
  dense_max_rows: 5000  # method auto: the most rows of a dense map (a 5000-row map is 100 MB of float32)
  knn_k: 32           # method knn: candidates kept per row; a row with all k under the loop threshold may
                      # have more transitions (the loops task says how many rows)

loops:
  min_length: 10      # shortest loop, frames
  threshold_factor: 1.5   # jump cost threshold, in typical consecutive-frame distances
  neighbourhood: 5    # a kept jump is the cost minimum in this square window, cells
  knn_k_max: 256      # distance.method knn: a row whose distance.knn_k candidates all pass the jump
                      # threshold is searched again for all that pass, up to this many (0 = not)
  alpha: 0.99         # future-cost discount (Video Textures)
  p: 2.0              # future-cost exponent
  use_gate: true      # find loops on the Eq. 6 gated map (false: on the full map)
  table_max_frames: null  # position table: every pair of endpoints at most this many frames apart; null = each
                          # endpoint and the next one of its run (longer segments are chains of these)
  max_rotation_deg: 180.0 # rotation-invariant transitions: each sprite's features are taken with the fish
                          # turned to face +x, and a transition (loop jump, jump to another run) turns what
                          # follows (sprite and displacements) by the heading difference, up to this much, deg;
                          # 0 = the paper's setting (no rotation, Eq. 6's orientation condition)

model:                # the motion model: a 3-layer back-propagation network (section 3, Fig. 10)
  hidden: 20          # hidden units
  epochs: 200         # training epochs
  lr: 0.5             # SGD learning rate (the paper's)
  momentum: 0.5       # SGD momentum (the paper's)
  batch_size: 32      # samples per SGD step
  val_fraction: 0.2   # share of samples held out for validation
  n_blocks: 5         # contiguous blocks of time making up the validation share
  seed: 0             # seed of the weights, the batches and the split
  anneal: true        # the learning rate falls linearly from lr to lr/epochs over training

synth_db:             # synthetic fish database (section 3.3)
  per_cell: 4         # source images per swimming mode, spread over the motion areas seen
  min_per_cell: 2     # fewest images in every (orientation bin, mode) cell of a mode the video shows

nn_play:
  budget_factor: 3.0  # frames allowed per goal, in multiples of distance / speed (plus a turn-around)

gateways:
  threshold_factor: 3.0  # gateway distance limit, in typical consecutive-frame distances
  max_per_image: 8       # closest source frames kept per database image (0 = all within the limit)

graph:
  play_cost: 0.01     # cost of playing on one frame
  jump_cost: cost     # loop jump edge cost: cost (filtered distance) or future_cost

plan:                 # goals and the hybrid planner (sections 4.3, 5.2)
  goals: null         # goal positions [[x, y], ...], px; null = the scenario A-B-C placed in the frame
  random_goals: 0     # instead of goals: this many random goals inside the legal area
  seed: 0             # seed of random goals and of the NN mode's speed draws
  legal: null         # legal area [x0, y0, x1, y1], px; null = the frame (or segment.roi) minus a margin
  legal_margin: 0.6   # margin of the default legal area, in body lengths
  cost_bound: 2.0     # largest graph cost of the way to a loop or gateway
  horizon: 150        # most frames of one committed plan
  max_turn_deg: 135.0 # a jump or segment turning the fish more than this is refused (Fig. 9)
  min_nn_frames: 8    # frames in NN mode before switching back to video is considered
  max_frames: 20000   # most output frames

aquarium:             # many fish in one tank (flows/aquarium.yaml): wandering, chasing, kept apart
  fish: 16            # fish in the tank: a number (dealt to the sources in turn) or one number per source
  frames: 3000        # frames to play
  seed: 0             # seed of the starts, the wander targets, random goals and each fish's draws
  goals: null         # goals handed to the nearest fish: [[frame, x, y], ...], px
  random_goals: 0     # instead of goals: this many random goals, handed to the nearest fish at evenly spaced frames
  feeds: null         # feeds: [[frame, x, y, k], ...]: the k fish nearest to (x, y) swim to it
  lookahead: 25       # frames of every fish's plan checked for collisions each frame
  margin: 20.0        # room (px) plans keep between two fish beyond touching (bodies, and centroids half a body apart)
  legal_margin: 0.3   # margin of the tank's legal area, in body lengths of the largest fish

render:
  crossfade: 3        # frames of crossfade at jumps and mode switches
  gif_stride: 2       # GIF preview: every n-th frame
  gif_scale: 0.5      # GIF preview: scale
  gif_max_frames: 300 # GIF preview: most frames
