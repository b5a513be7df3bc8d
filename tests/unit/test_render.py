import math

import pytest
import torch
from torch.autograd import gradcheck

from spslam.config import Config
from spslam.encoder import load_encoder
from spslam.field import SceneField
from spslam.geometry import pixel_rays
from spslam.render import bell_weights, render_rays, sample_along_rays

TR = 0.08
K = torch.tensor([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]], dtype=torch.float64)


class WallField(torch.nn.Module):
    """Analytic field of the wall z = d0 (world): t = tanh((d0 - z) / tr), constant colour."""

    def __init__(self, d0: float, colour=(0.2, 0.5, 0.9)):
        super().__init__()
        self.d0 = d0
        self.colour = torch.tensor(colour, dtype=torch.float64)

    def geometry(self, p):
        t = torch.tanh((self.d0 - p[:, 2]) / TR)
        return t, torch.ones_like(t, dtype=torch.bool)

    def color(self, p):
        return self.colour.to(p).expand(p.shape[0], 3)


def test_sample_counts_bounds_sorted():
    g = torch.Generator().manual_seed(0)
    D = torch.rand(500, generator=g, dtype=torch.float64) * 4.5 + 0.5
    z = sample_along_rays(D, 32, 11, 0.2, 1.02, TR, generator=g)
    assert z.shape == (500, 43)
    assert (z[:, 1:] >= z[:, :-1]).all()
    Dc = D[:, None]
    uniform = (z >= 0.2 * Dc) & (z <= 1.02 * Dc)
    surface = (z >= Dc - TR) & (z <= Dc + TR)
    assert (uniform | surface).all()
    assert (surface.sum(1) >= 11).all() and (uniform.sum(1) >= 32).all()


