"""The synthetic RGB-D generator: layout, determinism, exact geometric consistency, path, noise."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from pipeline.errors import InputError
from pipeline.synth import synth
from pipeline.synth.synth import SynthOptions, generate
from pipeline.synth.synth_raycast import Open3dCaster, TorchCaster, coarse_mesh
from pipeline.synth.synth_scene import build_scene, cylinder_mesh, scene_mesh, sphere_mesh

TINY = dict(frames=6, width=64, height=48)


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    calls = []
    res = generate(tmp_path_factory.mktemp("synth") / "clean", SynthOptions(**TINY),
                   progress=lambda i, n: calls.append((i, n)))
    return res, calls


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    return generate(tmp_path_factory.mktemp("synth") / "noisy", SynthOptions(**TINY, noise=True))


@pytest.fixture(scope="module")
def mesh_scene(clean):
    mesh = o3d.io.read_triangle_mesh(str(clean[0].mesh_path))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return mesh, rc


def _list(path: Path) -> list[list[str]]:
    lines = path.read_text().splitlines()
    assert len(lines) >= 3 and all(line.startswith("#") for line in lines[:3])
    return [line.split() for line in lines[3:]]


def _poses(root: Path) -> list[np.ndarray]:
    return [synth.parse_pose_line(" ".join(r)) for r in _list(root / "groundtruth.txt")]


def _imread(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, f"cannot read {path}"
    return img


def _depth(root: Path, i: int) -> np.ndarray:
    stamp = _list(root / "depth.txt")[i][0]
    return _imread(root / "depth" / f"{stamp}.png")


def _rgb(root: Path, i: int) -> np.ndarray:
    stamp = _list(root / "rgb.txt")[i][0]
    return _imread(root / "rgb" / f"{stamp}.png")[..., ::-1]


def _backproject(depth_m, intr, pose, shift=0.0) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) of the valid pixels and their (v, u) indices (N, 2)."""
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u]
    cam = np.stack([(u - intr["cx"] - shift) / intr["fx"] * z,
                    (v - intr["cy"] - shift) / intr["fy"] * z, z], 1)
    return cam @ pose[:3, :3].T + pose[:3, 3], np.stack([v, u], 1)


def _dist(rc, pts) -> np.ndarray:
    return rc.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()


def test_layout_and_formats(clean):
    res, calls = clean
    root = res.root
    assert calls == [(i, 6) for i in range(1, 7)]
    assert res.frames == 6 and res.mesh_path == root / "mesh.ply"
    assert res.trajectory_path == root / "groundtruth.txt"
    stamps = synth.timestamps(6, 30.0)
    assert stamps[:2] == ["1000.000000", "1000.033333"]
    for kind in ("rgb", "depth"):
        assert _list(root / f"{kind}.txt") == [[s, f"{kind}/{s}.png"] for s in stamps]
        assert sorted(p.name for p in (root / kind).iterdir()) == [f"{s}.png" for s in stamps]
    gt = _list(root / "groundtruth.txt")
    assert [r[0] for r in gt] == stamps and all(len(r) == 8 and float(r[7]) >= 0 for r in gt)
    assert all(len(v.split(".")[1]) >= 6 for r in gt for v in r)
    intr = json.loads((root / "intrinsics.json").read_text())
    assert intr == res.intrinsics == {"fx": 52.5, "fy": 52.5, "cx": 31.5, "cy": 23.5, "width": 64,
                                      "height": 48, "depth_scale": 5000}
    meta = json.loads((root / "synth.json").read_text())
    assert meta["version"] == synth.VERSION and meta["seed"] == 0 and meta["options"]["frames"] == 6
    rgb, depth = _rgb(root, 0), _depth(root, 0)
    assert rgb.dtype == np.uint8 and rgb.shape == (48, 64, 3)
    assert depth.dtype == np.uint16 and depth.shape == (48, 64)
    assert (depth > 0).all()  # closed room, clean mode: every pixel measures
    z = depth / 5000.0
    assert 0.5 < np.median(z) < 4.0 and z.min() > 0.3


