"""The report's pictures: the reconstructed mesh coloured by its error, seen from three viewpoints,
and a few held-out frames beside the model's rendering of them.

Rendering is CPU ray casting with Open3D's ``RaycastingScene`` (Embree): it needs no display, EGL
or OSMesa context (which Open3D's ``OffscreenRenderer`` and pyrender need and a headless batch
node often lacks), and Open3D is already a dependency. One ray per pixel, first front-facing hit:
faces seen from behind are skipped (the ray goes on through them), so a room seen from outside
shows its inside instead of the back of its walls and ceiling. Front is the side the normal
points to (counter-clockwise winding), which for the pipeline's meshes is the free space the
camera saw (:mod:`spslam.meshing`). Colours are the vertices' (interpolated across each
triangle), shaded by a head light: ``colour * (AMBIENT + (1 - AMBIENT) cos)``, cos the angle
between the ray and the face normal (1 for a face seen head-on).

The error of a vertex is its distance to the ground-truth surface (exact point-to-triangle
distance, :func:`vertex_distances`), coloured on ``ERROR_CMAP`` from 0 to the 95th percentile of
the vertex errors, so the colours spread over the errors the mesh has instead of saturating.
Positions are metres; poses camera-to-world in the OpenCV camera frame (x right, y down, z ahead).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

__all__ = ["View", "vertex_distances", "up_direction", "overview_views", "render_mesh",
           "error_colours", "mesh_error_views", "plot_mesh_views", "plot_frames"]

AMBIENT = 0.35
ERROR_CMAP = "turbo"
DEPTH_CMAP = "viridis"
BACKGROUND = 1.0  # white
VIEW_SIZE = (480, 360)  # width, height of each mesh view, pixels
FOV_Y_DEG = 45.0
_DPI = 110


@dataclass(frozen=True)
class View:
    """A pinhole camera: ``name``, ``pose`` (4, 4) camera-to-world, ``K`` (3, 3), image size."""

    name: str
    pose: np.ndarray
    K: np.ndarray
    width: int
    height: int

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Origins and unit directions (H * W, 3) of the pixel centres, row by row."""
        v, u = np.mgrid[0:self.height, 0:self.width].astype(np.float64)
        pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)
        d = pix @ np.linalg.inv(self.K).T @ self.pose[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(self.pose[:3, 3], d.shape).copy(), d


def have_open3d() -> bool:
    """Whether open3d (the ray caster of these pictures) can be imported."""
    try:
        import open3d  # noqa: F401
    except ImportError:
        return False
    return True


def _scene(vertices: np.ndarray, faces: np.ndarray):
    """An open3d ``RaycastingScene`` of the mesh."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)))
    return scene


def vertex_distances(vertices, ref_vertices, ref_faces) -> np.ndarray:
    """(V,) distance in metres of each of ``vertices`` (V, 3) to the surface of the reference
    mesh (``ref_vertices`` (R, 3), ``ref_faces`` (F, 3)); exact point-to-triangle distance."""
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(vertices) == 0:
        return np.zeros(0)
    import open3d as o3d

    scene = _scene(ref_vertices, ref_faces)
    q = o3d.core.Tensor(vertices.astype(np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)


def up_direction(vertices, camera_poses=None) -> np.ndarray:
    """World up (3,) unit: minus the mean camera y axis (cameras are held roughly level) when
    camera-to-world ``camera_poses`` (N, 4, 4) are given, else the axis of least extent of the
    vertices (the floor plane's normal for a room), signed towards +z of the world."""
    if camera_poses is not None and len(camera_poses):
        up = -np.asarray(camera_poses, dtype=np.float64)[:, :3, 1].mean(axis=0)
        if np.linalg.norm(up) > 1e-6:
            return up / np.linalg.norm(up)
    x = np.asarray(vertices, dtype=np.float64)
    _, _, vt = np.linalg.svd(x - x.mean(axis=0), full_matrices=False)
    up = vt[-1]
    return up if up[2] >= 0 else -up


def _look_from(name: str, centre, direction, up, dist: float, size=VIEW_SIZE) -> View:
    """A camera ``dist`` from ``centre`` along unit ``direction``, looking at it, image-up
    ``up``."""
    z = -np.asarray(direction, float)
    y = -(up - (up @ z) * z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], 1)
    pose[:3, 3] = np.asarray(centre, float) - z * dist
    f = 0.5 * size[1] / np.tan(np.radians(FOV_Y_DEG) / 2)
    K = np.array([[f, 0, (size[0] - 1) / 2], [0, f, (size[1] - 1) / 2], [0, 0, 1.0]])
    return View(name, pose, K, size[0], size[1])


def overview_views(vertices, up, size=VIEW_SIZE) -> list[View]:
    """Three views of the whole mesh: from above (its long side across the image) and from two
    opposite sides 45 degrees above the horizon. The camera distance fits the central 98 % of the
    vertices (per axis) into the image height."""
    x = np.asarray(vertices, dtype=np.float64)
    up = np.asarray(up, float) / np.linalg.norm(up)
    lo, hi = np.percentile(x, 1, axis=0), np.percentile(x, 99, axis=0)
    centre, radius = (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    flat = (x - centre) - np.outer((x - centre) @ up, up)
    _, _, vt = np.linalg.svd(flat, full_matrices=False)
    e1 = vt[0] - (vt[0] @ up) * up
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    dist = 0.9 * radius / np.tan(np.radians(FOV_Y_DEG) / 2)
    el = np.radians(45.0)
    views = [_look_from("from above", centre, up, e2, dist, size)]
    for name, az in (
        ("from the side, 45 deg up", np.radians(-60.0)),
        ("from the opposite side, 45 deg up", np.radians(120.0)),
    ):
        w = np.cos(el) * (np.cos(az) * e1 + np.sin(az) * e2) + np.sin(el) * up
        views.append(_look_from(name, centre, w, up, dist, size))
    return views


def render_mesh(
    vertices, faces, colours, view: View, max_layers: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the mesh (``vertices`` (V, 3), ``faces`` (F, 3), per-vertex ``colours`` (V, 3) in
    [0, 1]) from ``view``; back faces are passed through (at most ``max_layers`` surfaces per ray).

    Returns:
        (H, W, 3) uint8 image (white where no front face is hit) and the (H, W) hit mask.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces, colours = np.asarray(faces, dtype=np.int64), np.asarray(colours, dtype=np.float64)
    if colours.shape != vertices.shape:
        raise ValueError(f"colours must have shape {vertices.shape}, got {colours.shape}")
    origin, d = view.rays()
    out = np.full((len(d), 3), BACKGROUND)
    hit = np.zeros(len(d), dtype=bool)
    if len(faces) == 0:
        return _image(out, hit, view)
    import open3d as o3d

    scene = _scene(vertices, faces)
    eps = 1e-5 * max(float(np.ptp(vertices, axis=0).max()), 1e-3)
    active = np.arange(len(d))
    for _ in range(max_layers):
        rays = np.concatenate([origin[active], d[active]], 1).astype(np.float32)
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        normal = ans["primitive_normals"].numpy().astype(np.float64)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        cos = -(normal * d[active]).sum(axis=1)
        front = np.isfinite(t) & (cos > 0)
        if front.any():
            rows = active[front]
            tri = faces[ans["primitive_ids"].numpy()[front].astype(np.int64)]
            uv = ans["primitive_uvs"].numpy()[front].astype(np.float64)
            w = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], 1)
            c = np.einsum("nk,nkc->nc", w, colours[tri])
            out[rows] = c * (AMBIENT + (1 - AMBIENT) * cos[front, None])
            hit[rows] = True
        back = np.isfinite(t) & ~front
        origin[active[back]] += (t[back, None] + eps) * d[active[back]]
        active = active[back]
        if len(active) == 0:
            break
    return _image(out, hit, view)


def _image(out: np.ndarray, hit: np.ndarray, view: View) -> tuple[np.ndarray, np.ndarray]:
    img = np.clip(np.round(255 * out), 0, 255).astype(np.uint8).reshape(view.height, view.width, 3)
    return img, hit.reshape(view.height, view.width)


def error_colours(dist_m, vmax_m: float) -> np.ndarray:
    """(V,) distances -> (V, 3) colours in [0, 1] on ``ERROR_CMAP`` over [0, vmax_m]."""
    cmap = matplotlib.colormaps[ERROR_CMAP]
    return cmap(np.clip(np.asarray(dist_m, float) / vmax_m, 0.0, 1.0))[:, :3]


def mesh_error_views(vertices, faces, ref_vertices, ref_faces, camera_poses=None,
                     size=VIEW_SIZE) -> dict | None:
    """The mesh coloured by each vertex's distance to the reference mesh, from
    :func:`overview_views`. Returns ``{"views": [(name, (H, W, 3) uint8)], "vmax_m": colour
    scale top (95th percentile of the vertex errors), "p50_m", "max_m"}``, or None where open3d
    is not installed (the GPU bench machine)."""
    if not have_open3d():
        return None
    dist = vertex_distances(vertices, ref_vertices, ref_faces)
    vmax = float(np.percentile(dist, 95)) if len(dist) else 0.0
    vmax = vmax if vmax > 0 else max(float(dist.max(initial=0.0)), 1e-4)
    colours = error_colours(dist, vmax)
    up = up_direction(vertices, camera_poses)
    views = [
        (v.name, render_mesh(vertices, faces, colours, v)[0])
        for v in overview_views(vertices, up, size)
    ]
    return {
        "views": views,
        "vmax_m": vmax,
        "p50_m": float(np.median(dist)) if len(dist) else 0.0,
        "max_m": float(dist.max(initial=0.0)),
    }


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=_DPI, bbox_inches="tight")
    plt.close(fig)
    return Path(path)


