"""Replica reader, for the scenes as packaged by NICE-SLAM.

Layout: ``results/frame%06d.jpg``, ``results/depth%06d.png`` (uint16, 6553.5 units per metre) and
``traj.txt`` (one line of 16 numbers per frame: row-major 4x4 camera-to-world, OpenCV frame as
stored; line k is frame k). ``traj.txt`` is optional; without it poses are None.

Intrinsics: ``cam_params.json`` in the folder or its parent
(``{"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}``), else the NICE-SLAM defaults
1200x680, fx = fy = 600, cx = 599.5, cy = 339.5, scale 6553.5.
Timestamps are frame number / 30 s (the layout has none).
"""

from __future__ import annotations

from pathlib import Path

from pipeline.errors import InputError
from pipeline.sources import common
from pipeline.sources.base import Intrinsics, SourceSequence

DEPTH_SCALE = 6553.5
DEFAULT_INTRINSICS = Intrinsics(600.0, 600.0, 599.5, 339.5, 1200, 680)
COLOR_PATTERN = r"frame(\d+)\.jpg"
DEPTH_PATTERN = r"depth(\d+)\.png"


def looks_like(path: Path) -> bool:
    """A folder whose ``results/`` holds ``depth*.png`` files."""
    results = path / "results"
    return results.is_dir() and any(results.glob("depth*.png"))


def read_intrinsics(root: Path) -> tuple[Intrinsics, float, Path | None]:
    """(intrinsics, depth scale, the file read or None)."""
    path = common.first_existing([root / "cam_params.json", root.parent / "cam_params.json"])
    if path is None:
        return DEFAULT_INTRINSICS, DEPTH_SCALE, None
    cam = common.read_json(path).get("camera")
    keys = ("fx", "fy", "cx", "cy", "w", "h")
    if not isinstance(cam, dict) or any(k not in cam for k in keys):
        raise InputError(
            path, 'malformed intrinsics: expected {"camera": {"w", "h", "fx", "fy", "cx", "cy"}}'
        )
    intr = common.make_intrinsics(path, *(cam[k] for k in keys))
    scale = cam.get("scale", DEPTH_SCALE)
    if not isinstance(scale, (int, float)) or isinstance(scale, bool) or not scale > 0:
        raise InputError(path, f"malformed intrinsics: scale {scale!r} is not a positive number")
    return intr, float(scale), path


def open(path: Path) -> SourceSequence:  # every reader module has open()
    """Open a NICE-SLAM Replica scene folder (see the module docstring)."""
    root = common.require_dir(Path(path), "Replica folder")
    results = common.require_dir(root / "results", "results folder")
    intr, scale, intr_file = read_intrinsics(root)
    colors = common.numbered_files(results, COLOR_PATTERN)
    depths = common.numbered_files(results, DEPTH_PATTERN)
    ids = common.pair_numbered(colors, depths)
    files = [intr_file] if intr_file else []
    poses = None
    traj = root / "traj.txt"
    if traj.exists():
        poses = common.poses_for([p for _, p in common.read_pose_blocks(traj, 1)], ids, traj)
        files.append(traj)
    frames = common.numbered_frames(ids, colors, depths, poses)
    extra = {"pose_convention": "traj.txt camera-to-world, OpenCV frame, used as stored"}
    return common.build_sequence("replica", root, intr, scale, frames, files, extra=extra)
