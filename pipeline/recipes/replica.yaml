# Replica (NICE-SLAM packaging): It = 4, Im = 20.
inherit: base
ingest:
  format: replica
tracking:
  iters: 4
mapping:
  iters: 20
