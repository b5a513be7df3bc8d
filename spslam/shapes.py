"""Procedural training data for the point encoder: random shapes with analytic SDFs, ray cast into
clean or Kinect-like noisy depth views.

Everything is float64 torch on the CPU and drawn from one ``torch.Generator``: the same generator
state gives the same shapes and views, bit for bit. Conventions: metres; an SDF is positive outside
(in free space), as the scene field's TSDF; poses are camera-to-world 4x4 in the OpenCV camera frame
(x right, y down, z forward); pixel (u, v) has its centre at (u, v) and camera-frame ray
``((u - cx) / fx, (v - cy) / fy, 1)``, so depth is the z-depth (see :mod:`spslam.geometry`).

Shapes: spheres, boxes, cylinders, tori, their unions and differences, thin planes and room
corners (a floor and two walls), each at a random pose.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from .geometry import quat_to_rotmat

__all__ = ["SDF", "random_shape", "surface_point", "look_at", "render_depth", "kinect_noise",
           "crop_intrinsics"]

SDF = Callable[[Tensor], Tensor]
"""(N, 3) points -> (N,) signed distances, metres."""

_KINECT_DISPARITY = 0.075 * 580.0 * 8.0
"""Baseline (m) x focal length (px) x 1/8-pixel disparity steps of a Kinect-like sensor."""


def _u(gen: torch.Generator, lo: float, hi: float, n: int = 1) -> Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=gen, dtype=torch.float64)


def _sphere(r: float) -> SDF:
    return lambda p: p.norm(dim=-1) - r


def _box(half: Tensor) -> SDF:
    def f(p: Tensor) -> Tensor:
        q = p.abs() - half
        return q.clamp_min(0).norm(dim=-1) + q.max(dim=-1).values.clamp_max(0)
    return f


def _cylinder(r: float, h: float) -> SDF:
    def f(p: Tensor) -> Tensor:
        d = torch.stack([p[:, :2].norm(dim=-1) - r, p[:, 2].abs() - h], dim=-1)
        return d.clamp_min(0).norm(dim=-1) + d.max(dim=-1).values.clamp_max(0)
    return f


def _torus(big: float, small: float) -> SDF:
    def f(p: Tensor) -> Tensor:
        q = torch.stack([p[:, :2].norm(dim=-1) - big, p[:, 2]], dim=-1)
        return q.norm(dim=-1) - small
    return f


def _union(*fs: SDF) -> SDF:
    return lambda p: torch.stack([f(p) for f in fs]).min(dim=0).values


def _difference(a: SDF, b: SDF) -> SDF:
    return lambda p: torch.maximum(a(p), -b(p))


def _posed(f: SDF, R: Tensor, t: Tensor) -> SDF:
    """``f`` moved by the rigid motion x -> R x + t."""
    return lambda p: f((p - t) @ R)


def _rotation(gen: torch.Generator) -> Tensor:
    q = torch.randn(4, generator=gen, dtype=torch.float64)
    return quat_to_rotmat(q / q.norm())


def _solid(gen: torch.Generator) -> tuple[SDF, float]:
    """A random sphere, box, cylinder or torus at the origin, with its rough size (m)."""
    kind = int(torch.randint(4, (1,), generator=gen))
    if kind == 0:
        r = float(_u(gen, 0.05, 0.4))
        return _sphere(r), r
    if kind == 1:
        half = _u(gen, 0.03, 0.4, 3)
        return _box(half), float(half.max())
    if kind == 2:
        r, h = float(_u(gen, 0.03, 0.3)), float(_u(gen, 0.05, 0.5))
        return _cylinder(r, h), max(r, h)
    big = float(_u(gen, 0.1, 0.35))
    return _torus(big, float(_u(gen, 0.02, 0.1)) * big / 0.35), big


def _room_corner(gen: torch.Generator) -> tuple[SDF, float]:
    """A floor and two walls meeting at the origin; the free octant is x, y, z > 0."""
    t, ext = float(_u(gen, 0.02, 0.1)), 1.5
    slabs = []
    for axis in range(3):
        half = torch.full((3,), ext / 2, dtype=torch.float64)
        half[axis] = t / 2
        centre = torch.full((3,), ext / 2, dtype=torch.float64)
        centre[axis] = -t / 2
        slabs.append(_posed(_box(half), torch.eye(3, dtype=torch.float64), centre))
    return _union(*slabs), 0.6


def random_shape(gen: torch.Generator) -> tuple[SDF, float]:
    """A random shape at a random pose: (sdf, rough size in metres).

    Solids (60 %: one primitive, or its union or difference with a second one placed near it),
    thin planes (20 %: a slab 6-30 mm thick) and room corners (20 %)."""
    u = float(_u(gen, 0.0, 1.0))
    if u < 0.6:
        f, size = _solid(gen)
        mode = float(_u(gen, 0.0, 1.0))
        if mode < 0.5:
            g, g_size = _solid(gen)
            offset = torch.randn(3, generator=gen, dtype=torch.float64)
            offset = offset / offset.norm() * size * float(_u(gen, 0.5, 1.1))
            g = _posed(g, _rotation(gen), offset)
            f = _union(f, g) if mode < 0.25 else _difference(f, g)
            size = max(size, g_size)
    elif u < 0.8:
        half = torch.tensor([float(_u(gen, 0.3, 1.0)), float(_u(gen, 0.3, 1.0)),
                             float(_u(gen, 0.003, 0.015))], dtype=torch.float64)
        f, size = _box(half), 0.3
    else:
        f, size = _room_corner(gen)
    return _posed(f, _rotation(gen), torch.randn(3, generator=gen, dtype=torch.float64) * 0.1), size


def _grad(f: SDF, p: Tensor, eps: float = 1e-5) -> Tensor:
    """(N, 3) unit gradients of ``f`` at (N, 3) points by central differences."""
    e = torch.eye(3, dtype=p.dtype) * eps
    g = torch.stack([f(p + e[i]) - f(p - e[i]) for i in range(3)], dim=-1)
    return g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def surface_point(f: SDF, size: float, gen: torch.Generator) -> tuple[Tensor, Tensor]:
    """A point on the surface near the shape (projected from a random start) and its normal."""
    x = torch.randn(1, 3, generator=gen, dtype=torch.float64) * size * 0.6
    for _ in range(12):
        x = x - f(x)[:, None] * _grad(f, x)
    return x[0], _grad(f, x)[0]


def look_at(target: Tensor, normal: Tensor, gen: torch.Generator, depth_range: tuple[float, float]
            ) -> Tensor:
    """A camera-to-world pose (4, 4) looking at ``target`` from a distance drawn uniformly in
    ``depth_range`` (m), from a random direction on the ``normal``'s side (tilted towards it),
    with a random roll."""
    v = torch.randn(3, generator=gen, dtype=torch.float64)
    v = v / v.norm()
    if float(v @ normal) < 0:
        v = -v
    v = v + normal * 0.3
    v = v / v.norm()
    centre = target + v * float(_u(gen, *depth_range))
    z = -v
    up = torch.randn(3, generator=gen, dtype=torch.float64)
    x = torch.linalg.cross(z, up)
    x = x / x.norm()
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.stack([x, torch.linalg.cross(z, x), z], dim=1)
    T[:3, 3] = centre
    return T


def render_depth(f: SDF, K: Tensor, T: Tensor, width: int, height: int,
                 max_depth: float = 4.0, iters: int = 96) -> tuple[Tensor, Tensor]:
    """Sphere-traced z-depth (H, W) (0 where nothing is hit within ``max_depth``) and |cos| of the
    incidence angle (H, W), float64."""
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64),
                          torch.arange(width, dtype=torch.float64), indexing="ij")
    d_cam = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)],
                        dim=-1).reshape(-1, 3)
    scale = d_cam.norm(dim=-1)
    dirs = (d_cam / scale[:, None]) @ T[:3, :3].T
    origin = T[:3, 3]
    t = torch.full((dirs.shape[0],), 0.05, dtype=torch.float64)
    for _ in range(iters):
        s = f(origin + t[:, None] * dirs)
        t = torch.where(t < max_depth * scale, t + 0.9 * s, t)
    hit = (f(origin + t[:, None] * dirs).abs() < 1e-3) & (t < max_depth * scale) & (t > 0)
    cos = (_grad(f, origin + t[:, None] * dirs) * dirs).sum(-1).abs()
    depth = torch.where(hit, t / scale, torch.zeros_like(t))
    return depth.reshape(height, width), torch.where(hit, cos, 0.0).reshape(height, width)


def kinect_noise(depth: Tensor, cos_inc: Tensor, gen: torch.Generator) -> Tensor:
    """Kinect-like depth (the sensor model of the project's synthetic generator): Gaussian noise
    of std 1.2 mm + 1.9 mm (z - 0.4)^2, disparity quantisation (1/8 px at 0.075 m x 580 px),
    dropouts at grazing angles (ramp 72-82 degrees), at depth edges and below 0.4 m."""
    angle = torch.rad2deg(torch.arccos(cos_inc.clamp(0.0, 1.0)))
    ramp = ((angle - 72.0) / 10.0).clamp(0.0, 1.0)
    drop = torch.rand(depth.shape, generator=gen, dtype=depth.dtype) < ramp
    pad = torch.nn.functional.pad(depth[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    h, w = depth.shape
    diff = torch.stack([(pad[1:-1, 1:-1] - pad[y:y + h, x:x + w]).abs()
                        for y, x in ((0, 1), (2, 1), (1, 0), (1, 2))]).max(dim=0).values
    drop |= (diff > 0.03 + 0.01 * depth) | (depth < 0.4)
    z = depth + torch.randn(depth.shape, generator=gen, dtype=depth.dtype) \
        * (0.0012 + 0.0019 * (depth - 0.4) ** 2)
    z = _KINECT_DISPARITY / torch.round(_KINECT_DISPARITY / z.clamp_min(1e-3)).clamp_min(1.0)
    return torch.where(drop | (depth <= 0), torch.zeros_like(z), z)


def crop_intrinsics(width: int, height: int, focal: float) -> Tensor:
    """(3, 3) pinhole intrinsics of a ``width x height`` crop with pixel centres at integers."""
    return torch.tensor([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0],
                         [0.0, 0.0, 1.0]], dtype=torch.float64)

