"""UV atlas and colour baking of a mesh.

Conventions:

- **Texture image** ``(S, S, 3) uint8``, row 0 at the top. Texel ``(row r, column c)`` has its
  centre at ``uv = ((c + 0.5) / S, 1 - (r + 0.5) / S)``: ``u`` to the right, ``v`` up, the
  OBJ / trimesh convention (glTF's top-left origin is converted by the exporter).
- **Atlas** (:func:`unwrap`, xatlas): the mesh is cut into charts and re-indexed;
  ``vmap (V',)`` gives the input vertex of every atlas vertex, ``uv (V', 2)`` in [0, 1].
- **Texels** (:func:`rasterise`): every texel whose centre lies in a face (edges included) in UV
  space, with the face and its barycentric coordinates; its surface point is the barycentric
  combination of the face's 3D vertices, so :func:`bake_field` queries the colour field there.
- **Photometric** (:class:`PhotometricBaker`): frames are projected onto the texel points with
  camera-to-world poses (OpenCV camera frame, pixel centres at integer coordinates); a frame sees
  a texel when the texel is in front of it, inside the image, faces it (cosine of the view angle
  at least ``min_cos``) and passes the depth test; colours blend with weight ``cos / distance^2``.
- **Seams**: :func:`dilate` grows the baked texels into the empty texels around the charts, so
  bilinear filtering and mip-mapping never blend in the background.
"""

from __future__ import annotations

import numpy as np
import torch

from .meshing import _evaluate

__all__ = ["unwrap", "rasterise", "surface_points", "face_normals", "bake_field",
           "PhotometricBaker", "dilate", "top_down_view"]


def _check_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected vertices (V, 3) and faces (F, 3), got {v.shape}, {f.shape}")
    if len(f) == 0:
        raise ValueError("the mesh has no faces")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError("faces index vertices that do not exist")
    return v, f


