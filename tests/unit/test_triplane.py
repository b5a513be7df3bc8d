import io

import pytest
import torch
from torch.autograd import gradcheck

from spslam import native
from spslam.triplane import PLANES, Triplane

CELL = 0.04


def box(lo, hi):
    return torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64)


def linear_planes(tp: Triplane) -> None:
    """Set channel 0 of plane (a, b) to (k + 1) * (x_a + 2 x_b), x in metres at the vertex."""
    with torch.no_grad():
        for k, name in enumerate(("xy", "xz", "yz")):
            a, b = PLANES[k]
            pl = tp.plane(name)
            xa = (tp.origin[a] + torch.arange(pl.shape[0])).to(pl.dtype) * CELL
            xb = (tp.origin[b] + torch.arange(pl.shape[1])).to(pl.dtype) * CELL
            pl[..., 0] = (k + 1) * (xa[:, None] + 2 * xb[None, :])


def expected_linear(p: torch.Tensor) -> torch.Tensor:
    terms = [(k + 1) * (p[:, a] + 2 * p[:, b]) for k, (a, b) in enumerate(PLANES)]
    return torch.stack(terms).sum(0)


def test_empty_then_ensure_covers_aligned():
    tp = Triplane(CELL, 4, seed=0)
    assert tp.bounds() is None and tp.query(torch.rand(3, 3)).shape == (3, 4)
    assert (tp.query(torch.rand(3, 3)) == 0).all()
    remap = tp.ensure_covers(*box([-0.05, 0.0, 0.01], [0.1, 0.03, 0.2]))
    assert remap is not None and remap.numel() == 0
    assert tp.origin.tolist() == [-2, 0, 0] and tp.size.tolist() == [6, 2, 6]
    assert tp.features.shape == (6 * 2 + 6 * 6 + 2 * 6, 4)
    lo, hi = tp.bounds()
    assert torch.allclose(lo.double(), torch.tensor([-0.08, 0.0, 0.0], dtype=torch.float64))
    assert tp.ensure_covers(*box([0.0, 0.0, 0.05], [0.05, 0.04, 0.1])) is None
    assert 0 < tp.features.abs().max() < 0.1  # N(0, 0.01^2) init


def test_bilinear_known_values():
    tp = Triplane(CELL, 2, seed=0, dtype=torch.float64)
    tp.ensure_covers(*box([-0.2, -0.1, 0.0], [0.2, 0.3, 0.5]))
    linear_planes(tp)
    g = torch.Generator().manual_seed(0)
    p = torch.rand(100, 3, generator=g, dtype=torch.float64) * torch.tensor([0.4, 0.4, 0.5]) \
        + torch.tensor([-0.2, -0.1, 0.0])
    f = tp.query(p)
    assert torch.allclose(f[:, 0], expected_linear(p), atol=1e-12)  # bilinear is exact on linear
    # hand value: a point on a vertex of every plane
    v = torch.tensor([[0.04, 0.08, 0.12]], dtype=torch.float64)
    assert torch.allclose(tp.query(v)[0, 0], torch.tensor(1 * 0.2 + 2 * 0.28 + 3 * 0.32,
                                                          dtype=torch.float64))


def test_growth_keeps_values_at_world_positions():
    tp = Triplane(CELL, 3, seed=1, dtype=torch.float64)
    tp.ensure_covers(*box([0.0, 0.0, 0.0], [0.2, 0.2, 0.2]))
    p = torch.rand(50, 3, dtype=torch.float64) * 0.2
    before = tp.query(p)
    old = tp.features.detach().clone()
    remap = tp.ensure_covers(*box([-0.3, 0.1, -0.01], [0.25, 0.5, 0.1]))
    assert tp.origin.tolist() == [-8, 0, -1] and tp.size.tolist() == [16, 14, 7]
    assert torch.equal(tp.features.detach()[remap], old)
    assert torch.allclose(tp.query(p), before, atol=1e-12)
    assert tp.features.requires_grad and tp.features.is_leaf


def test_outside_box_zero_and_never_raises():
    tp = Triplane(CELL, 2, seed=0)
    tp.ensure_covers(*box([0.0, 0.0, 0.0], [0.4, 0.4, 0.4]))
    p = torch.tensor([[5.0, 5.0, 5.0], [-3.0, -3.0, 9.0], [float("nan"), 0.1, 0.1],
                      [float("inf"), -float("inf"), 0.0], [1e30, 1e30, 1e30]])
    assert (tp.query(p) == 0).all()
    # inside the xy footprint but far in z: only the xy plane contributes
    tp2 = Triplane(CELL, 1, seed=0, dtype=torch.float64)
    tp2.ensure_covers(*box([0.0, 0.0, 0.0], [0.4, 0.4, 0.4]))
    linear_planes(tp2)
    q = torch.tensor([[0.1, 0.2, 7.0]], dtype=torch.float64)
    assert torch.allclose(tp2.query(q)[0, 0], torch.tensor(0.1 + 0.4, dtype=torch.float64))


