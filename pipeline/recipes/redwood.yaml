# Redwood / Open3D layouts (color/ or image/, depth/, trajectory.log).
inherit: base
ingest:
  format: redwood
