"""Reconstruction metrics: sampling, accuracy / completion / F1, culling (spslam.recon_metrics)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from spslam.recon_metrics import (
    cull_to_cameras,
    point_metrics,
    reconstruction_metrics,
    sample_surface,
    visible_faces,
)

K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])
W, H = 64, 48


def plane(x0=-0.5, x1=0.5, y0=-0.5, y1=0.5, z=0.0, cells=10) -> trimesh.Trimesh:
    """A grid of triangles in the plane ``z`` (normal +z), metres."""
    xs, ys = np.linspace(x0, x1, cells + 1), np.linspace(y0, y1, cells + 1)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    v = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], 1)
    i, j = np.meshgrid(np.arange(cells), np.arange(cells), indexing="ij")
    a = (i * (cells + 1) + j).ravel()
    b, c, d = a + cells + 1, a + 1, a + cells + 2
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([c, b, d], 1)])
    return trimesh.Trimesh(vertices=v, faces=f, process=False)


def camera(rot_y_deg: float = 0.0) -> np.ndarray:
    """A camera-to-world pose at the origin, turned about the world y axis (0: looking at +z)."""
    a = np.radians(rot_y_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    return T


# --- sampling ---------------------------------------------------------------------------------


def test_sampling_is_deterministic_and_on_the_surface():
    m = plane()
    a, b = sample_surface(m, 5000, seed=7), sample_surface(m, 5000, seed=7)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, sample_surface(m, 5000, seed=8))
    np.testing.assert_array_equal(a, sample_surface(m, 5000, np.random.default_rng(7)))
    assert a.shape == (5000, 3) and np.all(a[:, 2] == 0.0)
    assert np.all(np.abs(a[:, :2]) <= 0.5)


def test_sampling_is_area_uniform():
    # two triangles, areas 1 and 3 (z = 0 and z = 1): a quarter of the points on the first
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 1], [3, 0, 1], [0, 2, 1]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    p = sample_surface((v, f), 40_000, seed=0)
    assert np.mean(p[:, 2] == 0.0) == pytest.approx(0.25, abs=0.01)
    # uniform inside a triangle: the mean is the centroid
    np.testing.assert_allclose(p[p[:, 2] == 1.0].mean(0), [1.0, 2 / 3, 1.0], atol=0.02)


def test_sampling_errors():
    with pytest.raises(ValueError, match="area"):
        sample_surface((np.zeros((3, 3)), np.array([[0, 1, 2]])), 10)
    with pytest.raises(ValueError, match="positive integer"):
        sample_surface(plane(), 0)
    with pytest.raises(ValueError, match="faces"):
        sample_surface((np.zeros((3, 3)), np.array([[0, 1, 3]])), 10)
    with pytest.raises(ValueError, match="shape"):
        sample_surface((np.zeros((3, 2)), np.array([[0, 1, 2]])), 10)
    with pytest.raises(ValueError, match="not a mesh"):
        sample_surface("mesh.ply", 10)


# --- accuracy / completion / F1 ---------------------------------------------------------------


def test_mesh_against_itself_paper_protocol():
    r = reconstruction_metrics(plane(), plane(), n=100_000, threshold=0.05, seed=0)
    assert r.f1_pct == 100.0 and r.precision_pct == 100.0 and r.recall_pct == 100.0
    assert r.accuracy_cm < 0.3 and r.completion_cm < 0.3  # the sampling floor: ~3 mm spacing
    assert r.chamfer_l1_cm == pytest.approx((r.accuracy_cm + r.completion_cm) / 2)
    d = json.loads(json.dumps(r.to_dict()))
    assert d["protocol"]["samples_per_mesh"] == 100_000 and d["protocol"]["threshold_m"] == 0.05
    assert d["protocol"]["seed"] == 0


def test_identical_points_give_zero_distances():
    p = np.random.default_rng(0).normal(size=(500, 3))
    r = point_metrics(p, p)
    assert r.accuracy_cm == 0.0 and r.completion_cm == 0.0 and r.f1_pct == 100.0


def test_shift_of_ten_cm_along_the_normal():
    r = reconstruction_metrics(plane(z=0.10), plane(), n=20_000)
    assert r.accuracy_cm == pytest.approx(10.0, abs=0.1)
    assert r.completion_cm == pytest.approx(10.0, abs=0.1)
    assert r.accuracy_ratio_pct == 0.0 and r.completion_ratio_pct == 0.0 and r.f1_pct == 0.0


def test_half_removed_prediction():
    gt = plane(-1, 1, -1, 1, cells=20)
    half = plane(-1, 0, -1, 1, cells=10)
    r = reconstruction_metrics(half, gt, n=100_000, threshold=0.05)
    assert r.accuracy_ratio_pct == 100.0 and r.precision_pct == 100.0
    # ground truth within 5 cm of the kept half: (1 + 0.05) / 2 of its area
    assert r.completion_ratio_pct == pytest.approx(52.5, abs=1.0)
    assert r.recall_pct == r.completion_ratio_pct
    assert r.f1_pct == pytest.approx(2 * 100 * r.recall_pct / (100 + r.recall_pct))
    assert r.accuracy_cm < 0.5  # the sampling floor at ~6 mm spacing
    # half the ground truth is matched, the other half is on average 50 cm from the cut
    assert r.completion_cm == pytest.approx(25.0, abs=1.0)


def test_reconstruction_metrics_is_deterministic():
    a = reconstruction_metrics(plane(z=0.02), plane(), n=5000, seed=3)
    b = reconstruction_metrics(plane(z=0.02), plane(), n=5000, seed=3)
    assert a == b


def test_point_metrics_errors():
    p = np.zeros((4, 3))
    with pytest.raises(ValueError, match="shape"):
        point_metrics(np.zeros((0, 3)), p)
    with pytest.raises(ValueError, match="shape"):
        point_metrics(p, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="threshold"):
        point_metrics(p, p, threshold=0.0)
    with pytest.raises(ValueError, match="NaN"):
        point_metrics(np.full((4, 3), np.nan), p)


# --- culling ----------------------------------------------------------------------------------


def scene():
    """A wall the camera sees (z = 2), one behind it (z = -2), one off to the side (x = 10)."""
    seen = plane(-0.5, 0.5, -0.5, 0.5, z=2.0, cells=4)
    behind = plane(-0.5, 0.5, -0.5, 0.5, z=-2.0, cells=4)
    side = plane(9.5, 10.5, -0.5, 0.5, z=2.0, cells=4)
    return trimesh.util.concatenate([seen, behind, side]), len(seen.faces)


def test_cull_keeps_what_the_camera_sees():
    mesh, n_seen = scene()
    out = cull_to_cameras(mesh, camera()[None], K, W, H)
    assert len(out.faces) == n_seen
    assert np.allclose(out.vertices[:, 2], 2.0)  # unused vertices are dropped too
    assert len(out.vertices) == 25


def test_cull_turned_camera_and_frame_stride():
    mesh, n_seen = scene()
    poses = np.stack([camera(0.0), camera(180.0)])
    assert visible_faces(mesh, poses, K, W, H).sum() == 2 * n_seen
    assert visible_faces(mesh, poses, K, W, H, frame_stride=2).sum() == n_seen


def test_cull_occlusion_with_depth_maps():
    front = plane(-0.5, 0.5, -0.5, 0.5, z=2.0, cells=4)
    hidden = plane(-0.3, 0.3, -0.3, 0.3, z=3.0, cells=4)
    mesh = trimesh.util.concatenate([front, hidden])
    n = len(front.faces)
    pose = camera()[None]
    assert visible_faces(mesh, pose, K, W, H).sum() == 2 * n
    depth = np.full((1, H, W), 2.0)
    mask = visible_faces(mesh, pose, K, W, H, depth_maps=depth, depth_tolerance=0.03)
    assert mask[:n].all() and not mask[n:].any()
    # the same with depth streamed by a callable, and a larger tolerance lets the back wall in
    assert visible_faces(mesh, pose, K, W, H, depth_maps=lambda i: depth[i]).sum() == n
    assert visible_faces(mesh, pose, K, W, H, depth_maps=depth, depth_tolerance=1.5).all()
    # no valid depth (0) means not observed
    assert not visible_faces(mesh, pose, K, W, H, depth_maps=np.zeros((1, H, W))).any()


def test_cull_centroid_rule_against_all_vertices_rule():
    # one triangle straddling the image's right edge: centroid inside, one vertex outside
    v = np.array([[0.0, 0.0, 2.0], [0.2, 0.1, 2.0], [1.4, 0.0, 2.0]])
    tri = (v, np.array([[0, 1, 2]]))
    pose = camera()[None]
    assert visible_faces(tri, pose, K, W, H, rule="centroid").tolist() == [True]
    assert visible_faces(tri, pose, K, W, H, rule="all_vertices").tolist() == [False]
    out = cull_to_cameras(tri, pose, K, W, H, rule="all_vertices")
    assert len(out.faces) == 0 and len(out.vertices) == 0


def test_cull_errors():
    mesh, _ = scene()
    pose = camera()[None]
    with pytest.raises(ValueError, match="poses"):
        cull_to_cameras(mesh, camera(), K, W, H)
    with pytest.raises(ValueError, match="K"):
        cull_to_cameras(mesh, pose, K[:2], W, H)
    with pytest.raises(ValueError, match="depth map"):
        cull_to_cameras(mesh, pose, K, W, H, depth_maps=np.ones((1, W, H)))
    with pytest.raises(ValueError, match="rule"):
        cull_to_cameras(mesh, pose, K, W, H, rule="any")
    with pytest.raises(ValueError, match="frame_stride"):
        cull_to_cameras(mesh, pose, K, W, H, frame_stride=0)


# --- purity -----------------------------------------------------------------------------------


def test_recon_metrics_never_mutate_inputs():
    mesh, _ = scene()
    v0, f0 = mesh.vertices.copy(), mesh.faces.copy()
    poses = np.stack([camera(0.0), camera(180.0)])
    depth = np.full((2, H, W), 2.0)
    args = [poses.copy(), K.copy(), depth.copy()]
    cull_to_cameras(mesh, args[0], args[1], W, H, depth_maps=args[2])
    reconstruction_metrics(mesh, plane(z=2.0), n=2000)
    np.testing.assert_array_equal(mesh.vertices, v0)
    np.testing.assert_array_equal(mesh.faces, f0)
    for a, b in zip(args, [poses, K, depth], strict=True):
        np.testing.assert_array_equal(a, b)
    p = np.random.default_rng(0).normal(size=(100, 3))
    p.setflags(write=False)
    point_metrics(p, p + 0.01)
