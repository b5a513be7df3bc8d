"""Helpers shared by the raw-format readers: text and matrix parsing, numbered-file listing,
timestamp association, intrinsics validation and sequence assembly.

Every problem with the input is raised as :class:`~pipeline.errors.InputError` naming the file
(and the line, for text files), never as a bare exception or a silent default.
"""

from __future__ import annotations

import json
import math
import re
import warnings
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from pipeline.errors import InputError
from pipeline.sources.base import Intrinsics, SourceFrame, SourceSequence

FRAME_RATE = 30.0
"""Frame rate assumed for layouts that number frames instead of time-stamping them: such a frame's
timestamp is ``id / FRAME_RATE`` seconds, with ``id`` the number in its file name."""

_SPLIT = re.compile(r"[\s,]+")


# --------------------------------------------------------------------------- files and text


def require_dir(path: Path, what: str = "folder") -> Path:
    """Return ``path`` if it is a directory, else raise InputError."""
    if not path.is_dir():
        raise InputError(path, f"missing {what}" if not path.exists() else f"not a {what}")
    return path


def require_file(path: Path, what: str = "file") -> Path:
    """Return ``path`` if it is a regular file, else raise InputError."""
    if not path.is_file():
        raise InputError(path, f"missing {what}" if not path.exists() else f"not a {what}")
    return path


def read_text(path: Path) -> str:
    """The file's text (UTF-8); InputError when missing or unreadable."""
    require_file(path)
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read file ({exc.__class__.__name__})") from None


def read_json(path: Path) -> dict:
    """Parse a JSON object; InputError when unparsable or not an object."""
    try:
        data = json.loads(read_text(path))
    except json.JSONDecodeError as exc:
        raise InputError(path, f"unparsable JSON (line {exc.lineno}: {exc.msg})") from None
    if not isinstance(data, dict):
        raise InputError(path, "expected a JSON object")
    return data


def read_rows(path: Path) -> list[tuple[int, list[str]]]:
    """Non-empty, non-comment (``#``) lines as ``(1-based line number, tokens)``; tokens are
    separated by whitespace or commas."""
    rows = []
    for lineno, line in enumerate(read_text(path).splitlines(), start=1):
        line = line.strip()
        if line and not line.startswith("#"):
            rows.append((lineno, [t for t in _SPLIT.split(line) if t]))
    return rows


def parse_floats(tokens: Sequence[str], path: Path, lineno: int) -> list[float]:
    """Tokens as floats (``inf``/``nan`` allowed); InputError naming the line otherwise."""
    try:
        return [float(t) for t in tokens]
    except ValueError:
        raise InputError(
            path, f"line {lineno}: cannot parse numbers from {' '.join(tokens)!r}"
        ) from None


def read_matrix(path: Path, rows: int, cols: int) -> np.ndarray:
    """A text file holding exactly ``rows * cols`` numbers, row-major -> (rows, cols) float64."""
    values: list[float] = []
    for lineno, tokens in read_rows(path):
        values += parse_floats(tokens, path, lineno)
    if len(values) != rows * cols:
        raise InputError(
            path, f"expected a {rows}x{cols} matrix ({rows * cols} numbers), found {len(values)}"
        )
    return np.asarray(values, dtype=np.float64).reshape(rows, cols)


# --------------------------------------------------------------------------- poses


def as_pose(matrix: np.ndarray, path: Path, where: str = "") -> np.ndarray | None:
    """Validate a 4x4 camera-to-world matrix. Returns None when it holds non-finite values (the
    datasets' marker of an invalid pose); InputError when it is finite but not a rigid transform."""
    if not np.all(np.isfinite(matrix)):
        return None
    prefix = f"{where}: " if where else ""
    if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise InputError(
            path, f"{prefix}pose bottom row is {matrix[3].tolist()}, expected [0, 0, 0, 1]"
        )
    rot = matrix[:3, :3]
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-2) or np.linalg.det(rot) < 0:
        raise InputError(path, f"{prefix}pose rotation is not orthonormal")
    return matrix.copy()


