"""TUM trajectory files (``t tx ty tz qx qy qz qw``), camera-to-world in the OpenCV camera frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import InputError
from pipeline.sources.common import read_text, unit_quaternions


def write_tum(path: Path, timestamps, poses: np.ndarray) -> None:
    """Write (N,) timestamps and (N,4,4) camera-to-world poses as a TUM trajectory."""
    poses = np.asarray(poses, dtype=np.float64)
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    q[q[:, 3] < 0] *= -1
    with open(path, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw (camera-to-world, OpenCV camera frame)\n")
        for t, T, qi in zip(timestamps, poses, q, strict=True):
            vals = " ".join(f"{v:.9f}" for v in (*T[:3, 3], *qi))
            f.write(f"{float(t):.6f} {vals}\n")


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(N,) timestamps and (N,4,4) poses from a TUM trajectory; bad lines are an InputError."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such trajectory file")
    ts, rows, linenos = [], [], []
    for lineno, line in enumerate(read_text(path).splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            vals = [float(x) for x in parts]
        except ValueError:
            raise InputError(path, f"line {lineno}: not numbers") from None
        if len(vals) != 8:
            raise InputError(path, f"line {lineno}: expected 8 values, got {len(vals)}")
        ts.append(vals[0])
        rows.append(vals[1:])
        linenos.append(lineno)
    if not rows:
        raise InputError(path, "empty trajectory")
    arr = np.array(rows)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(unit_quaternions(arr[:, 3:], path, linenos)).as_matrix()
    poses[:, :3, 3] = arr[:, :3]
    return np.array(ts), poses
