"""Trajectory metrics: timestamp association, closed-form alignment, ATE and RPE.

Conventions:

- Poses are camera-to-world 4x4 matrices in the OpenCV camera frame (x right, y down, z forward):
  ``p_world = R @ p_cam + t``. Positions are the translation column, in metres.
- Timestamps are seconds, as in a TUM trajectory (``t tx ty tz qx qy qz qw``).
- Every function is pure: inputs are copied to float64 on entry and never written to. Results are
  frozen dataclasses whose ``to_dict()`` is plain JSON-serialisable data, protocol included.

The protocol follows the TUM RGB-D benchmark tools (``associate.py``, ``evaluate_ate.py``,
``evaluate_rpe.py``): one-to-one association greedy by the smallest time difference, Horn/Umeyama
alignment of the estimated positions onto the ground truth, RMSE of the translational error.
Reconstruction metrics live in :mod:`spslam.recon_metrics`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = ["associate", "align", "ate", "rpe", "ATEResult", "RPEResult", "ALIGN_MODES"]

ALIGN_MODES = ("se3", "sim3", "none")


# ---------------------------------------------------------------------------------------------
# input checks


def _array(x, shape: tuple, name: str) -> np.ndarray:
    """A float64 copy of ``x`` with the given shape (``-1`` = any length); ValueError otherwise."""
    try:
        a = np.array(x, dtype=np.float64)  # always a copy: inputs are never aliased
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numeric, got {type(x).__name__}") from None
    if a.ndim != len(shape) or any(s != -1 and s != d for s, d in zip(shape, a.shape, strict=True)):
        want = "(" + ", ".join("N" if s == -1 else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return a


def _trajectory(t, poses, name: str) -> tuple[np.ndarray, np.ndarray]:
    t = _array(t, (-1,), f"t_{name}")
    poses = _array(poses, (-1, 4, 4), f"poses_{name}")
    if len(t) != len(poses):
        raise ValueError(f"t_{name} has {len(t)} stamps but poses_{name} has {len(poses)} poses")
    return t, poses


def _stats(e: np.ndarray) -> dict:
    return {
        "rmse": float(np.sqrt(np.mean(e**2))),
        "mean": float(np.mean(e)),
        "median": float(np.median(e)),
        "max": float(np.max(e)),
        "std": float(np.std(e)),
    }


def _plain(value):
    """Arrays and numpy scalars to lists and Python numbers, recursively."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


# ---------------------------------------------------------------------------------------------
# association and alignment


