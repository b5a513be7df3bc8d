"""Ray casting of the generated room (:mod:`pipeline.synth.synth_scene`): two interchangeable
backends.

- :class:`Open3dCaster`: open3d's Embree scene on the CPU (fast there; the default when open3d is
  installed).
- :class:`TorchCaster`: exact ray-triangle intersection in torch, float64, on any device (the GPU
  bench makes its scene with it on a machine without open3d). Each object is first reduced to a
  coarse mesh of the same surface (:func:`coarse_mesh`: the room's planar faces are fine grids of
  coplanar triangles, cast here as two triangles each), rays are culled against each object's
  bounding box, and the nearest hit over all objects wins.

Both answer :meth:`cast` with the hit distance along the ray (``inf`` for a miss), the object index
and the unit geometric normal (``(v1 - v0) x (v2 - v0)`` of the hit triangle, as open3d reports
it), and :meth:`distance` with the distance of points to the nearest surface. They agree to float
rounding (open3d casts in float32); tests/unit/test_synth.py compares them on the generated room.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from pipeline.synth.synth_scene import Scene

_EPS = 1e-12
Hits = tuple[np.ndarray, np.ndarray, np.ndarray]
"""What a caster's ``cast`` returns: t (N,), object ids (N,), unit normals (N, 3)."""


