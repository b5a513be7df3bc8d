# TUM RGB-D: It = 6, Im = 30.
inherit: base
ingest:
  format: tum
tracking:
  iters: 6
mapping:
  iters: 30
