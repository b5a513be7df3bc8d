# ScanNet: It = 6, Im = 20.
inherit: base
ingest:
  format: scannet
tracking:
  iters: 6
mapping:
  iters: 20
