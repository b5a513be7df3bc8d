"""Ray groups: the grouped loss and gradient equal the plain ones to float rounding, are the same
bits run to run (and whatever the thread count), and a field queried first by concurrent groups
gives the same result as one whose index was built before."""

import pytest
import torch

from spslam.mapping import JointOptimisation
from spslam.raygroups import grouped_backward
from spslam.selection import select_frames
from tests.unit.test_refine import _setup, slam_pass


@pytest.fixture(scope="module")
def slammed(tmp_path_factory):
    return slam_pass(tmp_path_factory)


def _iteration(slammed, groups: int, prebuild: bool = True, threads: int | None = None):
    cfg, K, slam = _setup(slammed, [f"slam.ray_groups={groups}"])
    if prebuild:
        slam.field.volume._voxel_index()
    n = slam.num_frames
    ids = select_frames(n - 1, slam.covisibility(n - 1).cpu(), cfg.mapping, slam.gen)
    joint = JointOptimisation(slam.field, slam.poses, ids, slam.pixeldb, K, cfg,
                              cfg.mapping.pixels, cfg.mapping.lr)
    old = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        loss = joint.iteration(slam.gen)
    finally:
        torch.set_num_threads(old)
    grads = [p.grad.clone() for g in joint.optimizer.param_groups for p in g["params"]]
    return loss, grads, [p.detach().clone() for p in slam.field.parameters()]


def test_two_groups_equal_one_to_rounding(slammed):
    l1, g1, p1 = _iteration(slammed, 1)
    l2, g2, p2 = _iteration(slammed, 2)
    assert abs(l1 - l2) <= 1e-5 * abs(l1)
    for a, b in zip(g1, g2, strict=True):
        assert torch.allclose(a, b, rtol=1e-3, atol=1e-6)
    assert any(a.abs().sum() > 0 for a in g2)


def test_groups_are_the_same_bits_run_to_run_and_for_any_thread_count(slammed):
    first = _iteration(slammed, 2, threads=2)
    for again in (_iteration(slammed, 2, threads=2), _iteration(slammed, 2, threads=1),
                  _iteration(slammed, 2, prebuild=False, threads=2)):
        assert first[0] == again[0]
        assert all(torch.equal(a, b) for a, b in zip(first[1], again[1], strict=True))
        assert all(torch.equal(a, b) for a, b in zip(first[2], again[2], strict=True))


def test_grouped_backward_weights_the_groups_by_their_rays():
    x = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0], requires_grad=True)
    w = torch.arange(5.0) + 1

    def mean_loss(lo, hi):
        return (w[lo:hi] * x[lo:hi] ** 2).mean()

    for groups in (1, 2, 3, 7):
        loss = grouped_backward(5, groups, mean_loss, [x])
        assert torch.allclose(loss, (w * x ** 2).mean())
        assert torch.allclose(x.grad, 2 * w * x / 5)
    y = torch.zeros(2, requires_grad=True)  # not reached by the loss: a zero gradient
    grouped_backward(5, 2, mean_loss, [x, y])
    assert torch.equal(y.grad, torch.zeros(2))