def test_mesh_has_colours_and_normals(mesh_scene):
    mesh, _ = mesh_scene
    assert mesh.has_vertex_colors() and mesh.has_vertex_normals() and len(mesh.triangles) > 10000
    colours = np.asarray(mesh.vertex_colors)
    assert colours.std(axis=0).min() > 0.05
    lo, hi = mesh.get_min_bound(), mesh.get_max_bound()
    np.testing.assert_allclose(lo, [-2.5, -2.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(hi, [2.5, 2.0, 2.7], atol=1e-9)


def test_deterministic(clean, tmp_path):
    again = generate(tmp_path / "again", SynthOptions(**TINY))

    def digest(root):
        return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file()}

    first = digest(clean[0].root)
    assert len(first) == 6 * 2 + 6 and first == digest(again.root)


def test_backprojected_png_depth_lies_on_mesh(clean, mesh_scene):
    root, intr = clean[0].root, clean[0].intrinsics
    _, rc = mesh_scene
    for i, pose in enumerate(_poses(root)):
        z = _depth(root, i) / 5000.0
        pts, vu = _backproject(z, intr, pose)
        # PNG rounding: half a 1/5000 m step in z, times |ray| per unit z (<= 1.24 at 64x48).
        assert _dist(rc, pts).max() < 1.25e-4
        off = np.flatnonzero((vu[:, 0] == 5) & (vu[:, 1] == 50))  # a pixel far from the centre
        assert len(off) == 1 and _dist(rc, pts[off])[0] < 1.25e-4


def test_exact_render_lies_on_mesh_and_half_pixel_shift_would_not(clean, mesh_scene):
    root, intr = clean[0].root, clean[0].intrinsics
    scene = build_scene(0)
    _, rc = mesh_scene
    pose = _poses(root)[3]
    depth, rgb, cos_inc = synth.render(scene, Open3dCaster(scene), pose, synth.pixel_rays(intr))
    pts, _ = _backproject(depth, intr, pose)
    assert _dist(rc, pts).max() < 1e-5
    shifted, _ = _backproject(depth, intr, pose, shift=0.5)
    assert _dist(rc, shifted).max() > 1e-3  # the test can see a half-pixel convention error
    assert np.array_equal(np.round(depth * 5000).astype(np.uint16), _depth(root, 3))
    assert np.array_equal(np.round(rgb * 255).astype(np.uint8), _rgb(root, 3))
    assert ((cos_inc > 0) & (cos_inc <= 1)).all()


def test_colour_has_gradients(clean):
    rgb = _rgb(clean[0].root, 2).astype(np.float64)
    gy, gx = np.gradient(rgb.mean(axis=2))
    assert np.mean(np.hypot(gx, gy) > 0.25) > 0.7  # > 70 % of pixels with a visible gradient
    assert rgb.std() > 20


def test_path_is_smooth_and_clear():
    for seed in (0, 1):
        scene = build_scene(seed)
        rc = Open3dCaster(scene)
        poses = synth.camera_poses(seed, np.arange(300) / 30.0, rc)
        step, turn = synth.path_steps(poses)
        assert step.max() < 0.02 and turn.max() < 2.0 and step.min() > 0.002
        assert rc.distance(poses[:, :3, 3]).min() >= 0.4
        rot = poses[:, :3, :3]
        np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1),
                                   np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)
        assert np.allclose(np.linalg.det(rot), 1.0)
        # the camera's down axis points roughly down the world z axis (hand-held, upright)
        assert (poses[:, 2, 1] < -0.7).all()
    # prefix property: a shorter sequence is the start of the longer one
    short = synth.camera_poses(0, np.arange(6) / 30.0, Open3dCaster(build_scene(0)))
    long = synth.camera_poses(0, np.arange(300) / 30.0, Open3dCaster(build_scene(0)))
    np.testing.assert_allclose(short, long[:6])


def test_seed_changes_scene_and_path():
    a, b = build_scene(0), build_scene(1)
    assert not all(
        np.array_equal(x.vertices, y.vertices) for x, y in zip(a.objects, b.objects, strict=True)
    )
    pa = synth.camera_poses(0, np.arange(3) / 30.0, Open3dCaster(a))
    pb = synth.camera_poses(1, np.arange(3) / 30.0, Open3dCaster(b))
    assert np.abs(pa - pb).max() > 0.05


