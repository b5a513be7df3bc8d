"""Per-frame health of the SLAM loop and a verdict on the whole scan, without ground truth.

Every tracked frame gets four measures (:class:`FrameHealth`), each compared with a threshold of
:class:`spslam.config.HealthConfig`; a frame over a threshold is flagged with the reason's name:

- ``low_depth``: the fraction of its pixels with depth in [volume.min_depth, volume.max_depth]
  is under ``min_depth_fraction`` (a frame without any usable depth, skipped by the loop, is
  flagged so too);
- ``loss_spike``: its tracking loss over the median of the last ``loss_window`` tracked frames'
  losses is above ``loss_ratio`` (the frame does not fit the map where the tracker left it);
- ``pose_jump``: the tracked pose moved more than ``jump_m`` metres or ``jump_deg`` degrees away
  from the constant-velocity prediction it started from (not measured without one: frame 1,
  whose start is frame 0's pose, or with ``tracking.const_velocity`` off);
- ``off_map``: under ``min_map_hit`` of its depth pixels (every ``hit_stride``-th per axis),
  placed with the tracked pose, land in allocated voxels of the map built so far;
- ``weak_geometry``: the frame's surfaces leave a direction of translation almost unconstrained
  (the smallest eigenvalue of its normals' scatter, :mod:`spslam.constraint`, under
  ``min_geometry``: two walls, a floor and a wall), so depth cannot say where the camera moved
  along it. Not a failure itself, a stretch where tracking leans on colour and the prediction.

The verdict (:func:`scan_verdict`) is ``failed`` when at least ``failed_fraction`` of the frames
are flagged for a failure (any reason but ``weak_geometry``), or ``failed_run`` frames of a run
(consecutive but for single unflagged frames, ``failed_gap``) with at least one of them flagged
for more than its loss (``low_depth``, ``pose_jump`` or ``off_map``;
``health.loss_alone_fails`` lifts that); ``suspect`` when at least ``suspect_frames`` are
flagged for any reason, else ``ok``; it names the reasons and the flagged frames. The tracking
loss climbs 20-50x over ten to twenty frames by itself when the camera turns to content no frame
has encoded yet (and at the start of a scan, from the level of the first map's 300 iterations
on frame 0): alone, such a run is a stretch to look at, not a failure; a tracker that lost the
camera also jumps to catch up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from spslam.config import HealthConfig
from spslam.geometry import backproject, pose7_to_matrix

REASONS = ("low_depth", "loss_spike", "pose_jump", "off_map", "weak_geometry")
WARNINGS = ("weak_geometry",)
"""Reasons that make a scan suspect but never failed."""
LOSS_ONLY = ("loss_spike",)
"""Reasons whose run alone does not fail a scan (unless ``health.loss_alone_fails``)."""


@dataclass
class FrameHealth:
    """The measures of one frame (NaN where not measured: frame 0, a skipped frame, tracking
    disabled, too little loss history)."""

    depth_fraction: float = math.nan
    loss_ratio: float = math.nan
    jump_m: float = math.nan
    jump_deg: float = math.nan
    map_hit: float = math.nan
    geometry: float = math.nan

    def flags(self, hc: HealthConfig) -> list[str]:
        """The names (of :data:`REASONS`, in that order) of the thresholds this frame breaks; a
        NaN measure breaks none."""
        out = []
        if self.depth_fraction < hc.min_depth_fraction:
            out.append("low_depth")
        if self.loss_ratio > hc.loss_ratio:
            out.append("loss_spike")
        if self.jump_m > hc.jump_m or self.jump_deg > hc.jump_deg:
            out.append("pose_jump")
        if self.map_hit < hc.min_map_hit:
            out.append("off_map")
        if self.geometry < hc.min_geometry:
            out.append("weak_geometry")
        return out


def depth_fraction(depth: Tensor, min_depth: float, max_depth: float) -> float:
    """Fraction of the (H, W) depth's pixels within [min_depth, max_depth] (0 for no pixels)."""
    if depth.numel() == 0:
        return 0.0
    valid = (depth >= min_depth) & (depth <= max_depth)
    return float(valid.float().mean())


def loss_ratio(loss: float, history: list[float], window: int, min_history: int) -> float:
    """``loss`` over the median of the last ``window`` finite losses of ``history``; NaN with
    fewer than ``min_history`` of them, a non-finite loss or a zero median."""
    past = [x for x in history if math.isfinite(x)][-window:]
    if len(past) < max(min_history, 1) or not math.isfinite(loss):
        return math.nan
    med = float(torch.tensor(past, dtype=torch.float64).median())
    return loss / med if med > 0 else math.nan


def pose_jump(start: Tensor, pose: Tensor) -> tuple[float, float]:
    """(metres, degrees) between two (7,) poses: the distance of the camera centres and the
    angle of the relative rotation."""
    a, b = pose7_to_matrix(start.detach().double()), pose7_to_matrix(pose.detach().double())
    metres = float((a[:3, 3] - b[:3, 3]).norm())
    cos = ((a[:3, :3].T @ b[:3, :3]).trace() - 1.0) / 2.0
    return metres, math.degrees(math.acos(float(cos.clamp(-1.0, 1.0))))


