"""spslam-pipeline: the batch tool around the SP-SLAM method (CLI, workspace, stages, I/O)."""

import spslam  # noqa: F401  (first: its OpenMP setting must precede the torch import)

__version__ = "0.1.0"
