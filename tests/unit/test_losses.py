import pytest
import torch
from torch.autograd import gradcheck

from spslam.config import LossConfig
from spslam.losses import depth_loss, free_space_loss, rgb_loss, sdf_loss, total_loss

TR = 0.1  # a round truncation keeps the hand computations readable


def two_rays():
    z = torch.tensor([[0.5, 0.85, 0.95, 1.05, 1.2],
                      [0.1, 0.2, 1.95, 2.0, 2.2]], dtype=torch.float64)
    t = torch.tensor([[0.8, 1.0, 0.4, -0.6, -1.0],
                      [1.0, 0.5, 0.3, 0.0, -1.0]], dtype=torch.float64)
    D = torch.tensor([1.0, 2.0], dtype=torch.float64)
    return t, z, D


def test_rgb_and_depth_hand_values():
    rgb = torch.tensor([[0.0, 0.5, 1.0], [1.0, 1.0, 1.0]])
    gt = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    assert torch.isclose(rgb_loss(rgb, gt), torch.tensor((0.25 + 1 + 1) / 6))
    assert torch.isclose(depth_loss(torch.tensor([1.0, 2.5]), torch.tensor([1.5, 2.5])),
                         torch.tensor(0.125))


def test_sdf_loss_hand_value():
    t, z, D = two_rays()
    # ray 0: |z - D| < 0.1 for z = 0.95, 1.05 -> (0.04 - 0.05)^2, (-0.06 + 0.05)^2 -> mean 1e-4
    # ray 1: z = 1.95, 2.0 -> (0.03 - 0.05)^2 = 4e-4, (0 - 0)^2 -> mean 2e-4
    exp = (1e-4 + 2e-4) / 2
    assert torch.isclose(sdf_loss(t, z, D, TR), torch.tensor(exp, dtype=torch.float64))


def test_free_space_loss_hand_value():
    t, z, D = two_rays()
    # ray 0: z < 0.9: 0.5, 0.85 -> (0.8 - 1)^2, 0 -> 0.02
    # ray 1: z < 1.9: 0.1, 0.2 -> 0, 0.25 -> 0.125
    exp = (0.02 + 0.125) / 2
    assert torch.isclose(free_space_loss(t, z, D, TR), torch.tensor(exp, dtype=torch.float64))


def test_perfect_field_has_zero_geometry_loss():
    D = torch.tensor([1.0, 3.0], dtype=torch.float64)
    z = torch.linspace(0.2, 1.0, 50, dtype=torch.float64)[None] * D[:, None] * 1.05
    t = ((D[:, None] - z) / TR).clamp(-1, 1)
    assert sdf_loss(t, z, D, TR) < 1e-20 and free_space_loss(t, z, D, TR) < 1e-20


def test_rays_without_samples_count_in_the_mean():
    z = torch.tensor([[0.95, 1.0], [5.0, 6.0]])
    t = torch.zeros(2, 2)
    D = torch.tensor([1.0, 1.0])
    # ray 0: both samples in the band, errors 0.05^2 and 0 -> mean 1.25e-3; ray 1: none -> 0
    assert torch.isclose(sdf_loss(t, z, D, TR), torch.tensor(1.25e-3 / 2))
    assert free_space_loss(t, z, D, TR) == 0  # no sample in front of either surface
    assert sdf_loss(torch.zeros(0, 4), torch.zeros(0, 4), torch.zeros(0), TR) == 0
    assert rgb_loss(torch.zeros(0, 3), torch.zeros(0, 3)) == 0


def test_total_loss_weights():
    t, z, D = two_rays()
    out = {"rgb": torch.full((2, 3), 0.5, dtype=torch.float64), "depth": D + 0.1, "tsdf": t, "z": z}
    total, terms = total_loss(out, torch.zeros(2, 3, dtype=torch.float64), D, LossConfig(), TR)
    assert set(terms) == {"rgb", "depth", "sdf", "fs"}
    exp = 10 * 0.25 + 0.1 * 0.01 + 1000 * terms["sdf"] + 20 * terms["fs"]
    assert torch.isclose(total, exp)
    assert torch.isclose(terms["fs"], torch.tensor(0.0725, dtype=torch.float64))


def test_shape_errors():
    with pytest.raises(ValueError):
        rgb_loss(torch.zeros(2, 3), torch.zeros(3, 3))
    with pytest.raises(ValueError):
        depth_loss(torch.zeros(2, 1), torch.zeros(2, 1))
    with pytest.raises(ValueError):
        sdf_loss(torch.zeros(2, 3), torch.zeros(2, 4), torch.zeros(2), TR)
    with pytest.raises(ValueError):
        free_space_loss(torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(3), TR)


def test_gradcheck_losses():
    t, z, D = two_rays()
    t.requires_grad_(True)
    assert gradcheck(lambda x: sdf_loss(x, z, D, TR), (t,))
    assert gradcheck(lambda x: free_space_loss(x, z, D, TR), (t,))
    rgb = torch.rand(3, 3, dtype=torch.float64, requires_grad=True)
    assert gradcheck(lambda x: rgb_loss(x, torch.zeros(3, 3, dtype=torch.float64)), (rgb,))
    d = torch.rand(3, dtype=torch.float64, requires_grad=True)
    assert gradcheck(lambda x: depth_loss(x, torch.ones(3, dtype=torch.float64)), (d,))
