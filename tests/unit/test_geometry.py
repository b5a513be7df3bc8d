import math

import pytest
import torch
from torch.autograd import gradcheck

from spslam.geometry import (
    backproject,
    depth_to_camera_points,
    matrix_to_pose7,
    normals_from_depth,
    pixel_rays,
    points_with_normals,
    pose7_to_matrix,
    pose_to_rt,
    quat_to_rotmat,
)

K = torch.tensor([[100.0, 0.0, 15.5], [0.0, 110.0, 11.5], [0.0, 0.0, 1.0]])
IDENTITY7 = torch.tensor([0.0, 0, 0, 0, 0, 0, 1])


def random_pose7(n: int, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=dtype)
    t = torch.randn(n, 3, generator=g, dtype=dtype)
    return torch.cat([t, q / q.norm(dim=-1, keepdim=True)], dim=-1)


# ------------------------------------------------------------------ poses
def test_identity_pose():
    assert torch.equal(pose7_to_matrix(IDENTITY7), torch.eye(4))
    assert torch.allclose(matrix_to_pose7(torch.eye(4)), IDENTITY7)


def test_known_rotation_90_about_z():
    s = math.sqrt(0.5)
    T = pose7_to_matrix(torch.tensor([1.0, 2.0, 3.0, 0.0, 0.0, s, s]))
    R = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert torch.allclose(T[:3, :3], R, atol=1e-6)
    assert torch.equal(T[:3, 3], torch.tensor([1.0, 2.0, 3.0]))
    assert torch.equal(T[3], torch.tensor([0.0, 0, 0, 1]))


def test_quaternion_renormalised():
    q = torch.tensor([0.1, -0.2, 0.3, 0.9], dtype=torch.float64)
    assert torch.allclose(quat_to_rotmat(3.7 * q), quat_to_rotmat(q))
    R = quat_to_rotmat(q)
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64))
    assert torch.allclose(torch.linalg.det(R), torch.tensor(1.0, dtype=torch.float64))


def test_matrix_round_trip_batch_qw_nonnegative():
    p = random_pose7(64)
    # hard cases: rotations by ~180 degrees (qw ~ 0) about each axis, and qw < 0 inputs
    p[:3, 3:] = torch.eye(4, dtype=torch.float64)[:3]
    p[3, 3:] = torch.tensor([0.0, 0.0, 1e-9, -1.0])
    T = pose7_to_matrix(p)
    back = matrix_to_pose7(T)
    assert (back[:, 6] >= 0).all()
    assert torch.allclose(back[:, 3:].norm(dim=-1), torch.ones(64, dtype=torch.float64))
    assert torch.allclose(pose7_to_matrix(back), T, atol=1e-10)
    same = torch.where(p[:, 6:] < 0, -p[:, 3:], p[:, 3:])
    assert torch.allclose(back[:, 3:], same, atol=1e-7)


def test_pose_shape_errors():
    with pytest.raises(ValueError):
        pose7_to_matrix(torch.zeros(6))
    with pytest.raises(ValueError):
        matrix_to_pose7(torch.zeros(3, 3))
    with pytest.raises(ValueError):
        pose_to_rt(torch.zeros(5))


def test_gradcheck_pose7_at_identity():
    p = IDENTITY7.double().requires_grad_(True)
    assert gradcheck(pose7_to_matrix, (p,))


def test_gradcheck_matrix_to_pose7():
    T = pose7_to_matrix(random_pose7(2, seed=3)).requires_grad_(True)
    assert gradcheck(matrix_to_pose7, (T,))