def read_pose_file(path: Path) -> np.ndarray | None:
    """One 4x4 camera-to-world matrix in a text file (None when non-finite)."""
    return as_pose(read_matrix(path, 4, 4), path)


def read_pose_blocks(
    path: Path, lines_per_pose: int, header: bool = False
) -> list[tuple[list[str], np.ndarray | None]]:
    """A text file of consecutive 4x4 matrices, each written over ``lines_per_pose`` lines (1: 16
    numbers per line; 4: one matrix row per line), each optionally preceded by a header line.

    Returns ``(header tokens or [], pose or None)`` per block; errors name the offending line.
    """
    rows = read_rows(path)
    block = lines_per_pose + (1 if header else 0)
    if len(rows) % block:
        lineno = rows[-1][0]
        raise InputError(
            path, f"line {lineno}: incomplete pose ({len(rows) % block} of {block} lines)"
        )
    out = []
    for start in range(0, len(rows), block):
        head = rows[start][1] if header else []
        values: list[float] = []
        for lineno, tokens in rows[start + (1 if header else 0) : start + block]:
            nums = parse_floats(tokens, path, lineno)
            if len(nums) != 16 // lines_per_pose:
                raise InputError(
                    path,
                    f"line {lineno}: expected {16 // lines_per_pose} numbers, found {len(nums)}",
                )
            values += nums
        first = rows[start][0]
        out.append((head, as_pose(np.asarray(values).reshape(4, 4), path, f"line {first}")))
    return out


def read_optional_pose_files(paths: Sequence[Path], files: list[Path]) -> list[np.ndarray | None]:
    """One pose per path: the 4x4 matrix in it, or None when the file is absent or non-finite.
    Files that exist are appended to ``files`` (the provenance list)."""
    poses = []
    for path in paths:
        if path.exists():
            files.append(path)
            poses.append(read_pose_file(path))
        else:
            poses.append(None)
    return poses


def poses_for(
    poses: Sequence[np.ndarray | None], ids: Sequence[int], path: Path
) -> list[np.ndarray | None]:
    """Pick ``poses[id]`` for each frame id; InputError when the file has too few poses."""
    if ids and max(ids) >= len(poses):
        raise InputError(path, f"has {len(poses)} poses but frame {max(ids)} needs one")
    return [poses[i] for i in ids]


# --------------------------------------------------------------------------- numbered files


def numbered_files(folder: Path, pattern: str) -> dict[int, Path]:
    """Files in ``folder`` whose name fully matches ``pattern`` (one group: the frame number),
    as ``{number: path}`` sorted numerically."""
    regex = re.compile(pattern)
    found = {}
    for entry in folder.iterdir():
        match = regex.fullmatch(entry.name)
        if match and entry.is_file():
            found[int(match.group(1))] = entry
    return dict(sorted(found.items()))


def pair_numbered(colors: dict[int, Path], depths: dict[int, Path]) -> list[int]:
    """Frame ids present in both maps, sorted; InputError naming an image without its partner."""
    for ident, path in depths.items():
        if ident not in colors:
            raise InputError(path, "no matching colour image")
    for ident, path in colors.items():
        if ident not in depths:
            raise InputError(path, "no matching depth image")
    return sorted(depths)


def numbered_frames(
    ids: Sequence[int],
    colors: dict[int, Path],
    depths: dict[int, Path],
    poses: Sequence[np.ndarray | None] | None = None,
) -> list[SourceFrame]:
    """SourceFrames for numbered layouts: ``index`` is the position, ``timestamp`` is
    id / FRAME_RATE."""
    return [
        SourceFrame(
            index=k,
            timestamp=ident / FRAME_RATE,
            color_path=colors[ident],
            depth_path=depths[ident],
            pose=None if poses is None else poses[k],
        )
        for k, ident in enumerate(ids)
    ]


# --------------------------------------------------------------------------- timestamps