def plot_mesh_views(path: Path, pictures: dict) -> Path:
    """One PNG: the views of :func:`mesh_error_views` side by side, with the colour bar."""
    views = pictures["views"]
    fig, axes = plt.subplots(1, len(views), figsize=(4.4 * len(views), 3.9), squeeze=False)
    for ax, (name, img) in zip(axes[0], views, strict=True):
        ax.imshow(img)
        ax.set_title(name, fontsize=9)
        ax.set_axis_off()
    vmax_cm = 100.0 * pictures["vmax_m"]
    mappable = plt.cm.ScalarMappable(norm=matplotlib.colors.Normalize(0, vmax_cm), cmap=ERROR_CMAP)
    bar = fig.colorbar(mappable, ax=list(axes[0]), fraction=0.025, pad=0.01, extend="max")
    bar.set_label("distance to ground truth [cm] (0 to the 95th percentile)")
    fig.suptitle(
        f"Reconstruction error per vertex (median {100 * pictures['p50_m']:.2f} cm, "
        f"95th percentile {vmax_cm:.2f} cm, max {100 * pictures['max_m']:.2f} cm)",
        fontsize=10,
    )
    return _save(fig, path)


def plot_frames(path: Path, frames: Sequence[dict]) -> Path:
    """One row per frame: input colour, rendered colour, input depth, rendered depth (both depths
    on the row's scale, grey where there is none). Each frame: ``{"frame": index, "rgb" (H, W, 3)
    uint8, "depth" (H, W) metres, "rgb_render" (h, w, 3) in [0, 1], "depth_render" (h, w)
    metres}``; NaN in the renders marks pixels not rendered (no input depth)."""
    fig, axes = plt.subplots(len(frames), 4, figsize=(13, 2.9 * len(frames)), squeeze=False)
    cmap = matplotlib.colormaps[DEPTH_CMAP].with_extremes(bad="0.75")
    for row, f in zip(axes, frames, strict=True):
        depth = np.where(np.asarray(f["depth"], float) > 0, f["depth"], np.nan)
        valid = depth[np.isfinite(depth)]
        lo, hi = (float(valid.min()), float(valid.max())) if valid.size else (0.0, 1.0)
        rgb_r = np.nan_to_num(np.clip(f["rgb_render"], 0, 1), nan=0.75)
        cells = (
            (f["rgb"], None, "input colour"),
            (rgb_r, None, "rendered colour"),
            (depth, cmap, "input depth"),
            (f["depth_render"], cmap, "rendered depth"),
        )
        for ax, (img, cm, name) in zip(row, cells, strict=True):
            shown = ax.imshow(
                img,
                cmap=cm,
                vmin=lo if cm else None,
                vmax=hi if cm else None,
                extent=(0, depth.shape[1], depth.shape[0], 0),
                interpolation="nearest",
            )
            ax.set_title(f"frame {f['frame']}: {name}", fontsize=9)
            ax.set_axis_off()
        fig.colorbar(shown, ax=list(row), fraction=0.02, pad=0.01, label="depth [m]")
    return _save(fig, path)
