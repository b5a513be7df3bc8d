"""Neural RGB-D synthetic scenes reader.

Layout: ``images/img%d.png``, ``depth_filtered/depth%d.png`` (or ``depth/``; uint16 millimetres),
``poses.txt`` (4 lines of 4 numbers per frame; block k is frame k; non-finite -> None) and
``focal.txt`` (one number: fx = fy; cx = W/2, cy = H/2 with W x H the first depth image's size).

Pose convention: ``poses.txt`` is camera-to-world in the OpenGL / NeRF camera frame (x right,
y up, z backward). It is converted to the OpenCV frame by flipping the camera's y and z axes:
``T_opencv = T_opengl @ diag(1, -1, -1, 1)``. Timestamps are frame number / 30 s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.sources import common
from pipeline.sources.base import SourceSequence

DEPTH_SCALE = 1000.0
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def looks_like(path: Path) -> bool:
    """A folder with ``images/`` and ``focal.txt`` or ``poses.txt``."""
    return (path / "images").is_dir() and (
        (path / "focal.txt").is_file() or (path / "poses.txt").is_file()
    )


def depth_folder(root: Path) -> Path:
    """``depth_filtered/`` if present, else ``depth/``."""
    for name in ("depth_filtered", "depth"):
        if (root / name).is_dir():
            return root / name
    raise InputError(root / "depth_filtered", "missing depth folder (depth_filtered/ or depth/)")


def read_focal(path: Path) -> float:
    """The single number in ``focal.txt``."""
    rows = common.read_rows(path)
    values = [v for lineno, tokens in rows for v in common.parse_floats(tokens, path, lineno)]
    if len(values) != 1:
        raise InputError(
            path, f"malformed intrinsics: expected one focal length, found {len(values)} numbers"
        )
    return values[0]


def open(path: Path) -> SourceSequence:  # every reader module has open()
    """Open a Neural RGB-D scene folder (see the module docstring)."""
    root = common.require_dir(Path(path), "Neural RGB-D folder")
    colors = common.numbered_files(
        common.require_dir(root / "images", "images folder"), r"img(\d+)\.png"
    )
    depths = common.numbered_files(depth_folder(root), r"depth(\d+)\.png")
    ids = common.pair_numbered(colors, depths)
    focal_path = root / "focal.txt"
    focal = read_focal(focal_path)
    width, height = common.image_size(depths[ids[0]]) if ids else (1, 1)
    intr = common.make_intrinsics(
        focal_path, focal, focal, width / 2.0, height / 2.0, width, height
    )
    pose_path = root / "poses.txt"
    blocks = common.read_pose_blocks(pose_path, 4)
    poses = [
        None if p is None else p @ GL_TO_CV
        for p in common.poses_for([p for _, p in blocks], ids, pose_path)
    ]
    frames = common.numbered_frames(ids, colors, depths, poses)
    extra = {
        "pose_convention": "poses.txt camera-to-world OpenGL frame, converted to OpenCV by "
        "T @ diag(1, -1, -1, 1)"
    }
    return common.build_sequence(
        "neuralrgbd", root, intr, DEPTH_SCALE, frames, [focal_path, pose_path], extra=extra
    )