def associate(t_est, t_gt, max_diff: float = 0.02, offset: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one timestamp association, greedy by the smallest time difference: the one
    association of the project (trajectories against ground truth, colour against depth frames).

    The candidate pairs are all ``(i, j)`` with ``|t_est[i] + offset - t_gt[j]| <= max_diff``;
    they are taken in order of increasing difference (ties by ``t_gt`` then ``t_est``, as the TUM
    ``associate.py`` does), each stamp being used at most once.

    Args:
        t_est: (N,) estimated (or first) timestamps, seconds.
        t_gt: (M,) ground-truth (or second) timestamps, seconds.
        max_diff: the largest time difference of a pair, seconds (>= 0; 0 matches equal stamps).
        offset: added to ``t_est`` before matching, seconds.
    Returns:
        ``(idx_est, idx_gt)``: (K,) int64 index arrays, sorted by ground-truth time.
    """
    t_est = _array(t_est, (-1,), "t_est") + float(offset)
    t_gt = _array(t_gt, (-1,), "t_gt")
    if not max_diff >= 0:
        raise ValueError(f"max_diff must be >= 0, got {max_diff}")
    order = np.argsort(t_gt, kind="stable")
    sorted_gt = t_gt[order]
    lo = np.searchsorted(sorted_gt, t_est - max_diff, side="left")
    hi = np.searchsorted(sorted_gt, t_est + max_diff, side="right")
    counts = hi - lo
    ie = np.repeat(np.arange(len(t_est)), counts)
    ig = order[np.repeat(lo - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())]
    diff = np.abs(t_est[ie] - t_gt[ig])
    keep = diff <= max_diff
    ie, ig, diff = ie[keep], ig[keep], diff[keep]
    rank = np.lexsort((t_est[ie], t_gt[ig], diff))
    used_e = np.zeros(len(t_est), bool)
    used_g = np.zeros(len(t_gt), bool)
    pairs = []
    for k in rank:
        e, g = ie[k], ig[k]
        if not (used_e[e] or used_g[g]):
            used_e[e] = used_g[g] = True
            pairs.append((e, g))
    pairs.sort(key=lambda p: (t_gt[p[1]], p[1]))
    out = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    return out[:, 0].copy(), out[:, 1].copy()


def align(est_xyz, gt_xyz, mode: str = "se3") -> tuple[np.ndarray, np.ndarray, float]:
    """Closed-form least-squares alignment of ``est_xyz`` onto ``gt_xyz`` (Umeyama 1991).

    Minimises ``sum_i |gt_i - (s R est_i + t)|^2`` over rotations ``R`` (det +1: a reflection is
    never returned, even when the data would prefer one), translations ``t`` and, for ``"sim3"``
    only, a scale ``s > 0``. ``"se3"`` fixes ``s = 1``; ``"none"`` returns the identity.

    Args:
        est_xyz: (N, 3) estimated positions.
        gt_xyz: (N, 3) ground-truth positions, row-matched with ``est_xyz``.
        mode: ``"se3"``, ``"sim3"`` or ``"none"``.
    Returns:
        ``(R (3, 3), t (3,), s)``; the aligned positions are ``s * est_xyz @ R.T + t``.
    """
    if mode not in ALIGN_MODES:
        raise ValueError(f"align mode must be one of {ALIGN_MODES}, got {mode!r}")
    est = _array(est_xyz, (-1, 3), "est_xyz")
    gt = _array(gt_xyz, (-1, 3), "gt_xyz")
    if len(est) != len(gt):
        raise ValueError(f"est_xyz has {len(est)} points but gt_xyz has {len(gt)}")
    if mode == "none":
        return np.eye(3), np.zeros(3), 1.0
    if len(est) < 3:
        raise ValueError(f"{mode} alignment needs at least 3 matched positions, got {len(est)}")
    mu_e, mu_g = est.mean(0), gt.mean(0)
    de, dg = est - mu_e, gt - mu_g
    cov = dg.T @ de / len(est)
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0  # the reflection case: flip the weakest axis
    R = (U * S) @ Vt
    s = 1.0
    if mode == "sim3":
        var_e = np.mean(np.sum(de**2, axis=1))
        if var_e <= 1e-300:
            raise ValueError("sim3 alignment needs estimated positions that are not all equal")
        s = float(np.sum(D * S) / var_e)
    t = mu_g - s * R @ mu_e
    return R, t, s


_align_fn = align  # :func:`ate` takes a keyword argument named ``align``


# ---------------------------------------------------------------------------------------------
# ATE


@dataclass(frozen=True)
class ATEResult:
    """Absolute trajectory error (translational part) after alignment.

    Distances in metres. ``errors[k]`` is ``|gt_k - aligned_k|`` for the k-th matched pair;
    ``aligned_xyz = scale * est_xyz @ rotation.T + translation``.
    """

    rmse: float
    mean: float
    median: float
    max: float
    std: float
    errors: np.ndarray = field(repr=False)  # (K,)
    matched: int = 0
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3), repr=False)  # (3, 3)
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3), repr=False)  # (3,)
    scale: float = 1.0
    aligned_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)  # (K, 3)
    gt_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)  # (K, 3)
    idx_est: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)  # (K,)
    idx_gt: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)  # (K,)
    protocol: dict = field(default_factory=dict)

    def to_dict(self, arrays: bool = True) -> dict:
        """Plain JSON-serialisable data; ``arrays=False`` leaves out the per-frame arrays."""
        d = asdict(self)
        if not arrays:
            for k in ("errors", "aligned_xyz", "gt_xyz", "idx_est", "idx_gt"):
                d.pop(k)
        return _plain(d)


def ate(t_est, poses_est, t_gt, poses_gt, max_diff: float = 0.02, align: str = "se3",
        offset: float = 0.0) -> ATEResult:
    """Absolute trajectory error of an estimated trajectory against the ground truth.

    Stamps are associated with :func:`associate`, the matched estimated positions are aligned
    onto the ground-truth ones with :func:`align`, and the statistics of the position errors are
    returned. Only the translations enter (as in the TUM ``evaluate_ate.py``).

    Args:
        t_est: (N,) estimated timestamps, seconds.
        poses_est: (N, 4, 4) estimated camera-to-world poses (OpenCV camera frame).
        t_gt: (M,) ground-truth timestamps, seconds.
        poses_gt: (M, 4, 4) ground-truth camera-to-world poses.
        max_diff: association bound, seconds.
        align: ``"se3"`` (rigid, the default), ``"sim3"`` (with scale, for monocular) or ``"none"``.
        offset: time offset added to ``t_est``, seconds.
    Returns:
        :class:`ATEResult`, in metres.
    """
    t_est, poses_est = _trajectory(t_est, poses_est, "est")
    t_gt, poses_gt = _trajectory(t_gt, poses_gt, "gt")
    ie, ig = associate(t_est, t_gt, max_diff=max_diff, offset=offset)
    if len(ie) == 0:
        raise ValueError(f"no timestamps associate within max_diff={max_diff} s")
    est, gt = poses_est[ie, :3, 3], poses_gt[ig, :3, 3]
    R, t, s = _align_fn(est, gt, mode=align)
    aligned = s * est @ R.T + t
    err = np.linalg.norm(gt - aligned, axis=1)
    protocol = {"metric": "ate_translation", "unit": "m", "association": "greedy_min_diff",
                "max_diff_s": float(max_diff), "offset_s": float(offset), "align": align}
    return ATEResult(**_stats(err), errors=err, matched=int(len(ie)), rotation=R, translation=t,
                     scale=float(s), aligned_xyz=aligned, gt_xyz=gt, idx_est=ie, idx_gt=ig,
                     protocol=protocol)


# ---------------------------------------------------------------------------------------------
# RPE


@dataclass(frozen=True)
class RPEResult:
    """Relative pose error over pairs ``(i, j)`` of associated frames ``delta`` apart.

    ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` with ``P`` estimated and ``Q`` ground-truth poses;
    translation errors ``|t(E)|`` in metres, rotation errors ``angle(R(E))`` in degrees.
    """

    trans_rmse: float
    trans_mean: float
    trans_median: float
    trans_max: float
    rot_rmse: float
    rot_mean: float
    rot_median: float
    rot_max: float
    trans_errors: np.ndarray = field(repr=False)  # (P,) metres
    rot_errors: np.ndarray = field(repr=False)  # (P,) degrees
    pairs: int = 0
    protocol: dict = field(default_factory=dict)

    def to_dict(self, arrays: bool = True) -> dict:
        """Plain JSON-serialisable data; ``arrays=False`` leaves out the per-pair errors."""
        d = asdict(self)
        if not arrays:
            d.pop("trans_errors")
            d.pop("rot_errors")
        return _plain(d)


def _inv_rigid(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) inverses of rigid transforms."""
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3:])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def _rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """(P,) rotation angles in degrees of (P, 3, 3) rotation matrices (atan2: robust near 0)."""
    cos = (np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0
    vee = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    sin = np.linalg.norm(vee, axis=1) / 2.0
    return np.degrees(np.arctan2(sin, cos))


def _rpe_pairs(t: np.ndarray, delta: float, unit: str) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs into the matched sequence (sorted stamps ``t``) that are ``delta`` apart."""
    n = len(t)
    if unit == "frames":
        d = int(delta)
        if d != delta or d < 1:
            raise ValueError(f"delta in frames must be a positive integer, got {delta}")
        i = np.arange(max(n - d, 0))
        return i, i + d
    if not delta > 0:
        raise ValueError(f"delta in seconds must be > 0, got {delta}")
    j = np.searchsorted(t, t + delta - 1e-9, side="left")  # first frame at least delta later
    i = np.arange(n)
    ok = j < n
    return i[ok], j[ok]


def rpe(t_est, poses_est, t_gt, poses_gt, delta: float = 1, unit: str = "frames",
        max_diff: float = 0.02, offset: float = 0.0) -> RPEResult:
    """Relative pose error (drift) of an estimated trajectory against the ground truth.

    Stamps are associated with :func:`associate`; pairs ``(i, j)`` are taken over the associated
    frames in time order, ``j = i + delta`` (``unit="frames"``) or ``j`` the first associated frame
    at least ``delta`` seconds after ``i`` (``unit="seconds"``). No alignment is needed: the error
    is invariant to a rigid change of the world frame. Poses must be rigid.

    Args:
        t_est, poses_est: (N,), (N, 4, 4) estimated stamps (s) and camera-to-world poses.
        t_gt, poses_gt: (M,), (M, 4, 4) ground-truth stamps and poses.
        delta: the pair distance, in ``unit``.
        unit: ``"frames"`` or ``"seconds"``.
        max_diff, offset: association parameters, seconds.
    Returns:
        :class:`RPEResult`: translation in metres, rotation in degrees.
    """
    if unit not in ("frames", "seconds"):
        raise ValueError(f"unit must be 'frames' or 'seconds', got {unit!r}")
    t_est, poses_est = _trajectory(t_est, poses_est, "est")
    t_gt, poses_gt = _trajectory(t_gt, poses_gt, "gt")
    ie, ig = associate(t_est, t_gt, max_diff=max_diff, offset=offset)
    i, j = _rpe_pairs(t_gt[ig], delta, unit)
    if len(i) == 0:
        raise ValueError(f"no associated frame pairs {delta} {unit} apart")
    P, Q = poses_est[ie], poses_gt[ig]
    rel_est = _inv_rigid(P[i]) @ P[j]
    rel_gt = _inv_rigid(Q[i]) @ Q[j]
    E = _inv_rigid(rel_gt) @ rel_est
    te = np.linalg.norm(E[:, :3, 3], axis=1)
    re = _rotation_angle_deg(E[:, :3, :3])
    ts, rs = _stats(te), _stats(re)
    protocol = {"metric": "rpe", "trans_unit": "m", "rot_unit": "deg", "delta": delta,
                "delta_unit": unit, "association": "greedy_min_diff",
                "max_diff_s": float(max_diff), "offset_s": float(offset)}
    return RPEResult(
        trans_rmse=ts["rmse"], trans_mean=ts["mean"], trans_median=ts["median"],
        trans_max=ts["max"], rot_rmse=rs["rmse"], rot_mean=rs["mean"], rot_median=rs["median"],
        rot_max=rs["max"], trans_errors=te, rot_errors=re, pairs=int(len(i)), protocol=protocol)
