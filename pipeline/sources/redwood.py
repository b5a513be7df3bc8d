"""Redwood / Open3D reconstruction-system reader.

Layout: ``color/`` (or ``image/``) and ``depth/`` with numbered files (``00000.jpg`` / ``.png``;
depth uint16 millimetres), optional ``trajectory.log``. The folder may be given as the dataset
root or as its ``RGBD/`` subfolder.

- ``trajectory.log`` (Redwood .log): per frame a header line ``i j n`` then 4 lines of a 4x4
  camera-to-world matrix (OpenCV frame, used as stored). The header's first number is the frame's
  0-based position in the sorted sequence; frames without a block get None. Other ``.log`` files
  (``odometry.log``, estimates) are not read.
- Intrinsics: an Open3D intrinsic JSON (``width``, ``height``, ``intrinsic_matrix``: 9 numbers in
  COLUMN-major order) named ``camera_primesense.json``, ``camera_intrinsic.json`` or
  ``intrinsic.json``, in the data folder or its parent; else 525 525 319.5 239.5, 640x480.
- Timestamps are frame number / 30 s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.sources import common
from pipeline.sources.base import Intrinsics, SourceSequence

DEPTH_SCALE = 1000.0
DEFAULT_INTRINSICS = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
INTRINSIC_FILES = ("camera_primesense.json", "camera_intrinsic.json", "intrinsic.json")
IMAGE_PATTERN = r"(\d+)\.(?:jpg|jpeg|png)"


def _color_dir(folder: Path) -> Path | None:
    return next((folder / n for n in ("color", "image") if (folder / n).is_dir()), None)


def data_folder(path: Path) -> Path | None:
    """The folder holding the colour and depth folders: ``path`` itself or ``path/RGBD``."""
    for folder in (path, path / "RGBD"):
        if _color_dir(folder) is not None and (folder / "depth").is_dir():
            return folder
    return None


def looks_like(path: Path) -> bool:
    """A folder (or its ``RGBD/``) with ``color/`` or ``image/`` next to ``depth/``."""
    return path.is_dir() and data_folder(path) is not None


def read_intrinsics(folder: Path) -> tuple[Intrinsics, Path | None]:
    """(intrinsics, the file read or None) from an Open3D intrinsic JSON near ``folder``."""
    path = common.first_existing(d / n for d in (folder, folder.parent) for n in INTRINSIC_FILES)
    if path is None:
        return DEFAULT_INTRINSICS, None
    data = common.read_json(path)
    matrix = data.get("intrinsic_matrix")
    if (
        not isinstance(matrix, list)
        or len(matrix) != 9
        or "width" not in data
        or "height" not in data
    ):
        raise InputError(
            path, "malformed intrinsics: expected width, height and 9-number intrinsic_matrix"
        )
    try:
        k = np.asarray(matrix, dtype=np.float64).reshape(3, 3).T  # stored column-major
    except (TypeError, ValueError):
        raise InputError(path, "malformed intrinsics: intrinsic_matrix holds non-numbers") from None
    return common.intrinsics_from_k(path, k, data["width"], data["height"]), path


def read_trajectory(path: Path, count: int) -> list[np.ndarray | None]:
    """Poses for ``count`` frames from a Redwood .log (see the module docstring)."""
    poses: list[np.ndarray | None] = [None] * count
    for head, pose in common.read_pose_blocks(path, 4, header=True):
        try:
            position = int(head[0])
        except (ValueError, IndexError):
            raise InputError(
                path, f"malformed header line {' '.join(head)!r}: expected 'i j n'"
            ) from None
        if not 0 <= position < count:
            raise InputError(
                path, f"pose for frame {position}, but the sequence has {count} frames"
            )
        poses[position] = pose
    return poses


def open(path: Path) -> SourceSequence:  # every reader module has open()
    """Open a Redwood / Open3D RGB-D folder (see the module docstring)."""
    root = common.require_dir(Path(path), "Redwood folder")
    folder = data_folder(root)
    if folder is None:
        raise InputError(root, "missing color/ (or image/) and depth/ folders")
    color_dir = _color_dir(folder)
    assert color_dir is not None, "data_folder found it"
    colors = common.numbered_files(color_dir, IMAGE_PATTERN)
    depths = common.numbered_files(folder / "depth", IMAGE_PATTERN)
    ids = common.pair_numbered(colors, depths)
    intr, intr_file = read_intrinsics(folder)
    files = [intr_file] if intr_file else []
    poses = None
    traj = folder / "trajectory.log"
    if traj.exists():
        poses = read_trajectory(traj, len(ids))
        files.append(traj)
    frames = common.numbered_frames(ids, colors, depths, poses)
    extra = {"pose_convention": "trajectory.log camera-to-world, OpenCV frame, used as stored"}
    return common.build_sequence("redwood", root, intr, DEPTH_SCALE, frames, files, extra=extra)