def test_sample_determinism():
    D = torch.tensor([1.0, 2.0])
    mid = sample_along_rays(D, 4, 3, 0.2, 1.0, TR)
    assert torch.equal(mid, sample_along_rays(D, 4, 3, 0.2, 1.0, TR))
    exp = torch.sort(torch.cat([0.2 + 0.8 * (torch.arange(4) + 0.5) / 4,
                                0.92 + 0.16 * (torch.arange(3) + 0.5) / 3])).values
    assert torch.allclose(mid[0], exp)
    a = sample_along_rays(D, generator=torch.Generator().manual_seed(3))
    b = sample_along_rays(D, generator=torch.Generator().manual_seed(3))
    c = sample_along_rays(D, generator=torch.Generator().manual_seed(4))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_sample_depth_zero_and_errors():
    z = sample_along_rays(torch.tensor([0.0, 0.05]), generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(z).all() and (z >= 0).all() and (z[0] <= TR).all()
    with pytest.raises(ValueError):
        sample_along_rays(torch.ones(3, 1))
    with pytest.raises(ValueError):
        sample_along_rays(torch.ones(3, dtype=torch.int64))


def test_bell_weights_known_values():
    t = torch.tensor([[1.0, 0.5, 0.0, -0.5, -1.0]], dtype=torch.float64)
    z = torch.tensor([[1.0, 1.02, 1.04, 1.06, 1.2]], dtype=torch.float64)
    w = bell_weights(t, z, TR)
    raw = torch.sigmoid(t / TR) * torch.sigmoid(-t / TR)
    # no strict sign change (t = 0 exactly): nothing is masked
    assert torch.allclose(w, raw / (raw.sum() + 1e-8))
    t2 = torch.tensor([[1.0, 0.04, -0.04, -0.5, -1.0]], dtype=torch.float64)
    w2 = bell_weights(t2, z, TR)
    raw2 = torch.sigmoid(t2 / TR) * torch.sigmoid(-t2 / TR)
    raw2[0, 4] = 0  # z = 1.2 >= z_first (1.02) + tr
    assert torch.allclose(w2, raw2 / (raw2.sum() + 1e-8))
    assert torch.allclose(w2.sum(), torch.tensor(1.0, dtype=torch.float64))
    assert abs(float(raw[0, 2]) - 0.25) < 1e-12  # the bell peaks at 1/4 on the surface


def test_bell_weights_first_crossing_only_and_errors():
    # two surfaces along the ray: the second is masked out
    t = torch.tensor([[1.0, 0.1, -0.1, -1.0, 0.1, -0.1]])
    z = torch.tensor([[0.5, 0.9, 0.92, 1.0, 1.5, 1.52]])
    w = bell_weights(t, z, TR)
    assert (w[0, 4:] == 0).all() and torch.allclose(w.sum(), torch.tensor(1.0))
    with pytest.raises(ValueError):
        bell_weights(torch.zeros(2, 3), torch.zeros(2, 4), TR)


def wall_rays(n=6, dtype=torch.float64):
    uv = torch.tensor([[15.5, 11.5], [0.0, 0.0], [31.0, 23.0], [5.0, 17.0], [20.0, 3.0],
                       [10.0, 10.0]], dtype=dtype)[:n]
    return uv


def test_render_wall_recovers_depth_and_colour():
    cfg = Config()
    d0 = 1.5
    o, d = pixel_rays(wall_rays(), K, torch.eye(4, dtype=torch.float64))
    D = torch.full((6,), d0, dtype=torch.float64)  # camera z-depth of the wall
    out = render_rays(WallField(d0), o, d, D, cfg, generator=torch.Generator().manual_seed(0))
    assert out["rgb"].shape == (6, 3) and out["depth"].shape == (6,)
    assert out["tsdf"].shape == out["z"].shape == out["weights"].shape == (6, 43)
    assert torch.allclose(out["weights"].sum(1), torch.ones(6, dtype=torch.float64))
    assert torch.allclose(out["rgb"], WallField(d0).colour.expand(6, 3))
    assert (out["depth"] - d0).abs().max() < 5e-3
    mid = render_rays(WallField(d0), o, d, D, cfg)  # bin midpoints, deterministic
    assert (mid["depth"] - d0).abs().max() < 3e-3


def test_render_shape_errors():
    cfg = Config()
    with pytest.raises(ValueError):
        render_rays(WallField(1.0), torch.zeros(3, 3), torch.zeros(3, 2), torch.ones(3), cfg)
    with pytest.raises(ValueError):
        render_rays(WallField(1.0), torch.zeros(3, 3), torch.zeros(3, 3), torch.ones(4), cfg)


def test_gradcheck_rendered_depth_and_colour_through_pose():
    cfg = Config()
    uv = wall_rays(4)
    D = torch.full((4,), 1.2, dtype=torch.float64)
    field = WallField(1.2)

    def rendered(p):
        # jittered samples, the same at every call: no sample sits exactly on the wall, where
        # the first-crossing mask (t_i * t_i+1 < 0) switches
        o, d = pixel_rays(uv, K, p)
        out = render_rays(field, o, d, D, cfg, generator=torch.Generator().manual_seed(0))
        return out["depth"], out["rgb"]

    s = math.sin(0.01)
    p0 = torch.tensor([0.01, -0.02, 0.015, s, 0.0, 0.0, math.cos(0.01)], dtype=torch.float64)
    assert gradcheck(rendered, (p0.requires_grad_(True),))
    identity = torch.tensor([0.0, 0, 0, 0, 0, 0, 1], dtype=torch.float64, requires_grad=True)
    assert gradcheck(rendered, (identity,))
    depth, _ = rendered(identity)
    grad, = torch.autograd.grad(depth.sum(), identity)
    assert grad[2] < 0  # moving the camera towards the wall shortens the rendered depth


def test_render_scene_field_end_to_end():
    cfg = Config(seed=0)
    field = SceneField(cfg)
    depth = torch.full((24, 32), 1.0)
    field.integrate(depth, K.float(), torch.eye(4), load_encoder("random", 0))
    o, d = pixel_rays(torch.tensor([[15.0, 11.0], [8.0, 6.0]]), K.float(), torch.eye(4))
    out = render_rays(field, o, d, torch.ones(2), cfg, torch.Generator().manual_seed(0))
    assert torch.isfinite(out["rgb"]).all() and torch.isfinite(out["depth"]).all()
    near = (out["z"] - 1.0).abs() < cfg.volume.truncation
    assert out["valid"][near].all()
    assert (out["tsdf"][~out["valid"]] == 1).all()
    out["depth"].sum().backward()
    assert field.volume.embeddings.grad is not None


def test_backward_deterministic_on_cpu():
    cfg = Config(seed=0)
    field = SceneField(cfg)
    field.integrate(torch.full((24, 32), 1.0), K.float(), torch.eye(4), load_encoder("random", 0))
    o, d = pixel_rays(torch.rand(64, 2, generator=torch.Generator().manual_seed(1)) * 20,
                      K.float(), torch.eye(4))
    grads = []
    previous = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        for _ in range(2):
            field.zero_grad()
            out = render_rays(field, o, d, torch.ones(64), cfg, torch.Generator().manual_seed(0))
            (out["rgb"].sum() + out["depth"].sum()).backward()
            grads.append((field.volume.embeddings.grad.clone(),
                          field.triplane.features.grad.clone()))
    finally:
        torch.use_deterministic_algorithms(previous)
    assert all(torch.equal(a, b) for a, b in zip(*grads, strict=True))
