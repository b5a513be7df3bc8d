"""ScanNet reader, for frames exported by ScanNet's SensReader.

Layout: ``color/N.jpg`` (1296x968), ``depth/N.png`` (640x480 uint16 millimetres), ``pose/N.txt``
(4x4 camera-to-world, OpenCV frame; a matrix of -inf/nan marks an invalid pose -> None; a missing
pose file also gives None), ``intrinsic/intrinsic_depth.txt`` (4x4, top-left 3x3 used).
Frames are sorted numerically by N; timestamps are N / 30 s.

Colour is larger than depth by design: ``color_resize`` is True, so ingest resizes colour to the
depth size (the intrinsics are the depth camera's).
"""

from __future__ import annotations

from pathlib import Path

from pipeline.sources import common
from pipeline.sources.base import SourceSequence

DEPTH_SCALE = 1000.0


def looks_like(path: Path) -> bool:
    """A folder with ``color/``, ``depth/`` and ``intrinsic/``."""
    return all((path / sub).is_dir() for sub in ("color", "depth", "intrinsic"))


def open(path: Path) -> SourceSequence:  # every reader module has open()
    """Open a ScanNet exported-frames folder (see the module docstring)."""
    root = common.require_dir(Path(path), "ScanNet folder")
    colors = common.numbered_files(
        common.require_dir(root / "color", "color folder"), r"(\d+)\.jpg"
    )
    depths = common.numbered_files(
        common.require_dir(root / "depth", "depth folder"), r"(\d+)\.png"
    )
    ids = common.pair_numbered(colors, depths)
    k_path = root / "intrinsic" / "intrinsic_depth.txt"
    k = common.read_matrix(k_path, 4, 4)
    width, height = common.image_size(depths[ids[0]]) if ids else (1, 1)
    intr = common.intrinsics_from_k(k_path, k, width, height)
    files = [k_path]
    poses = common.read_optional_pose_files(
        [root / "pose" / f"{ident}.txt" for ident in ids], files
    )
    frames = common.numbered_frames(ids, colors, depths, poses)
    extra = {
        "pose_convention": "pose/N.txt camera-to-world, OpenCV frame, used as stored; "
        "-inf/nan -> none"
    }
    return common.build_sequence(
        "scannet", root, intr, DEPTH_SCALE, frames, files, color_resize=True, extra=extra
    )
