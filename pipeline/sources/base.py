"""What every raw-format reader yields.

A reader turns a dataset folder (or bag) into a :class:`SourceSequence`: the intrinsics, the depth
scale, the list of source files (for provenance hashes) and a stream of :class:`SourceFrame`. Frames
carry paths or bytes, not decoded images, so that ingest can keep the source's own bytes (for example
JPEG) and decode lazily, one frame at a time.

Conventions: poses are camera-to-world 4x4 in the OpenCV camera frame (x right, y down, z forward).
Readers of datasets that store another convention convert at this boundary and say so.
Depth stays in the source's integer units; ``depth_scale`` is units per metre (1000 for millimetres,
5000 for TUM, 6553.5 for Replica).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, for images of ``width`` x ``height``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def matrix(self) -> np.ndarray:
        """3x3 camera matrix K."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)


@dataclass
class SourceFrame:
    """One RGB-D frame as found in the source.

    Exactly one of ``color_path`` / ``color_array`` is set, and one of ``depth_path`` /
    ``depth_array``. Arrays are used by readers whose source is not a file per image (bags).
    ``color_array`` is HxWx3 uint8 RGB; ``depth_array`` is HxW uint16 in source units.
    ``color_jpeg``: the JPEG bytes ``color_array`` was decoded from, when the source carried them
    and the pixels were not changed since (kept as they are in the scan instead of re-encoded).
    ``pose`` is 4x4 camera-to-world (OpenCV frame) or None when the source has none for this frame.
    """

    index: int
    timestamp: float
    color_path: Path | None = None
    depth_path: Path | None = None
    color_array: np.ndarray | None = None
    depth_array: np.ndarray | None = None
    pose: np.ndarray | None = None
    color_jpeg: bytes | None = None


@dataclass
class SourceSequence:
    """A whole recording. ``frames`` is a callable returning a fresh iterator, so a sequence can be
    streamed more than once without holding images in memory."""

    format: str
    root: Path
    intrinsics: Intrinsics
    depth_scale: float
    frames: Callable[[], Iterator[SourceFrame]]
    num_frames: int
    files: list[Path] = field(default_factory=list)
    """Every source file read (images, poses, calibration): hashed for provenance."""
    color_resize: bool = False
    """True when colour is larger than depth by design (ScanNet) and must be resized to the depth
    size at ingest; otherwise differing sizes are an error."""
    depth_invalid: tuple[int, ...] = (0,)
    """Raw depth values that mean 'no measurement' (7-Scenes also uses 65535)."""
    extra: dict = field(default_factory=dict)
    """Reader-specific notes recorded in the MCAP metadata (for example the pose convention)."""
    gt_mesh: Path | None = None
    """A ground-truth mesh (metres, the ground-truth poses' world) the recording comes with; eval
    uses it when no other is given."""