def test_noise_mode(clean, noisy):
    c, n = clean[0].root, noisy.root
    assert json.loads((n / "synth.json").read_text())["options"]["noise"] is True
    for i in range(6):
        dc, dn = _depth(c, i).astype(np.float64) / 5000, _depth(n, i).astype(np.float64) / 5000
        assert not np.array_equal(dc, dn)
        dropout = np.mean(dn == 0)
        assert 0.01 < dropout < 0.5
        both = dn > 0
        err = np.abs(dn[both] - dc[both])
        assert np.median(err) < 0.02 and np.median(err) > 0
        rc, rn = _rgb(c, i).astype(np.float64), _rgb(n, i).astype(np.float64)
        assert 0.5 < np.abs(rc - rn).mean() < 25


def test_noisy_depth_model():
    rng = np.random.default_rng(0)
    depth = np.full((60, 80), 2.0)
    depth[:, 40:] = 3.0  # a depth edge at column 40
    cos_inc = np.ones_like(depth)
    cos_inc[:10] = np.cos(np.radians(85.0))  # grazing rows
    out = synth.noisy_depth(depth, cos_inc, rng)
    assert (out[:10] == 0).all()
    assert (out[10:, 39:41] == 0).all()
    valid = out[10:, 5:30]
    assert (valid > 0).mean() > 0.9 and abs(np.median(valid[valid > 0]) - 2.0) < 0.02
    assert (synth.noisy_depth(np.zeros((8, 8)), np.zeros((8, 8)), rng) == 0).all()


def test_depth_to_png_scale_and_range():
    png = synth.depth_to_png(np.array([[0.0, 1.0, 0.00005, 13.107, 13.108, np.inf]]))
    assert png.dtype == np.uint16
    assert png.tolist() == [[0, 5000, 0, 65535, 0, 0]]


def test_errors(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("keep me")
    with pytest.raises(InputError):
        generate(tmp_path / "full", SynthOptions(**TINY))
    assert (tmp_path / "full" / "x").read_text() == "keep me"
    with pytest.raises(ValueError):
        SynthOptions(frames=0)
    with pytest.raises(ValueError):
        SynthOptions(width=4)
    with pytest.raises(ValueError):
        SynthOptions(seed=-1)


# ---------------------------------------------------------------- without open3d (the GPU bench)


def test_primitives_are_open3ds_bit_for_bit():
    for radius, res in ((0.14, 24), (0.3, 24), (1.0, 3)):
        ref = o3d.geometry.TriangleMesh.create_sphere(radius, resolution=res)
        v, f = sphere_mesh(radius, res)
        assert np.array_equal(np.asarray(ref.vertices), v) and np.array_equal(
            np.asarray(ref.triangles), f
        )
    for radius, height, res, split in ((0.07, 0.25, 48, 2), (0.02, 1.45, 48, 14), (1.0, 2.0, 4, 2)):
        ref = o3d.geometry.TriangleMesh.create_cylinder(radius, height, resolution=res, split=split)
        v, f = cylinder_mesh(radius, height, res, split)
        assert np.array_equal(np.asarray(ref.vertices), v) and np.array_equal(
            np.asarray(ref.triangles), f
        )


def test_scene_mesh_normals_are_open3ds_and_the_ply_reads_back(clean):
    scene = build_scene(0)
    verts, tris, normals, colours = scene_mesh(scene)
    for k in (0, 6, 7):  # a wall, the sofa (boxes), a cushion (sphere)
        obj = scene.objects[k]
        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(obj.vertices), o3d.utility.Vector3iVector(obj.triangles)
        )
        m.compute_vertex_normals()
        lo = sum(len(o.vertices) for o in scene.objects[:k])
        np.testing.assert_allclose(
            normals[lo : lo + len(obj.vertices)], np.asarray(m.vertex_normals), rtol=0, atol=1e-12
        )
    back = o3d.io.read_triangle_mesh(str(clean[0].mesh_path))
    np.testing.assert_array_equal(np.asarray(back.vertices), verts)
    np.testing.assert_array_equal(np.asarray(back.triangles), tris)
    np.testing.assert_allclose(np.asarray(back.vertex_normals), normals, atol=1e-12)
    np.testing.assert_allclose(np.asarray(back.vertex_colors), colours, atol=0.5 / 255 + 1e-9)
    import trimesh

    tm = trimesh.load(clean[0].mesh_path, process=False)
    assert len(tm.faces) == len(tris) and tm.visual.vertex_colors.shape[0] == len(verts)


