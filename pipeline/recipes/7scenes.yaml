# 7-Scenes: the paper runs it with the TUM settings (It = 6, Im = 30).
inherit: tum
ingest:
  format: 7scenes
