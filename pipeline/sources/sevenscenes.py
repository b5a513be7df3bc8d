"""Microsoft 7-Scenes reader (also fits other recordings in the same layout).

Layout, in one folder: ``frame-XXXXXX.color.png`` or ``frame-XXXXXX.color.jpg`` (12-Scenes and
several 7-Scenes exports ship JPEG; where both exist for a frame the lossless PNG is read),
``frame-XXXXXX.depth.png`` (uint16 millimetres; 0 and 65535 mean no measurement ->
``depth_invalid = (0, 65535)``), ``frame-XXXXXX.pose.txt`` (4x4 camera-to-world, OpenCV frame,
used as stored; a missing pose file gives None).

Frame ids may be non-contiguous (some recordings keep every other frame). Frames are sorted by id;
``SourceFrame.index`` is the 0-based position and the id is kept in the timestamp as id / 30 s
(the Kinect's 30 Hz), so ``round(timestamp * 30)`` gives the id back.

Intrinsics: ``camera-intrinsics.txt`` or ``intrinsics.K.txt`` (a 3x3 K) when present, else
585 585 320 240; the size is the first depth image's (640x480 for 7-Scenes).
"""

from __future__ import annotations

from pathlib import Path

from pipeline.errors import InputError
from pipeline.sources import common
from pipeline.sources.base import Intrinsics, SourceSequence

DEPTH_SCALE = 1000.0
DEFAULT_K = (585.0, 585.0, 320.0, 240.0)
K_FILES = ("camera-intrinsics.txt", "intrinsics.K.txt")


def looks_like(path: Path) -> bool:
    """A folder holding ``frame-*.depth.png`` files."""
    return path.is_dir() and any(path.glob("frame-*.depth.png"))


def color_files(root: Path, has_depth: bool) -> dict[int, Path]:
    """``{id: colour image}``: ``frame-*.color.png``, else ``frame-*.color.jpg`` for that id.
    InputError naming the folder when it has depth images but colour images of neither kind."""
    colors = common.numbered_files(root, r"frame-(\d+)\.color\.jpe?g")
    colors.update(common.numbered_files(root, r"frame-(\d+)\.color\.png"))
    if has_depth and not colors:
        raise InputError(root, "7-Scenes folder has frame-*.depth.png but no colour images "
                               "(neither frame-*.color.png nor frame-*.color.jpg)")
    return dict(sorted(colors.items()))


def read_intrinsics(root: Path, width: int, height: int) -> tuple[Intrinsics, Path | None]:
    """(intrinsics, the file read or None) for images of ``width`` x ``height``."""
    k_path = common.first_existing(root / name for name in K_FILES)
    if k_path is None:
        return common.make_intrinsics(root, *DEFAULT_K, width, height), None
    return common.intrinsics_from_k(k_path, common.read_matrix(k_path, 3, 3), width, height), k_path


def open(path: Path) -> SourceSequence:  # every reader module has open()
    """Open a 7-Scenes-layout folder (see the module docstring)."""
    root = common.require_dir(Path(path), "7-Scenes folder")
    depths = common.numbered_files(root, r"frame-(\d+)\.depth\.png")
    colors = color_files(root, bool(depths))
    ids = common.pair_numbered(colors, depths)
    width, height = common.image_size(depths[ids[0]]) if ids else (640, 480)
    intr, k_path = read_intrinsics(root, width, height)
    files = [k_path] if k_path else []
    pose_paths = [
        depths[i].with_name(depths[i].name.replace(".depth.png", ".pose.txt")) for i in ids
    ]
    poses = common.read_optional_pose_files(pose_paths, files)
    frames = common.numbered_frames(ids, colors, depths, poses)
    extra = {
        "pose_convention": "frame-*.pose.txt camera-to-world, OpenCV frame, used as stored",
        "timestamps": "frame id / 30 s",
    }
    return common.build_sequence(
        "7scenes", root, intr, DEPTH_SCALE, frames, files, depth_invalid=(0, 65535), extra=extra
    )
