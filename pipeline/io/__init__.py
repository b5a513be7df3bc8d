"""Scan MCAP, TUM trajectories, world frames and the trajectory MCAP, loading saved models and
meshes, in-stage checkpoints."""
