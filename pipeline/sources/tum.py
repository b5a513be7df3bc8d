"""TUM RGB-D reader.

Layout: ``rgb.txt`` and ``depth.txt`` (lines ``timestamp relative/path``, ``#`` comments), optional
``groundtruth.txt`` (``t tx ty tz qx qy qz qw``). Depth is uint16 PNG at 5000 units per metre.
The project's synthetic scenes (``synth.json`` beside them) carry their ground-truth mesh as
``mesh.ply``.

- Each depth is associated one-to-one with the nearest rgb timestamp within ``max_time_diff``
  (greedy by smallest difference, as TUM's ``associate.py``). A frame's ``timestamp`` is its rgb
  timestamp; frames are sorted by it.
- A frame's pose is the ground-truth entry nearest to that timestamp within ``max_time_diff``,
  else None. TUM poses are camera-to-world in the OpenCV optical frame already: used as they are.
- Intrinsics: ``intrinsics.json`` in the folder (``fx fy cx cy width height``, optional
  ``depth_scale``; the project's synthetic generator writes it), else the Freiburg camera named by
  the folder (``freiburg1/2/3``, 640x480), else an error.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import InputError
from pipeline.sources import common
from pipeline.sources.base import Intrinsics, SourceFrame, SourceSequence
from spslam.traj_metrics import associate

DEPTH_SCALE = 5000.0
FREIBURG = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}


def looks_like(path: Path) -> bool:
    """A folder holding ``rgb.txt`` and ``depth.txt``."""
    return path.is_dir() and (path / "rgb.txt").is_file() and (path / "depth.txt").is_file()


def read_list(path: Path) -> tuple[list[float], list[Path]]:
    """A ``timestamp relative/path`` list -> (timestamps, absolute paths). Listed files must
    exist."""
    times, paths, seen = [], [], set()
    for lineno, tokens in common.read_rows(path):
        if len(tokens) < 2:
            raise InputError(path, f"line {lineno}: expected 'timestamp path'")
        times.append(common.parse_floats(tokens[:1], path, lineno)[0])
        if times[-1] in seen:
            warnings.warn(
                f"{path}: line {lineno}: timestamp {tokens[0]} appears twice; the "
                "association keeps one frame of the two",
                stacklevel=2,
            )
        seen.add(times[-1])
        file = path.parent / tokens[1]
        if not file.is_file():
            raise InputError(file, f"listed in {path.name} line {lineno} but does not exist")
        paths.append(file)
    return times, paths


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``t tx ty tz qx qy qz qw`` lines -> (sorted times (N,), camera-to-world poses (N, 4, 4))."""
    rows, linenos = [], []
    for lineno, tokens in common.read_rows(path):
        values = common.parse_floats(tokens, path, lineno)
        if len(values) != 8 or not np.all(np.isfinite(values)):
            raise InputError(
                path, f"line {lineno}: expected 8 finite numbers 't tx ty tz qx qy qz qw'"
            )
        rows.append(values)
        linenos.append(lineno)
    data = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    data[:, 4:8] = common.unit_quaternions(data[:, 4:8], path, linenos)
    data = data[np.argsort(data[:, 0], kind="stable")]
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    if len(data):
        poses[:, :3, :3] = Rotation.from_quat(data[:, 4:8]).as_matrix()  # scipy order: x y z w
        poses[:, :3, 3] = data[:, 1:4]
    return data[:, 0], poses


def read_intrinsics(root: Path) -> tuple[Intrinsics, float, Path | None]:
    """(intrinsics, depth scale, the file read or None) for a TUM-layout folder."""
    path = root / "intrinsics.json"
    if path.exists():
        data = common.read_json(path)
        missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in data]
        if missing:
            raise InputError(path, f"malformed intrinsics: missing {', '.join(missing)}")
        intr = common.make_intrinsics(
            path, *(data[k] for k in ("fx", "fy", "cx", "cy", "width", "height"))
        )
        scale = data.get("depth_scale", DEPTH_SCALE)
        if not isinstance(scale, (int, float)) or isinstance(scale, bool) or not scale > 0:
            raise InputError(
                path, f"malformed intrinsics: depth_scale {scale!r} is not a positive number"
            )
        return intr, float(scale), path
    for name, (fx, fy, cx, cy) in FREIBURG.items():
        if name in root.resolve().name:
            return Intrinsics(fx, fy, cx, cy, 640, 480), DEPTH_SCALE, None
    raise InputError(
        root,
        "missing intrinsics: no intrinsics.json and the folder name names no freiburg1/2/3 camera",
    )


def open(
    path: Path, max_time_diff: float = 0.02
) -> SourceSequence:  # every reader module has open()
    """Open a TUM RGB-D folder (see the module docstring)."""
    root = common.require_dir(Path(path), "TUM folder")
    intr, scale, intr_file = read_intrinsics(root)
    rgb_list, depth_list = root / "rgb.txt", root / "depth.txt"
    rgb_t, rgb_p = read_list(rgb_list)
    depth_t, depth_p = read_list(depth_list)
    if not rgb_t or not depth_t:
        raise InputError(rgb_list if not rgb_t else depth_list, "empty sequence: lists no images")
    d_idx, r_idx = associate(depth_t, rgb_t, max_time_diff)  # in rgb time order
    pairs = list(zip(d_idx.tolist(), r_idx.tolist(), strict=True))
    if not pairs:
        raise InputError(
            depth_list, f"no depth timestamp within {max_time_diff} s of any rgb timestamp"
        )
    files = [rgb_list, depth_list] + ([intr_file] if intr_file else [])
    gt_path = root / "groundtruth.txt"
    gt_t, gt_poses = (np.zeros(0), np.zeros((0, 4, 4)))
    if gt_path.exists():
        gt_t, gt_poses = read_groundtruth(gt_path)
        files.append(gt_path)
    frames = []
    for k, (d, r) in enumerate(pairs):
        g = common.nearest_index(gt_t, rgb_t[r], max_time_diff)
        frames.append(
            SourceFrame(
                index=k,
                timestamp=rgb_t[r],
                color_path=rgb_p[r],
                depth_path=depth_p[d],
                pose=None if g is None else gt_poses[g].copy(),
            )
        )
    extra = {
        "pose_convention": "TUM ground truth, camera-to-world OpenCV frame, used as stored",
        "timestamps": "rgb timestamps; depth associated within %g s" % max_time_diff,
    }
    mesh = root / "mesh.ply"  # the ground-truth mesh of `spslam-pipeline synth`'s layout
    gt_mesh = mesh if (root / "synth.json").is_file() and mesh.is_file() else None
    return common.build_sequence(
        "tum", root, intr, scale, frames, files, extra=extra, gt_mesh=gt_mesh
    )
