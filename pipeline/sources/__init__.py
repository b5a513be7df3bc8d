"""Readers of raw RGB-D recordings. Each format has a module with ``open(path, **opts) ->
SourceSequence`` and ``looks_like(path) -> bool``; :func:`open_source` picks one.

Formats (``FORMATS``): TUM RGB-D, Replica (NICE-SLAM packaging), ScanNet exported frames,
7-Scenes, Neural RGB-D synthetic, Redwood / Open3D, ROS 2 bags (sqlite3 or MCAP).
Decode a frame's images with :mod:`pipeline.sources.images`.
"""

from __future__ import annotations

import inspect
from pathlib import Path

from pipeline.errors import InputError
from pipeline.sources import neuralrgbd, redwood, replica, rosbag, scannet, sevenscenes, tum
from pipeline.sources.base import Intrinsics, SourceFrame, SourceSequence

FORMATS = ("tum", "replica", "scannet", "7scenes", "neuralrgbd", "redwood", "rosbag")

READERS = {
    "tum": tum,
    "replica": replica,
    "scannet": scannet,
    "7scenes": sevenscenes,
    "neuralrgbd": neuralrgbd,
    "redwood": redwood,
    "rosbag": rosbag,
}

# Most specific layouts first: ScanNet (color/ depth/ intrinsic/) must win over Redwood (color/ depth/).
DETECT_ORDER = ("rosbag", "tum", "replica", "scannet", "neuralrgbd", "7scenes", "redwood")

__all__ = ["FORMATS", "Intrinsics", "SourceFrame", "SourceSequence", "detect_format", "open_source"]


def detect_format(path: Path) -> str:
    """The name (one of ``FORMATS``) of the first layout that ``path`` fits, in ``DETECT_ORDER``.
    InputError when the path does not exist or no layout fits."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "does not exist")
    for name in DETECT_ORDER:
        if READERS[name].looks_like(path):
            return name
    raise InputError(path, f"no known dataset layout found (formats: {', '.join(FORMATS)})")


def open_source(path: Path, fmt: str = "auto", max_time_diff: float = 0.02, **opts) -> SourceSequence:
    """Open a recording as a SourceSequence. ``fmt`` is one of ``FORMATS`` or ``"auto"``
    (:func:`detect_format`). ``max_time_diff`` (seconds) is used by the time-stamped formats (tum,
    rosbag); other ``opts`` go to the reader (``color_topic`` / ``depth_topic`` / ``info_topic`` for
    rosbag); an option the reader does not take is an InputError."""
    path = Path(path)
    if fmt == "auto":
        fmt = detect_format(path)
    if fmt not in READERS:
        raise InputError(path, f"unknown format {fmt!r} (formats: {', '.join(FORMATS)})")
    reader = READERS[fmt].open
    params = inspect.signature(reader).parameters
    unused = sorted(k for k in opts if k not in params)
    if unused:
        raise InputError(path, f"option {', '.join(f'ingest.{k}' for k in unused)} does not apply to a {fmt} "
                               "source (ROS 2 bags only)")
    if "max_time_diff" in params:
        opts["max_time_diff"] = max_time_diff
    return reader(path, **opts)