def test_shape_errors():
    tp = Triplane(CELL, 2)
    with pytest.raises(ValueError):
        tp.query(torch.zeros(4, 2))
    with pytest.raises(ValueError):
        tp.ensure_covers(*box([1.0, 0, 0], [0.0, 1, 1]))
    with pytest.raises(ValueError):
        tp.ensure_covers(*box([float("nan"), 0, 0], [0.0, 1, 1]))


def test_gradcheck_features_and_points():
    tp = Triplane(CELL, 2, seed=0, dtype=torch.float64)
    tp.ensure_covers(*box([0.0, 0.0, 0.0], [0.12, 0.08, 0.08]))
    feats = tp.features.detach().clone().requires_grad_(True)
    p = torch.tensor([[0.05, 0.031, 0.017], [0.101, 0.062, 0.07]], dtype=torch.float64,
                     requires_grad=True)
    assert gradcheck(lambda f, x: torch.func.functional_call(tp, {"features": f}, (x,)), (feats, p))



def _autograd_reference(tp: Triplane, p: torch.Tensor) -> torch.Tensor:
    """The query through plain autograd: F.grid_sample on slices of the features."""
    import torch.nn.functional as F

    size = [int(n) for n in tp.size]
    g = p / tp.cell - tp.origin.to(p)
    out: torch.Tensor | None = None
    row = 0
    for a, b in PLANES:
        plane = tp.features[row:row + size[a] * size[b]].view(1, size[a], size[b], -1)
        row += size[a] * size[b]
        grid = torch.stack([g[:, b] * (2.0 / (size[b] - 1)) - 1.0,
                            g[:, a] * (2.0 / (size[a] - 1)) - 1.0], -1).view(1, -1, 1, 2)
        f = F.grid_sample(plane.permute(0, 3, 1, 2), grid, mode="bilinear",
                          padding_mode="zeros", align_corners=True)
        out = f if out is None else out + f
    assert out is not None
    return out[0, :, :, 0].transpose(0, 1)


@pytest.mark.parametrize("fused", [False, True])
@pytest.mark.parametrize("grad_features", [True, False])
def test_query_and_gradients_equal_plain_autograd(grad_features, fused):
    """The torch path equals grid_sample's autograd bit for bit; the fused CPU kernel equals it
    to float rounding (its bilinear weights come from the grid coordinates directly, not through
    grid_sample's normalise / unnormalise round trip)."""
    if fused and not native.available():
        pytest.skip("the C kernels could not be compiled here")
    tp = Triplane(CELL, 5, seed=3)
    tp.ensure_covers(*box([-0.3, 0.1, 0.5], [0.4, 0.5, 1.1]))
    tp.features.requires_grad_(grad_features)
    g = torch.Generator().manual_seed(1)
    p = (torch.rand(500, 3, generator=g) * torch.tensor([0.9, 0.6, 0.8])
         + torch.tensor([-0.4, 0.0, 0.4])).requires_grad_(True)  # some outside the box
    w = torch.randn(500, 5, generator=g)
    results = []
    for query in (tp.query, lambda x: _autograd_reference(tp, x)):
        ctx = native.use(fused)
        tp.features.grad, p.grad = None, None
        with ctx:
            out = query(p)
            (out * w).sum().backward()
        results.append((out.detach(), p.grad.clone(),
                        None if tp.features.grad is None else tp.features.grad.clone()))
    (out, gp, gf), (ref, gp_ref, gf_ref) = results
    same = (lambda a, b: torch.allclose(a, b, rtol=1e-4, atol=1e-6)) if fused else torch.equal
    assert same(out, ref) and same(gp, gp_ref)
    assert (gf is None) == (not grad_features) and (gf_ref is None) == (not grad_features)
    if grad_features:
        assert same(gf, gf_ref) and gf.abs().sum() > 0

def test_state_dict_round_trip_and_rng_continuation():
    a = Triplane(CELL, 4, seed=5)
    a.ensure_covers(*box([0.0, 0.0, 0.0], [0.2, 0.2, 0.2]))
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = Triplane(CELL, 4, seed=999)
    b.load_state_dict(torch.load(buf, weights_only=True))
    p = torch.rand(20, 3) * 0.2
    assert torch.equal(a.query(p), b.query(p))
    a.ensure_covers(*box([-0.5, 0.0, 0.0], [0.2, 0.3, 0.2]))
    b.ensure_covers(*box([-0.5, 0.0, 0.0], [0.2, 0.3, 0.2]))
    assert torch.equal(a.features, b.features)  # a resumed run grows identically
    bad = dict(a.state_dict(), size=torch.tensor([1, 1, 1]))
    with pytest.raises(RuntimeError):
        Triplane(CELL, 4).load_state_dict(bad)
