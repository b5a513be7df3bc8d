# The project's own generated scenes (`spslam-pipeline synth`), written in TUM layout.
inherit: base
ingest:
  format: tum
tracking:
  iters: 6
