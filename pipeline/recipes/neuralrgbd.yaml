# Neural RGB-D synthetic scenes: the Replica-like settings.
inherit: base
ingest:
  format: neuralrgbd
tracking:
  iters: 4
