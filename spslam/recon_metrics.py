"""Reconstruction metrics: seeded surface sampling, accuracy / completion / F1, evaluation culling.

Conventions:

- Meshes are in metres. A mesh is a ``trimesh.Trimesh``, anything with ``vertices`` and
  ``triangles`` arrays (an Open3D ``TriangleMesh``), or a ``(vertices (V, 3), faces (F, 3))`` pair.
  Inputs are read, never modified.
- Poses are camera-to-world 4x4 in the OpenCV camera frame (x right, y down, z forward); the
  centre of integer pixel ``(u, v)`` is at the continuous coordinate ``(u, v)`` (see
  :mod:`spslam.geometry`).
- Distances are nearest-neighbour distances between point sets sampled area-uniformly from each
  surface (``scipy.spatial.cKDTree``), reported in centimetres; ratios in percent.

The protocol is the one of the SP-SLAM paper and the neural RGB-D SLAM works it compares with:
``n`` = 100 000 points per mesh, a 5 cm threshold, and (optionally) a ground truth culled to what
the cameras saw, with an occlusion test against the recorded depth (ESLAM, Co-SLAM).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Callable, Sequence

import numpy as np
import trimesh
from scipy.spatial import cKDTree

__all__ = ["sample_surface", "point_metrics", "reconstruction_metrics", "ReconResult",
           "visible_faces", "cull_to_cameras"]


def _mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """Copies of ``(vertices (V, 3) float64, faces (F, 3) int64)`` of any supported mesh."""
    if isinstance(mesh, tuple) and len(mesh) == 2:
        v, f = mesh
    elif hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        v, f = mesh.vertices, mesh.faces
    elif hasattr(mesh, "vertices") and hasattr(mesh, "triangles"):
        v, f = mesh.vertices, mesh.triangles
    else:
        raise ValueError(f"not a mesh: {type(mesh).__name__}")
    v = np.array(v, dtype=np.float64)
    f = np.array(f, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"mesh vertices must have shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"mesh faces must have shape (F, 3), got {f.shape}")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError("mesh faces index vertices out of range")
    if not np.all(np.isfinite(v)):
        raise ValueError("mesh vertices contain NaN or infinite values")
    return v, f


def _points(x, name: str) -> np.ndarray:
    a = np.array(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
        raise ValueError(f"{name} must have shape (N, 3) with N > 0, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return a


# ---------------------------------------------------------------------------------------------
# sampling and distances


def sample_surface(mesh, n: int = 100_000, seed: int | np.random.Generator = 0) -> np.ndarray:
    """``n`` points drawn uniformly by area from the surface of ``mesh``, deterministically.

    Faces are drawn with probability proportional to their area, then a point uniform on the face
    with reflected barycentric coordinates. The same ``seed`` (and the same mesh) gives the same
    points on every machine: only ``numpy.random.Generator`` (PCG64) is used.

    Args:
        mesh: a supported mesh (see module docstring), with positive total area.
        n: number of points (> 0).
        seed: an int seed or a ``numpy.random.Generator`` (advanced by the call).
    Returns:
        (n, 3) float64 points.
    """
    v, f = _mesh_arrays(mesh)
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n}")
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = area.sum()
    if not total > 0:
        raise ValueError("mesh has no surface area to sample")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    cdf = np.cumsum(area) / total
    face = np.minimum(np.searchsorted(cdf, rng.random(int(n)), side="right"), len(f) - 1)
    r = rng.random((int(n), 2))
    flip = r.sum(1) > 1.0
    r[flip] = 1.0 - r[flip]
    fa = a[face]
    return fa + r[:, :1] * (b[face] - fa) + r[:, 1:] * (c[face] - fa)


@dataclass(frozen=True)
class ReconResult:
    """Reconstruction quality of a predicted surface against the ground truth.

    Distances in cm, ratios in percent. ``precision_pct`` is ``accuracy_ratio_pct`` (predicted
    points within the threshold of the ground truth) and ``recall_pct`` is ``completion_ratio_pct``
    (ground-truth points within the threshold of the prediction), under the paper's names.
    """

    accuracy_cm: float  # mean distance pred -> gt
    completion_cm: float  # mean distance gt -> pred
    chamfer_l1_cm: float  # (accuracy + completion) / 2
    accuracy_ratio_pct: float
    completion_ratio_pct: float
    precision_pct: float
    recall_pct: float
    f1_pct: float
    protocol: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """Plain JSON-serialisable data, protocol included."""
        return asdict(self)


def point_metrics(pred_pts, gt_pts, threshold: float = 0.05) -> ReconResult:
    """Accuracy, completion and F1 between two point sets (metres in, cm and % out).

    Args:
        pred_pts: (N, 3) points on the predicted surface.
        gt_pts: (M, 3) points on the ground-truth surface.
        threshold: distance under which a point counts as matched, metres (> 0).
    Returns:
        :class:`ReconResult`; its protocol records the threshold and point counts.
    """
    pred = _points(pred_pts, "pred_pts")
    gt = _points(gt_pts, "gt_pts")
    if not threshold > 0:
        raise ValueError(f"threshold must be > 0, got {threshold}")
    d_pred, _ = cKDTree(gt).query(pred)  # pred -> gt: accuracy
    d_gt, _ = cKDTree(pred).query(gt)  # gt -> pred: completion
    prec = 100.0 * float(np.mean(d_pred < threshold))
    rec = 100.0 * float(np.mean(d_gt < threshold))
    f1 = 0.0 if prec + rec == 0 else 2.0 * prec * rec / (prec + rec)
    acc, comp = 100.0 * float(d_pred.mean()), 100.0 * float(d_gt.mean())
    protocol = {"threshold_m": float(threshold), "n_pred": int(len(pred)), "n_gt": int(len(gt)),
                "distance": "nearest sampled point (scipy cKDTree)", "distance_unit": "cm",
                "ratio_unit": "percent"}
    return ReconResult(accuracy_cm=acc, completion_cm=comp, chamfer_l1_cm=0.5 * (acc + comp),
                       accuracy_ratio_pct=prec, completion_ratio_pct=rec, precision_pct=prec,
                       recall_pct=rec, f1_pct=f1, protocol=protocol)


def reconstruction_metrics(pred_mesh, gt_mesh, n: int = 100_000, threshold: float = 0.05,
                           seed: int = 0) -> ReconResult:
    """Sample ``n`` points on each mesh and compare them with :func:`point_metrics`.

    The two meshes are sampled from independent streams derived from ``seed``
    (``numpy.random.SeedSequence(seed).spawn(2)``: prediction first), so a mesh compared with
    itself shows the sampling floor (distances of order the point spacing) rather than an exact 0.

    Args:
        pred_mesh: the reconstructed mesh, metres.
        gt_mesh: the ground-truth mesh (culled with :func:`cull_to_cameras` if the protocol asks).
        n: points per mesh (the paper: 100 000).
        threshold: match distance, metres (the paper: 0.05).
        seed: the sampling seed.
    Returns:
        :class:`ReconResult` with the whole protocol in ``protocol``.
    """
    s_pred, s_gt = np.random.SeedSequence(int(seed)).spawn(2)
    pred = sample_surface(pred_mesh, n, np.random.default_rng(s_pred))
    gt = sample_surface(gt_mesh, n, np.random.default_rng(s_gt))
    res = point_metrics(pred, gt, threshold)
    protocol = {**res.protocol, "samples_per_mesh": int(n), "seed": int(seed),
                "sampling": "area-uniform, reflected barycentric; SeedSequence(seed).spawn(2)"}
    return ReconResult(**{**asdict(res), "protocol": protocol})


# ---------------------------------------------------------------------------------------------
# culling to the cameras' view


def _camera_inputs(poses, K, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    poses = np.array(poses, dtype=np.float64)
    K = np.array(K, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"poses must have shape (N, 4, 4) with N > 0, got {poses.shape}")
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"width and height must be positive, got {width}x{height}")
    if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(K))):
        raise ValueError("poses and K must be finite")
    return poses, K


def _depth_of(depth_maps, i: int, width: int, height: int) -> np.ndarray | None:
    """The (H, W) z-depth of frame ``i`` in metres, or None without depth."""
    if depth_maps is None:
        return None
    d = depth_maps(i) if callable(depth_maps) else depth_maps[i]
    d = np.asarray(d, dtype=np.float64)
    if d.shape != (int(height), int(width)):
        raise ValueError(f"depth map {i} must have shape ({height}, {width}), got {d.shape}")
    return d


def _seen_by(points: np.ndarray, T: np.ndarray, K: np.ndarray, width: int, height: int,
             depth: np.ndarray | None, tol: float) -> np.ndarray:
    """(P,) bool: inside the camera's frustum and, with ``depth``, not occluded."""
    R, t = T[:3, :3], T[:3, 3]
    pc = (points - t) @ R  # world -> camera: R^T (p - t), row-wise
    z = pc[:, 2]
    front = z > 1e-9
    zs = np.where(front, z, 1.0)
    u = np.floor(K[0, 0] * pc[:, 0] / zs + K[0, 1] * pc[:, 1] / zs + K[0, 2] + 0.5)
    v = np.floor(K[1, 1] * pc[:, 1] / zs + K[1, 2] + 0.5)
    seen = front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    if depth is None:
        return seen
    idx = np.flatnonzero(seen)
    d = depth[v[idx].astype(np.int64), u[idx].astype(np.int64)]
    ok = np.isfinite(d) & (d > 0) & (z[idx] <= d + tol)  # no depth there: not observed
    seen[idx] = ok
    return seen