# ------------------------------------------------------------------ back-projection
def test_backproject_known_values():
    depth = torch.zeros(24, 32)
    depth[11, 15] = 2.0  # almost the principal point (cx = 15.5, cy = 11.5)
    depth[0, 31] = 1.0
    T = torch.eye(4)
    T[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    pts, uv = backproject(depth, K, T)
    assert uv.tolist() == [[31, 0], [15, 11]]  # row-major order
    exp0 = torch.tensor([(31 - 15.5) / 100.0, (0 - 11.5) / 110.0, 1.0]) + T[:3, 3]
    exp1 = torch.tensor([(15 - 15.5) / 100.0 * 2, (11 - 11.5) / 110.0 * 2, 2.0]) + T[:3, 3]
    assert torch.allclose(pts, torch.stack([exp0, exp1]), atol=1e-6)


def test_backproject_pose7_equals_matrix_and_invalid_depths():
    g = torch.Generator().manual_seed(0)
    depth = torch.rand(24, 32, generator=g) + 0.5
    depth[0, 0], depth[1, 1], depth[2, 2], depth[3, 3] = 0.0, float("nan"), float("inf"), -1.0
    p = random_pose7(1, seed=1, dtype=torch.float32)[0]
    a, uv_a = backproject(depth, K, p)
    b, uv_b = backproject(depth, K, pose7_to_matrix(p))
    assert a.shape == (24 * 32 - 4, 3) and torch.equal(uv_a, uv_b)
    assert torch.allclose(a, b, atol=1e-5)
    c, _ = backproject(depth, K, p, min_depth=1.0, max_depth=1.2)
    assert c.shape[0] == int(((depth > 1.0) & (depth <= 1.2)).sum())


def test_backproject_empty_frame_and_errors():
    pts, uv = backproject(torch.zeros(4, 5), K, torch.eye(4))
    assert pts.shape == (0, 3) and uv.shape == (0, 2)
    with pytest.raises(ValueError):
        backproject(torch.zeros(4, 5, 1), K, torch.eye(4))
    with pytest.raises(ValueError):
        backproject(torch.zeros(4, 5), K[:2], torch.eye(4))


# ------------------------------------------------------------------ rays
def test_pixel_rays_reproject_to_pixel_and_depth():
    p = random_pose7(1, seed=2, dtype=torch.float32)[0]
    uv = torch.tensor([[0.0, 0.0], [15.5, 11.5], [31.0, 23.0], [3.25, 7.75]])
    o, d = pixel_rays(uv, K, p)
    z = torch.tensor([0.5, 1.0, 2.0, 3.0])
    world = o + z[:, None] * d
    R, t = pose_to_rt(p)
    cam = (world - t) @ R  # world -> camera
    assert torch.allclose(cam[:, 2], z, atol=1e-5)
    proj = (cam / cam[:, 2:]) @ K.T
    assert torch.allclose(proj[:, :2], uv, atol=1e-4)


def test_pixel_rays_identity_known_and_per_ray_poses():
    o, d = pixel_rays(torch.tensor([[15.5, 11.5], [115.5, 11.5]]), K, torch.eye(4))
    assert torch.equal(o, torch.zeros(2, 3))
    assert torch.allclose(d, torch.tensor([[0.0, 0, 1], [1.0, 0, 1]]))  # not normalised
    uv = torch.rand(5, 2) * 30
    poses = random_pose7(5, seed=4, dtype=torch.float32)
    o1, d1 = pixel_rays(uv, K, poses)
    o2, d2 = pixel_rays(uv, K, pose7_to_matrix(poses))
    for i in range(5):
        oi, di = pixel_rays(uv[i:i + 1], K, poses[i])
        assert torch.allclose(o1[i], oi[0]) and torch.allclose(d1[i], di[0], atol=1e-6)
    assert torch.allclose(o1, o2) and torch.allclose(d1, d2, atol=1e-6)


def test_pixel_rays_errors():
    with pytest.raises(ValueError):
        pixel_rays(torch.zeros(4, 3), K, torch.eye(4))
    with pytest.raises(ValueError):
        pixel_rays(torch.zeros(4, 2), K, torch.zeros(3, 7))
    with pytest.raises(ValueError):
        pixel_rays(torch.zeros(4, 2), K, torch.zeros(4, 4, 3))


def test_gradcheck_rays_through_pose_at_identity():
    uv = torch.tensor([[1.0, 2.0], [20.0, 5.0], [7.0, 19.0]], dtype=torch.float64)
    Kd = K.double()
    z = torch.tensor([1.0, 2.0, 0.5], dtype=torch.float64)

    def points(p):
        o, d = pixel_rays(uv, Kd, p)
        return o + z[:, None] * d

    assert gradcheck(points, (IDENTITY7.double().requires_grad_(True),))
    # unnormalised quaternion too (an optimiser step leaves the unit sphere)
    p = torch.tensor([0.1, 0.2, 0.3, 0.1, 0.0, -0.1, 1.2], dtype=torch.float64)
    assert gradcheck(points, (p.requires_grad_(True),))


# ------------------------------------------------------------------ normals
def test_normals_plane_known_values():
    v, u = torch.meshgrid(torch.arange(24.0), torch.arange(32.0), indexing="ij")
    pts, valid = depth_to_camera_points(torch.full((24, 32), 2.0), K)
    n = normals_from_depth(pts)
    inner = n[1:-1, 1:-1]
    assert torch.allclose(inner, torch.tensor([0.0, 0.0, -1.0]).expand_as(inner), atol=1e-6)
    assert (n[0] == 0).all() and (n[:, -1] == 0).all()
    # tilted plane z = 2 + 0.5 x (camera frame): normal ~ (0.5, 0, -1) normalised, towards camera
    x = (u - K[0, 2]) / K[0, 0]
    depth = 2.0 / (1 - 0.5 * x)
    pts, _ = depth_to_camera_points(depth, K)
    n = normals_from_depth(pts, radius=2)[2:-2, 2:-2]
    exp = torch.tensor([0.5, 0.0, -1.0]) / math.sqrt(1.25)
    assert torch.allclose(n, exp.expand_as(n), atol=1e-4)



@pytest.mark.parametrize("stride,radius,shape", [(2, 2, (37, 50)), (3, 1, (30, 31)),
                                                 (2, 3, (8, 9)), (4, 2, (5, 5))])
def test_normals_strided_equal_full_resolution_subsampled(stride, radius, shape):
    g = torch.Generator().manual_seed(stride * 10 + radius)
    depth = 1.0 + torch.rand(shape, generator=g)
    depth[torch.rand(shape, generator=g) < 0.1] = 0.0  # holes
    pts, valid = depth_to_camera_points(depth, K)
    full = normals_from_depth(pts, radius, valid)
    strided = normals_from_depth(pts, radius, valid, stride=stride)
    assert torch.equal(strided, full[::stride, ::stride])
    assert (strided.abs().sum(-1) > 0).any() or min(shape) <= 2 * radius + 1
    with pytest.raises(ValueError):
        normals_from_depth(pts, radius, valid, stride=0)

@pytest.mark.parametrize("stride,radius,centre", [
    (1, 1, None), (2, 2, None), (3, 1, (0.2, -0.1, 3.0)), (2, 3, (0.0, 0.0, 5.0))])
def test_points_with_normals_equal_masked_normal_image(stride, radius, centre):
    g = torch.Generator().manual_seed(stride * 7 + radius)
    depth = 1.0 + torch.rand(37, 50, generator=g)
    depth[torch.rand(37, 50, generator=g) < 0.15] = 0.0
    pts, valid = depth_to_camera_points(depth, K)
    c = None if centre is None else torch.tensor(centre)
    nrm = normals_from_depth(pts, radius, valid, camera_center=c, stride=stride)
    keep = nrm.abs().sum(-1) > 0
    p, n = points_with_normals(pts, radius, valid, camera_center=c, stride=stride)
    assert keep.sum() > 50 and keep.sum() < keep.numel()
    assert torch.equal(p, pts[::stride, ::stride][keep]) and torch.equal(n, nrm[keep])
    p, n = points_with_normals(torch.ones(2, 2, 3), radius)  # smaller than the stencil
    assert p.shape == (0, 3) and n.shape == (0, 3)
    with pytest.raises(ValueError):
        points_with_normals(pts, radius, valid, stride=0)


@pytest.mark.parametrize("stride", [1, 2, 3])
def test_strided_points_equal_full_resolution_subsampled(stride):
    g = torch.Generator().manual_seed(stride)
    depth = 1.0 + torch.rand(37, 50, generator=g)
    depth[torch.rand(37, 50, generator=g) < 0.1] = 0.0
    full, valid = depth_to_camera_points(depth, K, 0.1, 1.9)
    pts, vs = depth_to_camera_points(depth, K, 0.1, 1.9, stride=stride)
    assert torch.equal(pts, full[::stride, ::stride]) and torch.equal(vs, valid[::stride, ::stride])
    with pytest.raises(ValueError):
        depth_to_camera_points(depth, K, stride=0)


def test_normals_invalid_and_empty():
    depth = torch.full((10, 12), 1.5)
    depth[5, 6] = 0.0
    pts, valid = depth_to_camera_points(depth, K)
    n = normals_from_depth(pts, radius=1, valid=valid)
    zero = n.abs().sum(-1) == 0
    for v, u in [(5, 6), (4, 6), (6, 6), (5, 5), (5, 7)]:
        assert zero[v, u]
    assert not zero[2, 2]
    pts, _ = depth_to_camera_points(torch.zeros(10, 12), K)
    assert (normals_from_depth(pts) == 0).all()
    assert (normals_from_depth(torch.ones(2, 2, 3)) == 0).all()  # smaller than the stencil
    with pytest.raises(ValueError):
        normals_from_depth(torch.ones(4, 4, 2))
    with pytest.raises(ValueError):
        normals_from_depth(torch.ones(4, 4, 3), radius=0)


def test_normals_world_frame_with_camera_center():
    pts, valid = depth_to_camera_points(torch.full((8, 8), 1.0), K)
    c = torch.tensor([0.0, 0.0, 5.0])  # pretend the camera is behind the plane
    n = normals_from_depth(pts, valid=valid, camera_center=c)
    assert torch.allclose(n[3, 3], torch.tensor([0.0, 0.0, 1.0]))
