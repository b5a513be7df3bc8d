"""How well a frame's surfaces constrain the translation (spslam/constraint.py), and the
tracker's damping of its steps along the weak directions."""

import pytest
import torch

from spslam.constraint import normal_scatter, smallest_share, step_filter, step_filters
from spslam.geometry import pose7_to_matrix
from spslam.tracking import _step, track_frame
from tests.unit.test_refine import _setup, slam_pass, stored_frame

K = torch.tensor([[60.0, 0.0, 39.5], [0.0, 60.0, 29.5], [0.0, 0.0, 1.0]])
W, H = 80, 60


def planes_depth(planes: list[tuple[list[float], float]]) -> torch.Tensor:
    """(H, W) z-depth of the nearest of the planes n . X = d (camera frame) in front of the
    camera."""
    u, v = torch.meshgrid(torch.arange(W, dtype=torch.float64),
                          torch.arange(H, dtype=torch.float64), indexing="xy")
    rays = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)], -1)
    z = torch.full((H, W), float("inf"), dtype=torch.float64)
    for n, d in planes:
        denom = rays @ torch.tensor(n, dtype=torch.float64)
        zi = torch.where(denom.abs() > 1e-9, d / denom, torch.full_like(denom, float("inf")))
        z = torch.where((zi > 0) & (zi < z), zi, z)
    return torch.where(torch.isfinite(z), z, torch.zeros_like(z)).float()


def test_one_plane_leaves_two_directions_two_walls_one_a_corner_none():
    wall = ([0.0, 0.0, -1.0], -2.0)  # z = 2, facing the camera
    S = normal_scatter(planes_depth([wall]), K, 0.1, 10.0, radius_px=1, stride=2)
    lam = torch.linalg.eigvalsh(S)
    assert S.trace() == pytest.approx(1.0)
    assert lam[1] < 1e-6 and lam[2] == pytest.approx(1.0, abs=1e-6)
    # two walls meeting in a vertical edge: the y direction (along the edge) is free
    left, right = ([0.6, 0.0, -0.8], -1.6), ([-0.6, 0.0, -0.8], -1.6)
    S2 = normal_scatter(planes_depth([left, right]), K, 0.1, 10.0, radius_px=1, stride=2)
    lam2, E2 = torch.linalg.eigh(S2)
    assert smallest_share(S2) < 1e-3 and lam2[1] > 0.2
    assert abs(float(E2[1, 0])) == pytest.approx(1.0, abs=1e-3)  # the weak direction is y
    floor = ([0.0, -1.0, -0.3], -0.9)  # the corner of two walls and a floor
    S3 = normal_scatter(planes_depth([left, right, floor]), K, 0.1, 10.0, radius_px=1, stride=2)
    assert smallest_share(S3) > 0.05
    # the default grid scales with the image: an 80-pixel-wide frame is measured at stride 1,
    # with enough normals for the same answers
    corner = planes_depth([left, right, floor])
    assert smallest_share(normal_scatter(corner, K, 0.1, 10.0)) > 0.05
    assert smallest_share(normal_scatter(planes_depth([left, right]), K, 0.1, 10.0)) < 1e-3
    assert normal_scatter(torch.zeros(H, W), K, 0.1, 10.0) is None
    assert smallest_share(None) != smallest_share(None)  # NaN without depth


