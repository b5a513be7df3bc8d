"""Triangle-mesh primitives of the generated room (:mod:`pipeline.synth.synth_scene`): gridded
rectangles and boxes, open3d-compatible cylinders and spheres, and vertex normals. Pure geometry,
world metres; no open3d."""

from __future__ import annotations

import math

import numpy as np

GRID_STEP = 0.05
"""Edge length (m) of the grids that planar faces are split into (vertex-colour resolution)."""


def quad(origin, u, v, step: float = GRID_STEP) -> tuple[np.ndarray, np.ndarray]:
    """Rectangle ``origin + s u + t v`` (s, t in [0, 1]) as a grid of triangles with normal
    u x v."""
    origin, u, v = (np.asarray(a, dtype=np.float64) for a in (origin, u, v))
    nu = max(1, int(np.ceil(np.linalg.norm(u) / step - 1e-9)))
    nv = max(1, int(np.ceil(np.linalg.norm(v) / step - 1e-9)))
    s, t = np.linspace(0.0, 1.0, nu + 1), np.linspace(0.0, 1.0, nv + 1)
    verts = origin + s[:, None, None] * u + t[None, :, None] * v
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = (i * (nv + 1) + j).ravel()
    b, d = a + nv + 1, a + 1
    tris = np.concatenate([np.stack([a, b, b + 1], 1), np.stack([a, b + 1, d], 1)])
    return verts.reshape(-1, 3), tris.astype(np.int32)


def merge(parts) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate (vertices, triangles) pairs into one mesh."""
    verts, tris, offset = [], [], 0
    for v, t in parts:
        verts.append(v)
        tris.append(t + offset)
        offset += len(v)
    return np.concatenate(verts), np.concatenate(tris).astype(np.int32)


def box_faces(lo, hi, inward: bool = False, skip_bottom: bool = False):
    """The six faces of the axis-aligned box [lo, hi], as a list of (vertices, triangles) pairs,
    facing out (or in for the room). Order: -x, +x, -y, +y, -z, +z (minus skipped)."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    ext = hi - lo
    faces = []
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        u, v = np.zeros(3), np.zeros(3)
        u[i], v[j] = ext[i], ext[j]
        for side in (0, 1):
            if k == 2 and side == 0 and skip_bottom:
                continue
            origin = lo.copy()
            if side:
                origin[k] = hi[k]
            outward_positive = bool(side) != inward  # u x v = +e_k
            faces.append(quad(origin, u, v) if outward_positive else quad(origin, v, u))
    return faces


def box(lo, hi, skip_bottom: bool = True):
    return merge(box_faces(lo, hi, skip_bottom=skip_bottom))


def _ring_bands(first: int, rings: int, per_ring: int) -> list[np.ndarray]:
    """Two triangles per quad between consecutive vertex rings (``rings`` rings of ``per_ring``
    vertices from index ``first``), in open3d's order and orientation."""
    j = np.arange(per_ring)
    j1 = (j + 1) % per_ring
    bands = []
    for i in range(rings - 1):
        b1 = first + per_ring * i
        b2 = b1 + per_ring
        bands.append(np.stack([np.stack([b2 + j, b1 + j1, b1 + j], 1),
                               np.stack([b2 + j, b2 + j1, b1 + j1], 1)], 1).reshape(-1, 3))
    return bands


def _caps(per_ring: int, last_ring: int) -> np.ndarray:
    """Fans from the top pole (vertex 0) to the first ring and from the bottom pole (vertex 1)
    to the ring starting at ``last_ring``, interleaved as open3d builds them."""
    j = np.arange(per_ring)
    j1 = (j + 1) % per_ring
    caps = [np.stack([np.zeros_like(j), 2 + j, 2 + j1], 1),
            np.stack([np.ones_like(j), last_ring + j1, last_ring + j], 1)]
    return np.stack(caps, 1).reshape(-1, 3)


def cylinder_mesh(
    radius: float, height: float, resolution: int, split: int
) -> tuple[np.ndarray, np.ndarray]:
    """Closed cylinder about the z axis, centred at the origin: the same vertices (bit for bit)
    and triangles as open3d's ``TriangleMesh.create_cylinder``, without open3d."""
    step, z_step = 2.0 * math.pi / resolution, height / split
    verts = [(0.0, 0.0, height * 0.5), (0.0, 0.0, -height * 0.5)]
    for i in range(split + 1):
        z = height * 0.5 - z_step * i
        verts += [
            (math.cos(step * j) * radius, math.sin(step * j) * radius, z) for j in range(resolution)
        ]
    tris = np.concatenate(
        [_caps(resolution, 2 + resolution * split)] + _ring_bands(2, split + 1, resolution)
    )
    return np.array(verts, dtype=np.float64), tris.astype(np.int32)


def sphere_mesh(radius: float, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """UV sphere centred at the origin: the same vertices (bit for bit) and triangles as
    open3d's ``TriangleMesh.create_sphere``, without open3d."""
    step = math.pi / resolution
    verts = [(0.0, 0.0, radius), (0.0, 0.0, -radius)]
    for i in range(1, resolution):
        a = step * i
        verts += [
            (
                math.sin(a) * math.cos(step * j) * radius,
                math.sin(a) * math.sin(step * j) * radius,
                math.cos(a) * radius,
            )
            for j in range(2 * resolution)
        ]
    per_ring = 2 * resolution
    tris = np.concatenate(
        [_caps(per_ring, 2 + per_ring * (resolution - 2))]
        + _ring_bands(2, resolution - 1, per_ring)
    )
    return np.array(verts, dtype=np.float64), tris.astype(np.int32)



def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unit vertex normals (V, 3): the sum of the (area-weighted) normals of the triangles at each
    vertex, accumulated in triangle order, as open3d's ``compute_vertex_normals`` does."""
    v0, v1, v2 = (vertices[triangles[:, k]] for k in range(3))
    face = np.cross(v1 - v0, v2 - v0)
    acc = np.zeros_like(vertices)
    np.add.at(acc, triangles.reshape(-1), np.repeat(face, 3, axis=0))
    norm = np.sqrt((acc * acc).sum(axis=1, keepdims=True))
    return np.divide(acc, norm, out=np.zeros_like(acc), where=norm > 0)