def visible_faces(mesh, poses, K, width: int, height: int,
                  depth_maps: Sequence | np.ndarray | Callable | None = None,
                  depth_tolerance: float = 0.03, frame_stride: int = 1,
                  rule: str = "centroid") -> np.ndarray:
    """(F,) bool: the faces that at least one camera sees.

    A test point is seen by camera ``i`` when it lies in front of it (camera z > 0), projects
    inside the ``width x height`` image (the rounded pixel), and, when depth maps are given, the
    depth there is valid (> 0, finite) and the point is not behind it: ``z <= depth + tolerance``.

    Args:
        mesh: a supported mesh, metres.
        poses: (N, 4, 4) camera-to-world poses, OpenCV camera frame.
        K: (3, 3) pinhole intrinsics.
        width, height: the image size in pixels.
        depth_maps: None (frustum test only), an (N, H, W) array or sequence of (H, W) z-depth maps
            in metres, or a callable ``i -> (H, W)`` (to stream them from disk).
        depth_tolerance: occlusion tolerance, metres.
        frame_stride: use every ``frame_stride``-th camera.
        rule: ``"centroid"`` tests face centroids; ``"all_vertices"`` keeps a face only when each
            of its three vertices is seen (by any camera, not necessarily the same one).
    Returns:
        (F,) bool mask over the mesh's faces.
    """
    if rule not in ("centroid", "all_vertices"):
        raise ValueError(f"rule must be 'centroid' or 'all_vertices', got {rule!r}")
    if int(frame_stride) < 1:
        raise ValueError(f"frame_stride must be >= 1, got {frame_stride}")
    v, f = _mesh_arrays(mesh)
    poses, K = _camera_inputs(poses, K, width, height)
    pts = v[f].mean(axis=1) if rule == "centroid" else v
    seen = np.zeros(len(pts), dtype=bool)
    for i in range(0, len(poses), int(frame_stride)):
        todo = np.flatnonzero(~seen)
        if len(todo) == 0:
            break
        depth = _depth_of(depth_maps, i, width, height)
        seen[todo] = _seen_by(pts[todo], poses[i], K, int(width), int(height), depth,
                              float(depth_tolerance))
    return seen if rule == "centroid" else seen[f].all(axis=1)


def cull_to_cameras(mesh, poses, K, width: int, height: int,
                    depth_maps: Sequence | np.ndarray | Callable | None = None,
                    depth_tolerance: float = 0.03, frame_stride: int = 1,
                    rule: str = "centroid") -> trimesh.Trimesh:
    """A new mesh with only the faces that some camera sees (see :func:`visible_faces`).

    The evaluation protocol of ESLAM and Co-SLAM: the ground truth is reduced to what the
    recording observed before accuracy / completion are measured. The default ``rule`` tests
    face centroids; vertices no face uses are dropped. The input mesh is not modified.

    Returns:
        a ``trimesh.Trimesh`` (``process=False``), possibly without faces.
    """
    keep = visible_faces(mesh, poses, K, width, height, depth_maps, depth_tolerance,
                         frame_stride, rule)
    v, f = _mesh_arrays(mesh)
    f = f[keep]
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return trimesh.Trimesh(vertices=v[used], faces=remap[f].reshape(-1, 3), process=False)