def test_step_filter_damps_the_weak_direction_in_the_world_frame():
    S = torch.diag(torch.tensor([0.5, 0.0025, 0.4975], dtype=torch.float64))  # camera y weak
    assert step_filter(S, torch.eye(3), 0.0) is None
    assert step_filter(S, torch.eye(3), 0.002) is None  # every eigenvalue above the threshold
    c, s = 0.6, 0.8  # camera rotated about world z: camera y is world (-s, c, 0)
    R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    M = step_filter(S, R, 0.01)
    weak = R[:, 1]
    assert torch.allclose(M @ weak, 0.25 * weak, atol=1e-12)  # 0.0025 / 0.01
    for strong in (R[:, 0], R[:, 2]):
        assert torch.allclose(M @ strong, strong, atol=1e-12)
    assert torch.allclose(M, M.T)
    # F frames at once: each as alone; a frame without a scatter (NaN) is not damped
    strong = torch.eye(3, dtype=torch.float64) / 3
    nan = torch.full((3, 3), float("nan"), dtype=torch.float64)
    Ms = step_filters(torch.stack([S, strong, nan]), torch.stack([R, R, R]), 0.01)
    assert torch.allclose(Ms[0], M, atol=1e-12)
    assert torch.allclose(Ms[1], torch.eye(3, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(Ms[2], torch.eye(3, dtype=torch.float64), atol=1e-12)
    assert step_filters(torch.stack([strong, nan]), torch.stack([R, R]), 0.01) is None


@pytest.fixture(scope="module")
def slammed(tmp_path_factory):
    return slam_pass(tmp_path_factory)


@pytest.mark.parametrize("fused", [True, False])
def test_tracking_with_damping_keeps_the_start_along_a_zeroed_direction(slammed, fused):
    cfg, K6, slam = _setup(slammed, [f"render.fused={str(fused).lower()}"])
    colour, depth = stored_frame(slam, slam.num_frames - 1)
    init = slam.poses[slam.num_frames - 1].clone()
    init[:3] += torch.tensor([0.01, -0.01, 0.005])  # off its place, so tracking moves it
    damp = torch.diag(torch.tensor([1.0, 0.0, 1.0]))  # world y held

    def track(damp=None):
        return track_frame(slam.field, colour, depth, K6, init, cfg,
                           torch.Generator().manual_seed(3), iters=6, damp=damp)

    free, held = track(), track(damp)
    # every candidate pose of the damped run, so the one kept, has the start's y exactly
    assert float(held.pose[1]) == float(init[1])
    assert held.losses[0] == free.losses[0] and held.losses[1:] != free.losses[1:]
    assert track(None).losses == free.losses  # no filter: the plain tracker
    assert torch.isfinite(pose7_to_matrix(held.pose)).all()


def test_damped_step_moves_only_the_filtered_part_of_the_optimiser_step():
    trans = torch.zeros(3, requires_grad=True)
    target = torch.tensor([0.3, -0.2, 0.1])
    opt = torch.optim.Adam([trans], lr=0.05)
    damp = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.5]])
    for _ in range(40):
        opt.zero_grad()
        ((trans - target) ** 2).sum().backward()
        _step(opt, trans, damp)
    trans = trans.detach()
    assert float(trans[1]) == 0.0  # held
    assert float(trans[0]) == pytest.approx(0.3, abs=0.05)  # moves as Adam moves it
    assert 0.0 < float(trans[2]) < 0.1 + 0.01  # half of each step: slower, same way


def test_mapping_with_damping_keeps_each_frames_start_along_its_zeroed_direction(slammed):
    from spslam.mapping import JointOptimisation

    cfg, K6, slam = _setup(slammed)
    ids = torch.arange(slam.num_frames)
    damp = torch.eye(3).repeat(len(ids), 1, 1)
    damp[2] = torch.diag(torch.tensor([0.0, 1.0, 1.0]))  # frame 2: world x held

    def run(d):
        joint = JointOptimisation(slam.field, slam.poses.clone(), ids, slam.pixeldb, K6, cfg,
                                  cfg.mapping.pixels, cfg.mapping.lr, damp=d)
        gen = torch.Generator().manual_seed(4)
        for _ in range(3):
            joint.iteration(gen)
        return joint.pose_param.detach()  # rows of frames 1..N-1 (frame 0 is fixed)

    start = slam.poses[1:].detach()
    free, held = run(None), run(damp)
    assert float(held[1, 0]) == float(start[1, 0])  # frame 2's x did not move
    assert float(free[1, 0]) != float(start[1, 0])
    assert not torch.equal(held[1, 1:3], start[1, 1:3])  # its other axes did
    assert not torch.equal(held[2:, :3], start[2:, :3])  # and the other frames


def test_mapping_step_scale_shrinks_each_frames_pose_step(slammed):
    from spslam.mapping import JointOptimisation

    cfg, K6, slam = _setup(slammed, ["mapping.pose_settle=2"])
    ids = torch.arange(slam.num_frames)
    n = len(ids)
    scale = torch.ones(n)
    scale[2], scale[3] = 0.0, 0.5  # frame 2 held, frame 3 half steps

    def run(s):
        joint = JointOptimisation(slam.field, slam.poses.clone(), ids, slam.pixeldb, K6, cfg,
                                  cfg.mapping.pixels, cfg.mapping.lr, step_scale=s)
        joint.iteration(torch.Generator().manual_seed(4))  # one step: Adam's first, same rays
        return joint.pose_param.detach()  # rows of frames 1..N-1 (frame 0 is fixed)

    start = slam.poses[1:].detach()
    free, scaled = run(None), run(scale)
    assert torch.equal(scaled[1], start[1])  # frame 2 did not move
    assert not torch.equal(free[1], start[1])
    assert torch.allclose(scaled[2] - start[2], 0.5 * (free[2] - start[2]), atol=1e-7)
    assert torch.allclose(scaled[3:], free[3:], atol=1e-7)
    # mapping.pose_settle's factors: min(1, settle / age)
    got = slam._map_step_scale(10, torch.tensor([0, 4, 8, 9]))
    assert torch.allclose(got, torch.tensor([0.2, 1 / 3, 1.0, 1.0]))
    assert with_settle_off(slam)._map_step_scale(10, torch.tensor([0, 4])) is None


def with_settle_off(slam):
    """The same SLAM object read with ``mapping.pose_settle`` off."""
    from dataclasses import replace

    slam.cfg = replace(slam.cfg, mapping=replace(slam.cfg.mapping, pose_settle=0))
    return slam