def test_coarse_mesh_keeps_the_surface():
    scene = build_scene(0)
    for obj in scene.objects[:6] + scene.objects[6:8]:  # room faces, sofa, cushion
        coarse = coarse_mesh(obj.vertices, obj.triangles)
        fine = obj.vertices[obj.triangles]

        def area(t):
            return np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum()

        assert area(coarse) == pytest.approx(area(fine), rel=1e-9)
        if obj.name.startswith("wall") or obj.name in ("floor", "ceiling"):
            assert len(coarse) == 2
        # the same orientation: the summed (area-weighted) normal is unchanged
        normal = lambda t: np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]).sum(0)  # noqa: E731
        np.testing.assert_allclose(normal(coarse), normal(fine), atol=1e-9)


def test_torch_caster_agrees_with_open3d():
    scene = build_scene(0)
    ref, got = Open3dCaster(scene), TorchCaster(scene)
    poses = synth.camera_poses(0, np.arange(30) / 30.0, ref)
    np.testing.assert_array_equal(synth.camera_poses(0, np.arange(30) / 30.0, got), poses)
    pts = np.random.default_rng(0).uniform([-2.4, -1.9, 0.1], [2.4, 1.9, 2.6], (200, 3))
    np.testing.assert_allclose(got.distance(pts), ref.distance(pts), atol=1e-6)  # open3d: float32
    rays = synth.pixel_rays(synth.intrinsics_for(64, 48))
    for pose in poses[::10]:
        d_ref, rgb_ref, cos_ref = synth.render(scene, ref, pose, rays)
        d_got, rgb_got, cos_got = synth.render(scene, got, pose, rays)
        png_ref, png_got = synth.depth_to_png(d_ref), synth.depth_to_png(d_got)
        diff = np.abs(png_ref.astype(int) - png_got.astype(int))
        assert (png_ref > 0).mean() > 0.99 and diff.max() <= 1 and (diff > 0).mean() < 0.01
        same = diff == 0
        np.testing.assert_allclose(d_got[same], d_ref[same], atol=2e-6)
        np.testing.assert_allclose(rgb_got[same], rgb_ref[same], atol=2e-4)
        np.testing.assert_allclose(cos_got[same], cos_ref[same], atol=1e-4)
    rng = np.random.default_rng(1)  # rays from anywhere in the room, in any direction
    o = rng.uniform([-2.4, -1.9, 0.05], [2.4, 1.9, 2.65], (2000, 3))
    d = rng.normal(size=(2000, 3))
    t_ref, id_ref, n_ref = ref.cast(o, d)
    t_got, id_got, n_got = got.cast(o, d)
    assert np.isfinite(t_got).all() and (id_got >= 0).all()  # a closed room: every ray hits
    agree = id_got == id_ref
    assert agree.mean() > 0.995
    np.testing.assert_allclose(t_got[agree], t_ref[agree], rtol=1e-5, atol=1e-5)
    # normals to open3d's float32; a ray exactly on an edge may pick the other face's normal
    assert (np.abs(n_got - n_ref).max(axis=1)[agree] < 1e-4).mean() > 0.998
    t, gid, _ = got.cast(np.array([[0, 0, 10.0]]), np.array([[0, 0, 1.0]]))  # outside, away
    assert np.isinf(t[0]) and gid[0] == -1


def test_generate_with_the_torch_caster(clean, tmp_path):
    res = generate(tmp_path / "torch", SynthOptions(**TINY), raycaster="torch")
    assert json.loads((res.root / "synth.json").read_text())["raycaster"] == "torch"
    assert json.loads((clean[0].root / "synth.json").read_text())["raycaster"] == "open3d"
    assert (res.root / "groundtruth.txt").read_text() == (
        clean[0].root / "groundtruth.txt"
    ).read_text()
    assert (res.root / "mesh.ply").read_bytes() == (clean[0].root / "mesh.ply").read_bytes()
    for i in range(TINY["frames"]):
        diff = np.abs(_depth(res.root, i).astype(int) - _depth(clean[0].root, i).astype(int))
        assert diff.max() <= 1 and (diff > 0).mean() < 0.01