def coarse_mesh(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """The same surface as the mesh, with every group of coplanar, equally oriented triangles that
    exactly tiles a rectangle replaced by that rectangle's two triangles. Returns (T', 3, 3)
    float64 triangle corners, oriented as the originals."""
    tri = vertices[triangles]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    cross = np.cross(e1, e2)
    area2 = np.linalg.norm(cross, axis=1)
    keep = area2 > _EPS
    tri, cross, area2 = tri[keep], cross[keep], area2[keep]
    normal = cross / area2[:, None]
    offset = np.einsum("nc,nc->n", normal, tri[:, 0])
    key = np.round(np.concatenate([normal, offset[:, None]], axis=1), 9)
    _, group = np.unique(key, axis=0, return_inverse=True)
    order = np.argsort(group.reshape(-1), kind="stable")  # the triangles of each plane, in order
    starts = np.flatnonzero(np.diff(group.reshape(-1)[order], prepend=-1))
    out = []
    for members in np.split(order, starts[1:]) if len(order) else []:
        rect = _tiled_rectangle(tri[members], normal[members[0]], area2[members].sum() / 2)
        out.append(tri[members] if rect is None else rect)
    return np.concatenate(out) if out else np.zeros((0, 3, 3))


def _tiled_rectangle(tri: np.ndarray, n: np.ndarray, area: float) -> np.ndarray | None:
    """Two triangles (2, 3, 3) covering the rectangle that the coplanar triangles (K, 3, 3) with
    unit normal ``n`` and total ``area`` tile exactly, or None when they tile no rectangle."""
    if len(tri) <= 2:
        return None
    for k in range(3):  # one edge of a triangle of a rectangle grid lies along the rectangle's side
        a = tri[0, (k + 1) % 3] - tri[0, k]
        if np.linalg.norm(a) < _EPS:
            continue
        a = a / np.linalg.norm(a)
        b = np.cross(n, a)
        pts = tri.reshape(-1, 3)
        pa, pb = pts @ a, pts @ b
        lo_a, hi_a, lo_b, hi_b = pa.min(), pa.max(), pb.min(), pb.max()
        if abs((hi_a - lo_a) * (hi_b - lo_b) - area) <= 1e-9 * max(area, 1e-12):
            base = pts[0] - (pts[0] @ a) * a - (pts[0] @ b) * b
            corners = ((lo_a, lo_b), (hi_a, lo_b), (hi_a, hi_b), (lo_a, hi_b))
            c = [base + x * a + y * b for x, y in corners]
            # (a x b) = n: the same orientation as the originals
            return np.array([[c[0], c[1], c[2]], [c[0], c[2], c[3]]])
    return None


class Open3dCaster:
    """open3d's ray-casting scene; geometry id k is ``scene.objects[k]``."""

    name = "open3d"

    def __init__(self, scene: Scene):
        import open3d as o3d

        self._o3d = o3d
        self._rc = o3d.t.geometry.RaycastingScene()
        for k, obj in enumerate(scene.objects):
            gid = self._rc.add_triangles(o3d.core.Tensor(obj.vertices.astype(np.float32)),
                                         o3d.core.Tensor(obj.triangles.astype(np.uint32)))
            assert gid == k, "geometry ids must follow the object order"

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> Hits:
        """Rays (N, 3) + (N, 3) -> t (N,) float64 (inf = miss), object ids (N,) int64, normals
        (N, 3)."""
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        hit = self._rc.cast_rays(self._o3d.core.Tensor(rays))
        return (hit["t_hit"].numpy().astype(np.float64),
                hit["geometry_ids"].numpy().astype(np.int64),
                hit["primitive_normals"].numpy().astype(np.float64))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (N,) of the points (N, 3) to the nearest surface."""
        return self._rc.compute_distance(self._o3d.core.Tensor(points.astype(np.float32))).numpy()


class TorchCaster:
    """Exact float64 ray casting of the room in torch on ``device`` (see the module docstring).

    The coarse triangles of every object are sorted along a Morton curve of their centroids and
    cut into clusters of ``CLUSTER`` triangles; clusters are grouped ``CLUSTER`` at a time into a
    tree of bounding boxes. A ray descends only into the boxes it enters and is intersected only
    with the triangles of the leaf clusters it reaches."""

    name = "torch"
    CLUSTER = 16

    def __init__(self, scene: Scene, device: str | torch.device = "cpu", budget: int | None = None):
        self.device = torch.device(device)
        self.budget = budget or (1 << 26 if self.device.type == "cuda" else 1 << 21)
        """Ray-box or ray-triangle tests per batch (memory: a few dozen bytes each)."""
        tris, objs = [], []
        for k, obj in enumerate(scene.objects):
            coarse = coarse_mesh(obj.vertices, obj.triangles)
            coarse = coarse[np.argsort(_morton(coarse.mean(axis=1)), kind="stable")]
            pad = (-len(coarse)) % self.CLUSTER  # degenerate triangles are never hit
            tris.append(np.concatenate([coarse,
                                        np.repeat(coarse[-1:, :1], 3, axis=1).repeat(pad, 0)]))
            objs.append(np.full(len(tris[-1]) // self.CLUSTER, k))
        tri = torch.as_tensor(np.concatenate(tris), device=self.device)
        self.triangles = int(sum(len(t) for t in tris))
        """Triangles cast (after :func:`coarse_mesh`, with padding)."""
        self._v0, self._e1, self._e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        n = torch.linalg.cross(self._e1, self._e2)
        self._n = n / n.norm(dim=1, keepdim=True).clamp_min(_EPS)
        corners = tri.reshape(-1, self.CLUSTER * 3, 3)
        self._obj = torch.as_tensor(np.concatenate(objs), device=self.device)
        self._levels = [(corners.amin(1), corners.amax(1))]  # leaves first, root level last
        while len(self._levels[-1][0]) > self.CLUSTER:
            lo, hi = self._levels[-1]
            pad = (-len(lo)) % self.CLUSTER  # empty boxes (lo > hi) are never entered
            lo = torch.cat([lo, lo.new_full((pad, 3), torch.inf)]).reshape(-1, self.CLUSTER, 3)
            hi = torch.cat([hi, hi.new_full((pad, 3), -torch.inf)]).reshape(-1, self.CLUSTER, 3)
            self._levels[-1] = (lo.reshape(-1, 3), hi.reshape(-1, 3))
            self._levels.append((lo.amin(1), hi.amax(1)))

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> Hits:
        """Rays (N, 3) + (N, 3) -> t (N,) float64 (inf = miss), object ids (N,) int64 (-1 = miss),
        unit geometric normals (N, 3)."""
        o = torch.as_tensor(np.array(origins, np.float64), device=self.device)
        d = torch.as_tensor(np.array(dirs, np.float64), device=self.device)
        best_t = torch.full((len(o),), torch.inf, dtype=torch.float64, device=self.device)
        best_tri = torch.full((len(o),), -1, dtype=torch.int64, device=self.device)
        big = torch.iinfo(torch.int64).max
        rows_per = max(1, self.budget // (self.CLUSTER * self.CLUSTER * 4))
        for s in range(0, len(o), rows_per):
            rays = torch.arange(s, min(s + rows_per, len(o)), device=self.device)
            ray, node = self._leaves(o, d, rays)
            pairs_per = max(1, self.budget // self.CLUSTER)
            for p in range(0, len(ray), pairs_per):
                r, c = ray[p:p + pairs_per], node[p:p + pairs_per]
                tri = c[:, None] * self.CLUSTER + torch.arange(self.CLUSTER, device=self.device)
                t_all = _ray_triangles(o[r], d[r], self._v0[tri], self._e1[tri], self._e2[tri])
                t, k = t_all.min(dim=1)
                tri = tri.gather(1, k[:, None]).squeeze(1)
                # nearest per ray; among equal distances the lowest triangle index (deterministic)
                old_t = best_t.clone()
                best_t.scatter_reduce_(0, r, t, "amin")
                key = torch.where((t == best_t[r]) & torch.isfinite(t), tri, big)
                won = torch.full_like(best_tri, big)
                won.scatter_reduce_(0, r, key, "amin")
                tie = (best_t == old_t) & (won < big)
                best_tri = torch.where(best_t < old_t, won,
                                       torch.where(tie, torch.minimum(best_tri, won), best_tri))
        hit = best_tri >= 0
        safe = best_tri.clamp_min(0)
        gid = torch.where(hit, self._obj[safe // self.CLUSTER], -1)
        normal = torch.where(hit[:, None], self._n[safe], 0.0)
        return best_t.cpu().numpy(), gid.cpu().numpy(), normal.cpu().numpy()

    def _leaves(self, o: Tensor, d: Tensor, rays: Tensor) -> tuple[Tensor, Tensor]:
        """(ray, leaf cluster) pairs, both (P,), of the rays ``rays`` (R,) and the boxes they
        enter."""
        lo, hi = self._levels[-1]
        ray, node = torch.nonzero(_box_hit(o[rays], d[rays], lo, hi)).unbind(1)
        ray = rays[ray]
        for lo, hi in reversed(self._levels[:-1]):
            child = (node[:, None] * self.CLUSTER + torch.arange(self.CLUSTER, device=self.device))
            child = child.reshape(-1)
            ray = ray.repeat_interleave(self.CLUSTER)
            keep = _box_hit_pairs(o[ray], d[ray], lo[child], hi[child])
            ray, node = ray[keep], child[keep]
        return ray, node

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (N,) of the points (N, 3) to the nearest surface (all triangles)."""
        p = torch.as_tensor(np.array(points, np.float64), device=self.device)
        best = torch.full((len(p),), torch.inf, dtype=torch.float64, device=self.device)
        tri_per = max(1, self.budget // max(1, len(p)))
        for s in range(0, len(self._v0), tri_per):
            a = self._v0[s:s + tri_per]
            b, c = a + self._e1[s:s + tri_per], a + self._e2[s:s + tri_per]
            dist = _point_triangle_distance(p, a, b, c)
            best = torch.minimum(best, dist.amin(dim=1))
        return best.cpu().numpy()


def _morton(points: np.ndarray) -> np.ndarray:
    """30-bit Morton codes (N,) of points (N, 3) quantised to 1024 steps of their bounding box."""
    if len(points) == 0:
        return np.zeros(0, np.int64)
    lo, hi = points.min(0), points.max(0)
    q = ((points - lo) / np.maximum(hi - lo, 1e-12) * 1023).astype(np.int64)
    code = np.zeros(len(points), np.int64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> bit) & 1) << (3 * bit + axis)
    return code


def _box_hit(o, d, lo, hi):
    """(R, C) bool: ray r (origin, direction (R, 3)) enters box c ([lo, hi], (C, 3)) ahead."""
    return _box_hit_pairs(o[:, None, :], d[:, None, :], lo[None], hi[None])


def _box_hit_pairs(o, d, lo, hi):
    """(...) bool: the rays (..., 3) enter their boxes [lo, hi] (..., 3) ahead of the origin.
    Empty boxes (lo > hi) are never entered."""
    inv = 1.0 / d  # inf along axes the ray does not move on; nan slabs are open
    t0, t1 = (lo - o) * inv, (hi - o) * inv
    near = torch.minimum(t0, t1).nan_to_num(nan=-torch.inf).amax(dim=-1)
    far = torch.maximum(t0, t1).nan_to_num(nan=torch.inf).amin(dim=-1)
    return (far >= torch.clamp(near, min=0.0)) & (lo <= hi).all(dim=-1)


def _ray_triangles(o, d, v0, e1, e2):
    """Moeller-Trumbore of rays (R, 3) against their own triangles (R, K, 3): t (R, K), inf where
    the ray misses."""
    d = d[:, None, :].expand_as(e2)
    p = torch.linalg.cross(d, e2, dim=-1)
    det = (e1 * p).sum(-1)
    inv = 1.0 / torch.where(det.abs() > _EPS, det, torch.ones_like(det))
    tv = o[:, None, :] - v0
    u = (tv * p).sum(-1) * inv
    q = torch.linalg.cross(tv, e1, dim=-1)
    v = (d * q).sum(-1) * inv
    t = (e2 * q).sum(-1) * inv
    ok = (det.abs() > _EPS) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return torch.where(ok, t, torch.inf)


def _point_triangle_distance(p, a, b, c):
    """Distances (P, T) of points (P, 3) to triangles with corners a, b, c (T, 3) each: the
    closest point by Voronoi region (Ericson, Real-Time Collision Detection, 5.1.5)."""
    p = p[:, None, :]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = va + vb + vc
    safe = lambda x: torch.where(x.abs() > _EPS, x, torch.ones_like(x))  # noqa: E731
    v = vb / safe(denom)
    w = vc / safe(denom)
    closest = a + ab * v[..., None] + ac * w[..., None]  # inside the face
    # Ericson's regions in reverse order of his early returns: a later where() wins
    t_bc = ((d4 - d3) / safe((d4 - d3) + (d5 - d6))).clamp(0, 1)
    closest = torch.where(((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0))[..., None],
                          b + (c - b) * t_bc[..., None], closest)
    t_ac = (d2 / safe(d2 - d6)).clamp(0, 1)
    closest = torch.where(((vb <= 0) & (d2 >= 0) & (d6 <= 0))[..., None], a + ac * t_ac[..., None],
                          closest)
    closest = torch.where(((d6 >= 0) & (d5 <= d6))[..., None], c.expand_as(closest), closest)
    t_ab = (d1 / safe(d1 - d3)).clamp(0, 1)
    closest = torch.where(((vc <= 0) & (d1 >= 0) & (d3 <= 0))[..., None], a + ab * t_ab[..., None],
                          closest)
    closest = torch.where(((d3 >= 0) & (d4 <= d3))[..., None], b.expand_as(closest), closest)
    closest = torch.where(((d1 <= 0) & (d2 <= 0))[..., None], a.expand_as(closest), closest)
    return (p - closest).norm(dim=-1)


def make_caster(scene: Scene, backend: str = "auto", device: str = "cpu"):
    """The caster for ``backend``: "open3d", "torch", or "auto" (open3d when it is installed and
    the device is the CPU, else torch)."""
    if backend == "auto":
        try:
            import open3d  # noqa: F401
        except ImportError:
            backend = "torch"
        else:
            backend = "open3d" if torch.device(device).type == "cpu" else "torch"
    if backend == "open3d":
        return Open3dCaster(scene)
    if backend == "torch":
        return TorchCaster(scene, device)
    raise ValueError(f"unknown ray caster {backend!r} (open3d, torch or auto)")