def _frame_points(volume, depth: Tensor, K: Tensor, pose: Tensor, min_depth: float,
                  max_depth: float, stride: int) -> Tensor | None:
    """The depth's valid pixels (every ``stride``-th per axis) back-projected with ``pose``, on
    the volume's device; None when the volume is empty or no pixel is valid."""
    if volume.num_voxels == 0:
        return None
    Ks = K.detach().clone().float()
    Ks[:2] /= stride  # pixel centres at integers: u = stride * u_s
    pts, _ = backproject(depth[::stride, ::stride].float(), Ks, pose.detach().float(),
                         min_depth, max_depth)
    return pts.to(volume.embeddings.device) if pts.shape[0] else None


def map_hit(volume, depth: Tensor, K: Tensor, pose: Tensor, min_depth: float,
            max_depth: float, stride: int) -> float:
    """Fraction of the depth's valid pixels (every ``stride``-th per axis), back-projected with
    ``pose`` (7,), that lie in allocated voxels of ``volume`` (all 8 corners allocated); NaN when
    the volume is empty or no pixel is valid.

    Args:
        volume: :class:`spslam.volume.SparseVolume`; depth: (H, W) metres; K: (3, 3).
    """
    pts = _frame_points(volume, depth, K, pose, min_depth, max_depth, stride)
    if pts is None:
        return math.nan
    with torch.no_grad():
        _, _, valid = volume.query_valid(pts)
    return float(valid.float().mean())


def map_seen(volume, depth: Tensor, K: Tensor, pose: Tensor, min_depth: float,
             max_depth: float, stride: int) -> float:
    """Like :func:`map_hit`, the fraction of the points in voxels earlier frames observed
    (:meth:`spslam.volume.SparseVolume.encoded`: all 8 corners settled), not only allocated; NaN
    when the volume is empty or no pixel is valid."""
    pts = _frame_points(volume, depth, K, pose, min_depth, max_depth, stride)
    return math.nan if pts is None else float(volume.encoded(pts).float().mean())


@dataclass
class ScanVerdict:
    """The scan-level verdict (plain data through :meth:`as_dict`)."""

    verdict: str
    """ok, suspect or failed."""
    reason: str
    flagged_frames: list[int] = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    """Flagged frames per reason."""

    def as_dict(self) -> dict:
        return {"verdict": self.verdict, "reason": self.reason,
                "flagged_frames": list(self.flagged_frames), "counts": dict(self.counts)}


def _runs(frames: list[int], gap: int = 0) -> list[list[int]]:
    """The runs of sorted ids ``frames``: ids at most ``gap`` missing ids apart join a run."""
    out: list[list[int]] = []
    for f in frames:
        if out and f - out[-1][-1] <= gap + 1:
            out[-1].append(f)
        else:
            out.append([f])
    return out


def _run_text(run: list[int]) -> str:
    """"12 in a row from frame 5", or "10 of frames 124-135" for a run with gaps."""
    if run[-1] - run[0] + 1 == len(run):
        return f"{len(run)} in a row from frame {run[0]}"
    return f"{len(run)} of frames {run[0]}-{run[-1]}"


def _longest(runs: list[list[int]]) -> list[int]:
    """The longest of ``runs`` (the first of equals); [] for none."""
    return max(runs, key=len, default=[])


def scan_verdict(frame_flags: list[list[str]], hc: HealthConfig) -> ScanVerdict:
    """The verdict over the scan's frames, given each frame's flags (index = frame id)."""
    n = len(frame_flags)
    flagged = [k for k, f in enumerate(frame_flags) if f]
    counts = {r: sum(r in f for f in frame_flags) for r in REASONS}
    counts = {r: c for r, c in counts.items() if c}
    if not flagged:
        return ScanVerdict("ok", f"no frame of {n} flagged")
    what = ", ".join(f"{r} {c}" for r, c in counts.items())
    reason = f"{len(flagged)} of {n} frames flagged ({what})"
    failing = [k for k, f in enumerate(frame_flags) if set(f) - set(WARNINGS)]
    more = set(WARNINGS) | set(LOSS_ONLY)
    backed: list[list[int]] = []
    alone: list[list[int]] = []  # runs of loss spikes and nothing more
    for r in _runs(failing, hc.failed_gap):
        supported = hc.loss_alone_fails or any(set(frame_flags[k]) - more for k in r)
        (backed if supported else alone).append(r)
    run = _longest(backed)
    if len(run) >= hc.failed_run:
        return ScanVerdict("failed", f"{reason}; {_run_text(run)}", flagged, counts)
    if len(failing) >= hc.failed_fraction * n:
        return ScanVerdict("failed", f"{reason}: at least {hc.failed_fraction:.0%} of the scan",
                           flagged, counts)
    verdict = "suspect" if len(flagged) >= hc.suspect_frames else "ok"
    loss_run = _longest(alone)
    if len(loss_run) >= hc.failed_run:
        reason += (f"; {_run_text(loss_run)} with {', '.join(LOSS_ONLY)} alone (no low_depth, "
                   "pose_jump or off_map among them: not a failure)")
    return ScanVerdict(verdict, reason, flagged, counts)
