"""The sync-free query paths (spslam.gather.SYNC_FREE: dense geometry and colour queries, used on
CUDA tensors) against the compact ones (the CPU's reference), on the CPU: the same losses and
gradients to float rounding, and invalid or non-finite points spread no NaN."""

import pytest
import torch

import spslam.gather as gather
from spslam.mapping import JointOptimisation
from spslam.selection import select_frames
from spslam.tracking import frame_loss, track_frame
from tests.unit.test_refine import _setup, slam_pass, stored_frame


@pytest.fixture(scope="module")
def slammed(tmp_path_factory):
    return slam_pass(tmp_path_factory)


@pytest.fixture
def dense(monkeypatch):
    def set_to(value):
        monkeypatch.setattr(gather, "SYNC_FREE", value)
    return set_to


def test_sync_free_is_for_cuda_tensors_unless_forced(dense):
    cpu = torch.zeros(1)
    assert gather.sync_free(cpu) is False
    dense(True)
    assert gather.sync_free(cpu) is True


def _mapping_iteration(slammed, seed=0):
    cfg, K, slam = _setup(slammed, ["slam.ray_groups=1"])
    n = slam.num_frames
    ids = select_frames(n - 1, slam.covisibility(n - 1).cpu(), cfg.mapping, slam.gen)
    joint = JointOptimisation(slam.field, slam.poses, ids, slam.pixeldb, K, cfg,
                              cfg.mapping.pixels, cfg.mapping.lr)
    loss = joint.iteration(torch.Generator().manual_seed(seed))
    grads = [p.grad.clone() for g in joint.optimizer.param_groups for p in g["params"]]
    return loss, grads


def test_mapping_loss_and_gradients_match(slammed, dense):
    dense(False)
    l0, g0 = _mapping_iteration(slammed)
    dense(True)
    l1, g1 = _mapping_iteration(slammed)
    assert torch.isclose(l0, l1, rtol=1e-5, atol=0)
    assert len(g0) == len(g1)
    for a, b in zip(g0, g1, strict=True):
        assert torch.isfinite(b).all()
        assert torch.allclose(a, b, rtol=1e-3, atol=1e-6)
    assert any(a.abs().sum() > 0 for a in g1)


def test_tracking_matches(slammed, dense):
    cfg, K, slam = _setup(slammed)
    colour, depth = stored_frame(slam, slam.num_frames - 1)
    uv = slam.pixeldb.frame_pixels(slam.num_frames - 1)[0]
    init = slam.poses[slam.num_frames - 1].clone()
    out = {}
    for flag in (False, True):
        dense(flag)
        out[flag] = track_frame(slam.field, colour, depth, K, init, cfg,
                                torch.Generator().manual_seed(3), iters=4)
    assert len(out[True].losses) == 4
    assert out[True].losses == pytest.approx(out[False].losses, rel=1e-5)
    assert torch.allclose(out[True].pose, out[False].pose, atol=1e-6)
    # the pose gradient through the dense path is finite and equal
    grads = {}
    for flag in (False, True):
        dense(flag)
        pose = init.clone().requires_grad_(True)
        frame_loss(slam.field, uv[:64], pose, K, colour, depth, cfg,
                   torch.Generator().manual_seed(4)).backward()
        grads[flag] = pose.grad
    assert torch.isfinite(grads[True]).all()
    assert torch.allclose(grads[True], grads[False], rtol=1e-4, atol=1e-7)


def test_dense_geometry_of_invalid_and_non_finite_points(slammed, dense):
    _, _, slam = _setup(slammed)
    field = slam.field
    points = torch.tensor([[0.0, 0.0, 1.0], [50.0, 50.0, 50.0], [float("nan"), 0.0, 1.0],
                           [float("inf"), 0.0, 0.0]])
    res = {}
    for flag in (False, True):
        dense(flag)
        pts = points.clone().requires_grad_(True)
        t, valid = field.geometry(pts)
        t.sum().backward()
        res[flag] = (t.detach(), valid, pts.grad)
    assert torch.equal(res[True][1], res[False][1])
    assert not res[True][1][1:].any()  # far, nan, inf: invalid
    assert torch.allclose(res[True][0], res[False][0], atol=1e-6)
    assert (res[True][0][~res[True][1]] == 1).all()
    assert torch.isfinite(res[True][2]).all()
    assert (res[True][2][~res[True][1]] == 0).all()