def nearest_index(times: np.ndarray, t: float, max_diff: float) -> int | None:
    """Index of the value of sorted ``times`` nearest to ``t``, or None if none is within
    max_diff."""
    if len(times) == 0:
        return None
    k = int(np.searchsorted(times, t))
    best = min((c for c in (k - 1, k) if 0 <= c < len(times)), key=lambda c: abs(times[c] - t))
    return best if abs(times[best] - t) <= max_diff else None


# --------------------------------------------------------------------------- intrinsics


def make_intrinsics(path: Path, fx, fy, cx, cy, width, height) -> Intrinsics:
    """Validated Intrinsics: finite numbers, positive focal lengths, positive integer size."""
    try:
        vals = [float(v) for v in (fx, fy, cx, cy)]
        w, h = float(width), float(height)
    except (TypeError, ValueError):
        raise InputError(path, "malformed intrinsics: values are not numbers") from None
    if not all(math.isfinite(v) for v in vals + [w, h]):
        raise InputError(path, "malformed intrinsics: non-finite value")
    if vals[0] <= 0 or vals[1] <= 0:
        raise InputError(
            path, f"malformed intrinsics: non-positive focal length fx={vals[0]} fy={vals[1]}"
        )
    if w <= 0 or h <= 0 or w != int(w) or h != int(h):
        raise InputError(
            path, f"malformed intrinsics: image size {width}x{height} is not positive integers"
        )
    return Intrinsics(vals[0], vals[1], vals[2], vals[3], int(w), int(h))


def intrinsics_from_k(path: Path, k: np.ndarray, width: int, height: int) -> Intrinsics:
    """Intrinsics from a 3x3 (or larger, top-left used) camera matrix; InputError when skewed."""
    k = np.asarray(k, dtype=np.float64)[:3, :3]
    if k[0, 1] != 0 or k[1, 0] != 0 or k[2, 0] != 0 or k[2, 1] != 0:
        raise InputError(
            path, "malformed intrinsics: camera matrix is not of the form [fx 0 cx; 0 fy cy; 0 0 1]"
        )
    return make_intrinsics(path, k[0, 0], k[1, 1], k[0, 2], k[1, 2], width, height)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file; InputError when it cannot be decoded."""
    require_file(path, "image")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "cannot decode image")
    return int(img.shape[1]), int(img.shape[0])


def first_existing(candidates: Iterable[Path]) -> Path | None:
    """The first of ``candidates`` that is a file, or None."""
    return next((p for p in candidates if p.is_file()), None)


# --------------------------------------------------------------------------- sequence


def build_sequence(
    fmt: str,
    root: Path,
    intrinsics: Intrinsics,
    depth_scale: float,
    frames: list[SourceFrame],
    files: list[Path],
    **fields,
) -> SourceSequence:
    """A SourceSequence over an in-memory list of frames (paths, not images). Every frame's files
    are added to ``files``. InputError when the sequence is empty."""
    if not frames:
        raise InputError(root, "empty sequence: no frames found")
    all_files = list(files)
    for f in frames:
        all_files += [p for p in (f.color_path, f.depth_path) if p is not None]
    return SourceSequence(
        format=fmt,
        root=root,
        intrinsics=intrinsics,
        depth_scale=float(depth_scale),
        frames=lambda: iter(frames),
        num_frames=len(frames),
        files=all_files,
        **fields,
    )


def unit_quaternions(q: np.ndarray, path: Path, linenos: Sequence[int]) -> np.ndarray:
    """(N, 4) quaternions of the lines ``linenos`` of ``path``, normalised: InputError for a zero
    one, a warning naming the first line when any is not of unit length (off by over 1e-3)."""
    norms = np.linalg.norm(q, axis=1)
    if np.any(norms < 1e-6):
        raise InputError(path, f"line {linenos[int(np.argmax(norms < 1e-6))]}: zero quaternion")
    off = np.abs(norms - 1.0) > 1e-3
    if off.any():
        warnings.warn(
            f"{path}: {int(off.sum())} quaternion(s) not of unit length (first on line "
            f"{linenos[int(np.argmax(off))]}); normalised",
            stacklevel=2,
        )
    return q / norms[:, None]
