# The project's own generated scenes (`spslam-pipeline synth`), written in TUM layout.
inherit: base
ingest:
  format: tum
tracking:
  # The paper's Synthetic RGB-D ablation tracks with 10 iterations. Our generated path turns up to
  # 1.8 degrees per frame; 6 iterations from a zero-velocity start do not converge on frame 1.
  iters: 10
  # Frame 1 starts from frame 0's pose: after 10 iterations it was 1.63 cm from its true pose on
  # the 300-frame 640x480 scene (the frame moves 0.85 cm), after 80 0.37 cm; 2-3 s once.
  iters_no_velocity: 80
