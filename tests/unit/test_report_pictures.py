"""The report's pictures: ray-cast mesh views coloured by error at known pixels, back faces passed
through, exact vertex distances, the frames picture, and both pictures inside the report."""

import re

import matplotlib
import numpy as np
import pytest
import trimesh

from pipeline.report import report_pictures as rp
from pipeline.report.report import write_outputs

PNG = b"\x89PNG\r\n\x1a\n"


def _grid(x0, x1, y0, y1, z, n=21, up=True) -> trimesh.Trimesh:
    """A flat grid mesh at height z over [x0, x1] x [y0, y1], normals +z (or -z)."""
    xs, ys = np.linspace(x0, x1, n), np.linspace(y0, y1, n)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    v = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = (
        idx[:-1, :-1].ravel(),
        idx[1:, :-1].ravel(),
        idx[1:, 1:].ravel(),
        idx[:-1, 1:].ravel(),
    )
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return trimesh.Trimesh(v, f if up else f[:, ::-1], process=False)


def _project(view: rp.View, p) -> tuple[int, int]:
    """(row, column) of world point ``p`` in ``view``."""
    x = np.linalg.inv(view.pose) @ np.append(p, 1.0)
    u = view.K @ (x[:3] / x[2])
    return int(round(u[1])), int(round(u[0]))


def _cmap(t: float) -> np.ndarray:
    return 255 * np.array(matplotlib.colormaps[rp.ERROR_CMAP](t)[:3])


def test_vertex_distances_are_exact():
    gt = _grid(-1, 1, -1, 1, 0.0, n=5)
    pts = np.array([[0.3, 0.2, 0.07], [0.0, 0.0, -0.02], [1.5, 0.0, 0.0], [0.1, 0.9, 0.0]])
    d = rp.vertex_distances(pts, gt.vertices, gt.faces)
    assert d == pytest.approx([0.07, 0.02, 0.5, 0.0], abs=1e-6)
    assert rp.vertex_distances(np.zeros((0, 3)), gt.vertices, gt.faces).shape == (0,)


def test_mesh_error_picture_shows_the_error_colours_at_known_pixels():
    """Floor at z = 0 against a ground truth at z = 0, except its +x part lifted 5 cm: the
    left part renders in the colour map's 0 colour, the lifted part in its top colour."""
    gt = _grid(-1, 1, -0.75, 0.75, 0.0)
    pred = _grid(-1, 1, -0.75, 0.75, 0.0)
    v = pred.vertices.copy()
    v[v[:, 0] > 0.25, 2] += 0.05
    pics = rp.mesh_error_views(v, pred.faces, gt.vertices, gt.faces)
    assert pics["vmax_m"] == pytest.approx(0.05, abs=1e-6) and pics["p50_m"] == pytest.approx(
        0.0, abs=1e-6
    )
    names = [n for n, _ in pics["views"]]
    assert names[0] == "from above" and len(names) == 3
    views = rp.overview_views(v, rp.up_direction(v))
    top = pics["views"][0][1]
    assert top.shape == (rp.VIEW_SIZE[1], rp.VIEW_SIZE[0], 3) and top.dtype == np.uint8
    # seen almost head-on from above: shading ~1, so the pixel is the colour map's colour
    for point, t in (((-0.6, 0.3, 0.0), 0.0), ((-0.6, -0.4, 0.0), 0.0), ((0.7, 0.2, 0.05), 1.0)):
        r, c = _project(views[0], point)
        assert np.abs(top[r, c].astype(float) - _cmap(t)).max() < 12, (point, top[r, c], _cmap(t))
    # outside the mesh: background
    assert (top[0, 0] == 255).all()
    # the oblique views show the same colours, shaded darker (45 degrees: cos ~ 0.7)
    side = pics["views"][1][1]
    r, c = _project(views[1], (-0.6, 0.0, 0.0))
    shade = rp.AMBIENT + (1 - rp.AMBIENT) * np.cos(np.radians(45))
    assert np.abs(side[r, c].astype(float) - shade * _cmap(0.0)).max() < 15


def test_back_faces_are_passed_through():
    """A ceiling above the floor, facing down (into the room): from above, the floor shows."""
    floor = _grid(-1, 1, -0.75, 0.75, 0.0)
    ceiling = _grid(-1, 1, -0.75, 0.75, 0.5, up=False)
    mesh = trimesh.util.concatenate([floor, ceiling])
    colours = np.zeros((len(mesh.vertices), 3))
    colours[: len(floor.vertices)] = (1.0, 0.0, 0.0)  # floor red
    colours[len(floor.vertices) :] = (0.0, 0.0, 1.0)  # ceiling blue
    view = rp.overview_views(floor.vertices, np.array([0, 0, 1.0]))[0]
    img, hit = rp.render_mesh(mesh.vertices, mesh.faces, colours, view)
    r, c = _project(view, (0.2, 0.1, 0.0))
    assert hit[r, c] and img[r, c, 0] > 240 and img[r, c, 2] < 10
    flipped = rp.render_mesh(mesh.vertices, mesh.faces[:, ::-1], colours, view)[0]
    assert flipped[r, c, 2] > 240 and flipped[r, c, 0] < 10  # now the ceiling faces up: it shows
    with pytest.raises(ValueError, match="colours must have shape"):
        rp.render_mesh(mesh.vertices, mesh.faces, colours[:3], view)


def test_up_direction_from_cameras_and_from_the_mesh():
    level = np.tile(np.eye(4), (3, 1, 1))  # OpenCV cameras, y down = world +y
    assert rp.up_direction(np.zeros((3, 3)), level) == pytest.approx([0, -1, 0])
    flat = _grid(-2, 2, -1, 1, 0.3).vertices
    assert rp.up_direction(flat) == pytest.approx([0, 0, 1], abs=1e-9)


def test_frames_picture_and_report_embed_both_pictures(tmp_path):
    from PIL import Image

    h, w = 24, 32
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = 255  # input red
    depth = np.full((h, w), 2.0)
    depth[:, :4] = 0.0
    rend = np.zeros((6, 8, 3))
    rend[..., 1] = 1.0  # rendering green
    rend[0, 0] = np.nan
    frames = [
        {
            "frame": 9,
            "rgb": rgb,
            "depth": depth,
            "rgb_render": rend,
            "depth_render": np.full((6, 8), 2.1),
        }
    ]
    gt = _grid(-1, 1, -0.75, 0.75, 0.0)
    pictures = {
        "mesh_views": rp.mesh_error_views(
            gt.vertices + [0, 0, 0.01], gt.faces, gt.vertices, gt.faces
        ),
        "frames": frames,
    }
    written = write_outputs(
        tmp_path, {"schema": 1, "reconstruction": None, "series": {}}, pictures=pictures
    )
    names = {p.name for p in written}
    assert {"mesh_accuracy.png", "frames.png"} <= names
    with Image.open(tmp_path / "frames.png") as im:
        img = np.asarray(im.convert("RGB")).astype(int)
    red = (np.abs(img - [255, 0, 0]).max(-1) < 30).sum()
    green = (np.abs(img - [0, 255, 0]).max(-1) < 30).sum()
    assert red > 1000 and green > 1000
    html = (tmp_path / "report.html").read_text()
    srcs = re.findall(r"src=['\"]([^'\"]*)", html)
    assert len(srcs) == 2 and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert "mesh_accuracy.png" in html and "frames.png" in html
    assert (tmp_path / "mesh_accuracy.png").read_bytes()[:8] == PNG
    assert "rgb_render" not in (tmp_path / "metrics.json").read_text()
