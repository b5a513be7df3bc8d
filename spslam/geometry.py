"""Poses, back-projection and camera rays: the one geometric convention of the method.

Conventions (used everywhere in ``spslam``):

- **Camera frame: OpenCV.** x right, y down, z forward. A pixel ``(u, v)`` is (column, row); the
  centre of the integer pixel ``(u, v)`` is at the continuous coordinate ``(u, v)``, so the ray of
  pixel ``(u, v)`` passes through ``((u - cx) / fx, (v - cy) / fy, 1)`` in the camera frame.
- **Poses are camera-to-world.** ``T`` (4, 4) maps camera coordinates to world coordinates:
  ``p_world = R @ p_cam + t``.
- **Pose 7-vectors.** ``(tx, ty, tz, qx, qy, qz, qw)``: translation first, then the rotation as a
  unit quaternion in (x, y, z, w) order, the same order as a TUM trajectory line after its
  timestamp. The quaternion is renormalised on every use, so an optimiser may move it off the unit
  sphere. :func:`matrix_to_pose7` returns ``qw >= 0``.
- **Ray directions are not normalised.** The camera-frame direction has z = 1, so the point
  ``o + z * d`` lies at camera z-depth ``z``: a depth-image value is directly a ray parameter.

Everything is differentiable w.r.t. the pose 7-vector (tracking optimises it) and works on any
device and floating dtype.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "quat_to_rotmat",
    "pose7_to_matrix",
    "matrix_to_pose7",
    "pose_to_rt",
    "depth_to_camera_points",
    "backproject",
    "pixel_rays",
    "normals_from_depth",
    "points_with_normals",
]


def _check_last(x: Tensor, n: int, name: str) -> None:
    if not isinstance(x, Tensor) or x.ndim < 1 or x.shape[-1] != n:
        shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ValueError(f"{name} must have shape (..., {n}), got {shape}")


def _check_K(K: Tensor) -> None:
    if not isinstance(K, Tensor) or K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {getattr(K, 'shape', K)}")


def quat_to_rotmat(q: Tensor) -> Tensor:
    """Rotation matrices from quaternions (qx, qy, qz, qw).

    Args:
        q: (..., 4); need not be unit length (it is renormalised).
    Returns:
        (..., 3, 3) rotation matrices.
    """
    _check_last(q, 4, "q")
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z, w = q.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = [
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    ]
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def pose7_to_matrix(p: Tensor) -> Tensor:
    """Camera-to-world 4x4 matrices from pose 7-vectors (tx, ty, tz, qx, qy, qz, qw).

    Args:
        p: (..., 7).
    Returns:
        (..., 4, 4), with last row (0, 0, 0, 1).
    """
    _check_last(p, 7, "p")
    R = quat_to_rotmat(p[..., 3:])
    top = torch.cat([R, p[..., :3, None]], dim=-1)
    bottom = torch.zeros(*p.shape[:-1], 1, 4, dtype=p.dtype, device=p.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], dim=-2)


def matrix_to_pose7(T: Tensor) -> Tensor:
    """Pose 7-vectors (tx, ty, tz, qx, qy, qz, qw) from 4x4 (or 3x4) rigid transforms.

    Robust at every rotation (Shepperd's method: the best-conditioned of four candidate
    formulas is chosen per matrix). The returned quaternion is unit length with ``qw >= 0``.

    Args:
        T: (..., 4, 4) or (..., 3, 4).
    Returns:
        (..., 7).
    """
    if not isinstance(T, Tensor) or T.ndim < 2 or T.shape[-2] not in (3, 4) or T.shape[-1] != 4:
        raise ValueError(f"T must have shape (..., 4, 4), got {getattr(T, 'shape', T)}")
    R = T[..., :3, :3]
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # 4 * q_i^2 for (w, x, y, z), each from the diagonal.
    sq = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22,
                      1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1)
    root = sq.clamp_min(1e-12).sqrt()  # 2 * |q_i|
    d21, s12 = R[..., 2, 1] - R[..., 1, 2], R[..., 1, 2] + R[..., 2, 1]
    d02, s02 = R[..., 0, 2] - R[..., 2, 0], R[..., 0, 2] + R[..., 2, 0]
    d10, s01 = R[..., 1, 0] - R[..., 0, 1], R[..., 0, 1] + R[..., 1, 0]
    # Candidate (x, y, z, w) * 4 * q_i for each pivot i; dividing by 2 * root gives q.
    cand = torch.stack([
        torch.stack([d21, d02, d10, sq[..., 0]], dim=-1),
        torch.stack([sq[..., 1], s01, s02, d21], dim=-1),
        torch.stack([s01, sq[..., 2], s12, d02], dim=-1),
        torch.stack([s02, s12, sq[..., 3], d10], dim=-1),
    ], dim=-2) / (2 * root[..., None])
    best = sq.argmax(dim=-1)
    pick = best[..., None, None].expand(*best.shape, 1, 4)
    q = torch.take_along_dim(cand, pick, dim=-2)[..., 0, :]
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    q = torch.where(q[..., 3:] < 0, -q, q)
    return torch.cat([T[..., :3, 3], q], dim=-1)


def pose_to_rt(pose: Tensor) -> tuple[Tensor, Tensor]:
    """Rotation and translation of a camera-to-world pose given as (..., 7) or (..., 4, 4).

    Returns:
        R (..., 3, 3), t (..., 3).
    """
    if isinstance(pose, Tensor) and pose.ndim >= 1 and pose.shape[-1] == 7:
        return quat_to_rotmat(pose[..., 3:]), pose[..., :3]
    if isinstance(pose, Tensor) and pose.ndim >= 2 and pose.shape[-2:] == (4, 4):
        return pose[..., :3, :3], pose[..., :3, 3]
    raise ValueError(f"pose must have shape (..., 7) or (..., 4, 4), "
                     f"got {getattr(pose, 'shape', pose)}")


def _valid_depth(depth: Tensor, min_depth: float, max_depth: float) -> Tensor:
    return torch.isfinite(depth) & (depth > max(min_depth, 0.0)) & (depth <= max_depth)


def depth_to_camera_points(depth: Tensor, K: Tensor, min_depth: float = 0.0,
                           max_depth: float = float("inf"), stride: int = 1
                           ) -> tuple[Tensor, Tensor]:
    """Camera-frame point image of a depth map.

    Args:
        depth: (H, W) z-depth in metres; readings <= min_depth (at least 0), > max_depth or not
            finite are invalid.
        K: (3, 3) intrinsics.
        stride: the points of every ``stride``-th pixel per axis only: ``[::stride, ::stride]``
            of the stride-1 result, bit for bit.
    Returns:
        points (H, W, 3) in the camera frame (zeros where invalid), valid (H, W) bool; with a
        stride (ceil(H / stride), ceil(W / stride), ...).
    """
    if not isinstance(depth, Tensor) or depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {getattr(depth, 'shape', depth)}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    _check_K(K)
    H, W = depth.shape
    depth = depth[::stride, ::stride]
    valid = _valid_depth(depth, min_depth, max_depth)
    z = torch.where(valid, depth, torch.zeros_like(depth))
    v, u = torch.meshgrid(torch.arange(0, H, stride, device=depth.device, dtype=depth.dtype),
                          torch.arange(0, W, stride, device=depth.device, dtype=depth.dtype),
                          indexing="ij")
    K = K.to(depth)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return torch.stack([x, y, z], dim=-1), valid


def backproject(depth: Tensor, K: Tensor, T: Tensor, min_depth: float = 0.0,
                max_depth: float = float("inf")) -> tuple[Tensor, Tensor]:
    """World points of the valid pixels of a depth map.

    Args:
        depth: (H, W) z-depth in metres (see :func:`depth_to_camera_points` for validity).
        K: (3, 3) intrinsics.
        T: camera-to-world pose, (4, 4) or (7,).
    Returns:
        points (N, 3) world coordinates, uv (N, 2) int64 pixel indices (u = column, v = row),
        in row-major pixel order.
    """
    pts, valid = depth_to_camera_points(depth, K, min_depth, max_depth)
    R, t = pose_to_rt(T.to(depth.dtype))
    v, u = torch.nonzero(valid, as_tuple=True)
    world = pts[v, u] @ R.transpose(-1, -2) + t
    return world, torch.stack([u, v], dim=-1)


def pixel_rays(uv: Tensor, K: Tensor, pose: Tensor) -> tuple[Tensor, Tensor]:
    """World rays through pixel coordinates; directions have camera-frame z = 1 (not normalised).

    Args:
        uv: (N, 2) pixel coordinates (u = column, v = row; integer pixel centres at integers).
        K: (3, 3) intrinsics.
        pose: camera-to-world, one for all rays ((4, 4) or (7,)) or one per ray ((N, 4, 4) or
            (N, 7)). Differentiable w.r.t. the pose.
    Returns:
        origins (N, 3), dirs (N, 3): the point at camera z-depth z is ``origins + z * dirs``.
    """
    _check_last(uv, 2, "uv")
    if uv.ndim != 2:
        raise ValueError(f"uv must have shape (N, 2), got {tuple(uv.shape)}")
    _check_K(K)
    R, t = pose_to_rt(pose)
    if R.ndim == 3 and R.shape[0] != uv.shape[0]:
        raise ValueError(f"per-ray poses: expected {uv.shape[0]}, got {R.shape[0]}")
    K = K.to(R)
    uv = uv.to(R)
    d_cam = torch.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1],
                         torch.ones_like(uv[:, 0])], dim=-1)
    if R.ndim == 2:
        dirs = d_cam @ R.transpose(0, 1)
        origins = t.expand(uv.shape[0], 3)
    else:
        dirs = torch.einsum("nij,nj->ni", R, d_cam)
        origins = t
    return origins, dirs


def normals_from_depth(points: Tensor, radius: int = 1, valid: Tensor | None = None,
                       camera_center: Tensor | None = None, stride: int = 1) -> Tensor:
    """Unit normals of a point image by central finite differences, oriented towards the camera.

    ``n = (P[v, u+r] - P[v, u-r]) x (P[v+r, u] - P[v-r, u])``, normalised and flipped so that
    it points towards ``camera_center``. A pixel is invalid (normal 0) when it, or one of its four
    neighbours at ``radius``, is invalid, when it lies within ``radius`` of the border, or when the
    cross product vanishes.

    Args:
        points: (H, W, 3) point image, by default in the camera frame (see
            :func:`depth_to_camera_points`).
        radius: pixel offset of the finite differences (>= 1).
        valid: (H, W) bool; default: finite points with z > 0 (camera-frame images).
        camera_center: (3,) camera centre in the frame of ``points``; default the origin.
        stride: compute the normals of every ``stride``-th pixel per axis only (the differences
            still use the full-resolution neighbours): the result is ``[::stride, ::stride]`` of
            the stride-1 result, bit for bit, at a fraction of the cost.
    Returns:
        (ceil(H / stride), ceil(W / stride), 3) unit normals, zeros where invalid.
    """
    parts = _normal_parts(points, radius, valid, stride)
    H, W, _ = points.shape
    out = points.new_zeros((H + stride - 1) // stride, (W + stride - 1) // stride, 3)
    if parts is None:
        return out
    c, n, norm, ok, (i0, j0) = parts
    n = _oriented(c, n / norm.clamp_min(1e-12), camera_center)
    out[i0:i0 + n.shape[0], j0:j0 + n.shape[1]] = torch.where(ok[..., None], n,
                                                             torch.zeros_like(n))
    return out


def points_with_normals(points: Tensor, radius: int = 1, valid: Tensor | None = None,
                        camera_center: Tensor | None = None, stride: int = 1
                        ) -> tuple[Tensor, Tensor]:
    """The points of a point image that have a normal, and their unit normals, in row-major
    order: ``points[::stride, ::stride][keep]`` and ``normals_from_depth(...)[keep]`` with ``keep``
    the pixels of non-zero normal, bit for bit, without the image of normals (the division and
    orientation run on the kept pixels only). Arguments as :func:`normals_from_depth`.

    Returns:
        points (N, 3), normals (N, 3).
    """
    parts = _normal_parts(points, radius, valid, stride)
    if parts is None:
        empty = points.new_zeros(0, 3)
        return empty, empty.clone()
    c, n, norm, ok, _ = parts
    sel = ok.nonzero(as_tuple=True)
    c = c[sel]
    return c, _oriented(c, n[sel] / norm[sel].clamp_min(1e-12), camera_center)


def _oriented(c: Tensor, n: Tensor, camera_center: Tensor | None) -> Tensor:
    """Unit normals ``n`` at points ``c`` flipped to point towards the camera centre."""
    centre = torch.zeros(3, dtype=c.dtype, device=c.device) if camera_center is None \
        else camera_center.to(c)
    flip = ((centre - c) * n).sum(-1, keepdim=True) < 0
    return torch.where(flip, -n, n)


def _normal_parts(points: Tensor, radius: int, valid: Tensor | None, stride: int
                  ) -> tuple[Tensor, Tensor, Tensor, Tensor, tuple[int, int]] | None:
    """The finite differences of :func:`normals_from_depth` on the interior pixels of the strided
    grid: their points, the unnormalised normals (cross products), their norms (..., 1), the
    valid-normal mask and the grid position of the first interior pixel; None when no pixel is
    interior."""
    if not isinstance(points, Tensor) or points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (H, W, 3), "
                         f"got {getattr(points, 'shape', points)}")
    if radius < 1:
        raise ValueError(f"radius must be >= 1, got {radius}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    H, W, _ = points.shape
    if valid is None:
        valid = torch.isfinite(points).all(-1) & (points[..., 2] > 0)
    elif valid.shape != (H, W):
        raise ValueError(f"valid must have shape {(H, W)}, got {tuple(valid.shape)}")
    r, s = radius, stride
    # the interior pixels of the strided grid: rows v0, v0 + s, ... < H - r (likewise columns)
    v0, u0 = -(-r // s) * s, -(-r // s) * s
    if v0 >= H - r or u0 >= W - r:
        return None
    rows, cols = slice(v0, H - r, s), slice(u0, W - r, s)

    def at(img: Tensor, dv: int, du: int) -> Tensor:
        return img[v0 + dv:H - r + dv:s, u0 + du:W - r + du:s]

    c = points[rows, cols]
    dx = at(points, 0, r) - at(points, 0, -r)
    dy = at(points, r, 0) - at(points, -r, 0)
    n = torch.linalg.cross(dx, dy, dim=-1)
    norm = n.norm(dim=-1, keepdim=True)
    ok = (valid[rows, cols] & at(valid, 0, r) & at(valid, 0, -r) & at(valid, r, 0)
          & at(valid, -r, 0) & (norm[..., 0] > 1e-12))
    return c, n, norm, ok, (v0 // s, u0 // s)
