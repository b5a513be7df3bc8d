"""spslam-pipeline: the batch tool around the SP-SLAM method (CLI, workspace, stages, I/O)."""

__version__ = "0.1.0"
