# The project's own generated scenes (`spslam-pipeline synth`), written in TUM layout.
inherit: base
ingest:
  format: tum
tracking:
  # The paper's Synthetic RGB-D ablation tracks with 10 iterations. Our generated path turns up to
  # 1.8 degrees per frame; 6 iterations from a zero-velocity start do not converge on frame 1.
  iters: 10
