# The paper's defaults (SP-SLAM, Hong et al., IEEE TCSVT), equal to the dataclass defaults of
# spslam/config.py (tests/unit/test_recipes.py checks it). Every dataset recipe inherits this file.
# Only keys that differ from the dataclass defaults need to be written; they are spelled out here
# so the recipe documents the method.
seed: 0
device: cpu
volume:
  voxel_size: 0.04
  truncation: 0.08
  embed_dim: 8
  fusion: false             # the paper fuses (true); off tracked better here (README)
  fusion_mode: residual     # with fusion on: the average updates the encoded prior
  band_init: zero           # projective: band corners start from their projective TSDF's code
  band_init_window: 30      # frames a band corner not seen yet stays a candidate
encoder:
  hidden: 64
  weights: shipped
  init_decoder: true        # the geometry decoder starts from the one pretrained with the encoder
  pixel_stride: 2           # encode every 2nd pixel per axis (not in the paper; 3.5x cheaper)
triplane:
  cell: 0.04
decoder:
  hidden: 32
  layers: 2
  point_input: none         # F_g sees the interpolated embedding only (translation-invariant)
render:
  n_uniform: 32
  n_surface: 11
  near_factor: 0.2
  far_factor: 1.02
loss:
  rgb: 10.0
  depth: 0.1
  sdf: 1000.0
  free_space: 20.0
tracking:
  pixels: 1024
  iters: 6
  lr_rot: 0.001
  lr_trans: 0.002
  resample: false          # one pixel batch per frame (the paper redraws each iteration)
  odometry: first          # frame 1 starts from RGB-D odometry (the paper: none)
  recover_ratio: 3.0       # re-track loss spikes from odometry (the paper: 0, off)
  observed_only: false     # true: track with pixels on the part of the map seen before
  odometry_scale: 1        # odometry on every n-th pixel per axis
  odometry_coverage: 0.0   # start from odometry where less of the frame is on the seen map (0: off)
  odometry_trust_m: 0.0    # keep tracked poses this close to an odometry start (0: off)
  odometry_trust_deg: 0.15
  weak_geometry: 0.01      # damp steps along directions no surface faces (the paper: 0, off)
  weak_geometry_odometry: true  # and start those frames from RGB-D odometry
  outlier_ratio: 10.0      # leave out rays above 10x the median ray loss at the start (the paper: 0, off)
pixeldb:
  per_frame: 15000
mapping:
  every: 5
  pixels: 2048
  iters: 20
  iters_first: 300
  n_recent: 20
  n_covisible: 90
  n_random: 90
  covis_threshold: 0.10
  weak_geometry: 0.01      # mapping damps those frames' pose steps too (the paper: 0, off)
  pose_settle: 0           # old frames' pose steps shrink (off: measured, README "Defaults, measured")
  lr:
    embed: 0.004
    plane: 0.004
    decoder: 0.001
    pose: 0.001
