# TUM RGB-D: It = 6, Im = 30.
inherit: base
ingest:
  format: tum
volume:
  # Kinect v1's depth noise grows as about 1.6 mm * z^2 (4 cm at 5 m): beyond 3.5 m it is over
  # half a voxel (2 cm). Few readings lie that far (fr1/rpy: 2 % beyond 3.5 m), but they spread
  # over large areas: fr1/rpy's model has 44.6 MB of parameters at the 10 m default against
  # 23.4 MB at 3.5 m (README, "Defaults, measured"). 7-Scenes (also Kinect v1) inherits this.
  max_depth: 3.5
tracking:
  iters: 6
mapping:
  iters: 30