def unwrap(vertices: np.ndarray, faces: np.ndarray, size: int = 2048, padding: int = 4
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """UV atlas of a triangle mesh with xatlas, packed for a ``size`` texture with ``padding``
    texels between charts.

    Returns:
        vmap (V',) int64 input vertex of each atlas vertex, faces (F, 3) int64 into the atlas
        vertices (same face order as the input), uv (V', 2) float64 in [0, 1].
    """
    import xatlas

    v, f = _check_mesh(vertices, faces)
    atlas = xatlas.Atlas()
    atlas.add_mesh(v.astype(np.float32), f.astype(np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution, pack.padding, pack.bilinear = int(size), int(padding), True
    atlas.generate(xatlas.ChartOptions(), pack)
    if atlas.atlas_count != 1:
        raise ValueError(f"xatlas packed the charts into {atlas.atlas_count} atlases, not one")
    vmap, idx, uv = atlas[0]
    return vmap.astype(np.int64), idx.astype(np.int64), uv.astype(np.float64)


def _texel_candidates(xy: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For faces with texel-space corners ``xy (F, 3, 2)``: (face, column, row) of every texel
    centre in each face's bounding box."""
    lo = np.clip(np.ceil(xy.min(axis=1)), 0, size - 1).astype(np.int64)
    hi = np.clip(np.floor(xy.max(axis=1)), 0, size - 1).astype(np.int64)
    w, h = np.maximum(hi - lo + 1, 0).T
    n = w * h
    face = np.repeat(np.arange(len(xy)), n)
    local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    return face, lo[face, 0] + local % w[face], lo[face, 1] + local // w[face]


def _edge(q: np.ndarray, r: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Signed area of the triangles (q, r, p), row by row: q, r, p (N, 2) -> (N,)."""
    return (r[:, 0] - q[:, 0]) * (p[:, 1] - q[:, 1]) - (r[:, 1] - q[:, 1]) * (p[:, 0] - q[:, 0])


def rasterise(uv: np.ndarray, faces: np.ndarray, size: int, chunk: int = 1024
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The texels of a ``size`` x ``size`` texture covered by the faces in UV space.

    A texel centre on an edge shared by two faces goes to the face with the lower index.

    Args:
        uv: (V, 2) in [0, 1]; faces: (F, 3) int into ``uv``.
    Returns:
        texel (T,) int64 linear index ``row * size + column`` (ascending), face (T,) int64 and
        bary (T, 3) float64 barycentric coordinates (non-negative, summing to 1).
    """
    uv, faces = np.asarray(uv, np.float64), np.asarray(faces, np.int64)
    if uv.ndim != 2 or uv.shape[1] != 2 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"expected uv (V, 2) and faces (F, 3), got {uv.shape}, {faces.shape}")
    xy = np.stack([uv[:, 0] * size - 0.5, (1.0 - uv[:, 1]) * size - 0.5], axis=-1)
    parts = []
    for s in range(0, len(faces), chunk):
        tri = xy[faces[s:s + chunk]]  # (f, 3, 2)
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        face, col, row = _texel_candidates(tri, size)
        p = np.stack([col, row], axis=-1).astype(np.float64)
        ok = np.abs(area[face]) > 1e-12
        face, col, row, p = face[ok], col[ok], row[ok], p[ok]
        qa, qb, qc = a[face], b[face], c[face]
        bary = np.stack([_edge(qb, qc, p), _edge(qc, qa, p), _edge(qa, qb, p)],
                        axis=-1) / area[face, None]
        inside = (bary >= -1e-9).all(axis=1)
        parts.append((row[inside] * size + col[inside], face[inside] + s,
                      np.clip(bary[inside], 0.0, None)))
    texel, face, bary = (np.concatenate(x) for x in zip(*parts, strict=True))
    texel, first = np.unique(texel, return_index=True)  # faces come in ascending order
    bary = bary[first]
    return texel, face[first], bary / bary.sum(axis=1, keepdims=True)


def surface_points(vertices: np.ndarray, faces: np.ndarray, face: np.ndarray,
                   bary: np.ndarray) -> np.ndarray:
    """(T, 3) the 3D points at barycentric ``bary (T, 3)`` of faces ``face (T,)``."""
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)[face]]  # (T, 3, 3)
    return np.einsum("tk,tkj->tj", bary, tri)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unit normals of counter-clockwise faces (zero for degenerate faces)."""
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(norm > 0, n / np.maximum(norm, 1e-300), 0.0)


def bake_field(field, points: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """(T, 3) uint8 colours of the scene field's colour decoder at ``points (T, 3)``, queried in
    batches of ``chunk`` without gradients."""
    p = torch.tensor(np.asarray(points, np.float64), dtype=field.volume.embeddings.dtype,
                     device=field.volume.keys.device)  # a copy: the input may be read-only
    if p.shape[0] == 0:
        return np.zeros((0, 3), np.uint8)
    (rgb,) = _evaluate(field.color, p, int(chunk))
    return np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)


class PhotometricBaker:
    """Weighted blend of the input frames' colours at texel points (see the module docstring).

    Args:
        points: (T, 3) world texel points; normals: (T, 3) unit surface normals there.
        depth_tolerance: metres; min_cos: the smallest cosine of the view angle kept.
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray, depth_tolerance: float = 0.03,
                 min_cos: float = 0.2):
        self.points = np.asarray(points, np.float64)
        self.normals = np.asarray(normals, np.float64)
        if self.points.shape != self.normals.shape or self.points.ndim != 2:
            raise ValueError(f"expected points and normals (T, 3), got {self.points.shape}, "
                             f"{self.normals.shape}")
        self.tol, self.min_cos = float(depth_tolerance), float(min_cos)
        self.weight = np.zeros(len(self.points))
        self.colour = np.zeros((len(self.points), 3))

    def add_view(self, rgb: np.ndarray, depth: np.ndarray, pose: np.ndarray, K: np.ndarray
                 ) -> int:
        """Blend one frame in: rgb (H, W, 3) uint8, depth (H, W) metres (0 invalid), pose (4, 4)
        camera-to-world, K (3, 3). Returns the number of texels the frame sees."""
        R, t = np.asarray(pose)[:3, :3], np.asarray(pose)[:3, 3]
        cam = (self.points - t) @ R
        z = cam[:, 2]
        front = z > 1e-6
        zs = np.where(front, z, 1.0)
        u = np.round(K[0, 0] * cam[:, 0] / zs + K[0, 2]).astype(np.int64)
        v = np.round(K[1, 1] * cam[:, 1] / zs + K[1, 2]).astype(np.int64)
        h, w = depth.shape
        ok = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = np.nonzero(ok)[0]
        d = depth[v[idx], u[idx]]
        idx = idx[(d > 0) & (np.abs(z[idx] - d) <= self.tol)]
        ray = t - self.points[idx]
        dist = np.linalg.norm(ray, axis=1)
        cos = np.einsum("ij,ij->i", self.normals[idx], ray) / np.maximum(dist, 1e-9)
        keep = cos >= self.min_cos
        idx, wgt = idx[keep], cos[keep] / np.maximum(dist[keep], 1e-3) ** 2
        self.weight[idx] += wgt
        self.colour[idx] += wgt[:, None] * rgb[v[idx], u[idx]].astype(np.float64)
        return int(idx.size)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """(T, 3) uint8 blended colours (0 where unseen) and (T,) bool: seen by some frame."""
        seen = self.weight > 0
        out = np.zeros_like(self.colour)
        out[seen] = self.colour[seen] / self.weight[seen, None]
        return np.round(np.clip(out, 0, 255)).astype(np.uint8), seen


def dilate(image: np.ndarray, mask: np.ndarray, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Grow the texels where ``mask (S, S)`` is True into their empty neighbours ``iterations``
    times (each new texel takes the mean of its filled 3x3 neighbours). Returns the image and
    the grown mask; the inputs are not modified."""
    import cv2

    img = np.asarray(image).astype(np.float32) * mask[..., None]
    m = mask.astype(np.float32)
    kernel = np.ones((3, 3), np.float32)
    for _ in range(int(iterations)):
        total = cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        count = cv2.filter2D(m, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        new = (m == 0) & (count > 0)
        if not new.any():
            break
        img[new] = total[new] / count[new, None]
        m[new] = 1.0
    return np.round(img).clip(0, 255).astype(np.uint8), m > 0


def top_down_view(points: np.ndarray, colours: np.ndarray, size: int = 512, splat: int = 1
                  ) -> np.ndarray:
    """(size, size, 3) uint8 orthographic point splat looking along the axis of smallest extent,
    from its negative side (the first camera's "up" when that axis is y, OpenCV y down): per
    pixel, the point of smallest coordinate along it wins; each splat then grows by ``splat``
    pixels into the empty ones around it (:func:`dilate`). Background white."""
    p = np.asarray(points, np.float64)
    out = np.full((size, size, 3), 255, np.uint8)
    if len(p) == 0:
        return out
    ext = np.ptp(p, axis=0)
    up = int(np.argmin(ext))
    a, b = [i for i in range(3) if i != up]
    scale = (size - 1) / max(ext[a], ext[b], 1e-9)
    col = np.clip(((p[:, a] - p[:, a].min()) * scale).astype(np.int64), 0, size - 1)
    row = np.clip(((p[:, b] - p[:, b].min()) * scale).astype(np.int64), 0, size - 1)
    order = np.argsort(-p[:, up], kind="stable")  # the nearest point is written last
    out[row[order], col[order]] = np.asarray(colours)[order]
    hit = np.zeros((size, size), bool)
    hit[row, col] = True
    grown, filled = dilate(out, hit, splat)
    out[filled] = grown[filled]
    return out
