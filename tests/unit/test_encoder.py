import warnings

import pytest
import torch
from torch.autograd import gradcheck

from spslam import encoder as encmod
from spslam.encoder import PointEncoder, encode_frame, load_encoder, seeded_init_
from spslam.volume import CORNER_OFFSETS, pack_coords

VS = 0.04


def test_encoder_architecture_and_shapes():
    enc = PointEncoder()
    widths = [(m.in_features, m.out_features) for m in enc.modules()
              if isinstance(m, torch.nn.Linear)]
    assert widths == [(6, 64), (64, 64), (64, 64), (64, 8)]
    assert enc(torch.zeros(5, 6)).shape == (5, 8)
    assert enc(torch.zeros(2, 3, 6)).shape == (2, 3, 8)
    with pytest.raises(ValueError):
        enc(torch.zeros(5, 5))


def test_single_point_known_codes_and_weights():
    enc = load_encoder("random", 0).double()
    p = torch.tensor([[0.25, 0.5, 0.75]], dtype=torch.float64) * VS \
        + torch.tensor([0.4, -0.08, 0.0], dtype=torch.float64)
    n = torch.tensor([[0.0, 0.6, -0.8]], dtype=torch.float64)
    keys, codes, w = encode_frame(p, n, VS, enc, full_weight_points=32)
    base = torch.tensor([10, -2, 0])
    assert torch.equal(keys, torch.sort(pack_coords(base + CORNER_OFFSETS)).values)
    assert torch.allclose(w, torch.full((8,), 1 / 32, dtype=torch.float64))
    # each corner's code is the encoder applied to (corner - point / voxel_size, normal)
    ijk = base + CORNER_OFFSETS
    order = torch.argsort(pack_coords(ijk))
    x = torch.cat([ijk.double() - p / VS, n.expand(8, 3)], dim=-1)[order]
    assert (x[:, :3].abs() <= 1).all()
    assert torch.allclose(codes, enc(x), atol=1e-12)


def test_mean_pooling_and_weight_clamp():
    enc = load_encoder("random", 1).double()
    g = torch.Generator().manual_seed(0)
    p = torch.rand(40, 3, generator=g, dtype=torch.float64) * VS  # all in voxel (0, 0, 0)
    n = torch.nn.functional.normalize(torch.randn(40, 3, generator=g, dtype=torch.float64), dim=-1)
    keys, codes, w = encode_frame(p, n, VS, enc, full_weight_points=32)
    assert keys.numel() == 8 and torch.equal(w, torch.ones(8, dtype=torch.float64))
    k0 = pack_coords(torch.tensor([0, 0, 0]))
    i = int((keys == k0).nonzero())
    x = torch.cat([-p / VS, n], dim=-1)
    assert torch.allclose(codes[i], enc(x).mean(0), atol=1e-12)
    keys, _, w = encode_frame(p[:8], n[:8], VS, enc, full_weight_points=32)
    assert torch.allclose(w, torch.full((8,), 0.25, dtype=torch.float64))


def test_shared_corners_counted_across_voxels():
    enc = load_encoder("random", 0)
    p = torch.tensor([[0.02, 0.02, 0.02], [0.06, 0.02, 0.02]])  # voxels (0,0,0) and (1,0,0)
    n = torch.tensor([[0.0, 0.0, 1.0]] * 2)
    keys, _, w = encode_frame(p, n, VS, enc, full_weight_points=2)
    assert keys.numel() == 12
    assert int((w == 1.0).sum()) == 4 and int((w == 0.5).sum()) == 8


def test_empty_and_nonfinite_points():
    enc = load_encoder("random", 0)
    keys, codes, w = encode_frame(torch.zeros(0, 3), torch.zeros(0, 3), VS, enc)
    assert keys.shape == (0,) and codes.shape == (0, 8) and w.shape == (0,)
    p = torch.tensor([[float("nan"), 0, 0], [0.01, 0.01, 0.01]])
    keys, _, _ = encode_frame(p, torch.ones(2, 3), VS, enc)
    assert keys.numel() == 8
    with pytest.raises(ValueError):
        encode_frame(torch.zeros(3, 3), torch.zeros(2, 3), VS, enc)


def test_gradcheck_codes_wrt_normals_and_points():
    enc = load_encoder("random", 2).double()
    # points chosen off ReLU kinks (a kink within eps breaks the finite differences)
    p = torch.tensor([[0.012, 0.023, 0.037], [0.013, 0.029, 0.031]], dtype=torch.float64)
    n = torch.tensor([[0.0, 0.6, -0.8], [0.6, 0.0, 0.8]], dtype=torch.float64)
    assert gradcheck(lambda pp, nn: encode_frame(pp, nn, VS, enc)[1],
                     (p.requires_grad_(True), n.requires_grad_(True)))
    _, codes, _ = encode_frame(p.detach(), n.detach(), VS, enc)
    codes.sum().backward()
    assert all(q.grad is not None for q in enc.parameters())


def test_chunked_encoding_matches(monkeypatch):
    enc = load_encoder("random", 0)
    g = torch.Generator().manual_seed(1)
    p = torch.rand(300, 3, generator=g) * 0.3
    n = torch.nn.functional.normalize(torch.randn(300, 3, generator=g), dim=-1)
    ref = encode_frame(p, n, VS, enc)
    monkeypatch.setattr(encmod, "_CHUNK", 100)
    out = encode_frame(p, n, VS, enc)
    assert torch.equal(ref[0], out[0]) and torch.allclose(ref[1], out[1], atol=1e-6)


def test_load_encoder_seeded_random_shipped_and_path(tmp_path, monkeypatch):
    a, b, c = load_encoder("random", 3), load_encoder("random", 3), load_encoder("random", 4)
    x = torch.rand(4, 6)
    assert torch.equal(a(x), b(x)) and not torch.equal(a(x), c(x))
    assert not a.training
    monkeypatch.setattr(encmod, "SHIPPED_WEIGHTS", tmp_path / "missing.pt")
    with pytest.warns(RuntimeWarning, match="NOT pretrained"):
        s = load_encoder("shipped", 3)
    assert torch.equal(s(x), a(x))
    path = tmp_path / "enc.pt"
    torch.save({"state_dict": c.state_dict(), "config": {"hidden": 64}}, path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = load_encoder(str(path), 0)
    assert torch.equal(d(x), c(x))
    torch.save(c.state_dict(), path)
    monkeypatch.setattr(encmod, "SHIPPED_WEIGHTS", path)
    assert torch.equal(load_encoder("shipped", 0)(x), c(x))
    with pytest.raises(FileNotFoundError):
        load_encoder(str(tmp_path / "nope.pt"), 0)


def test_seeded_init_device_independent_values():
    m = seeded_init_(torch.nn.Linear(3, 2), 7)
    m64 = seeded_init_(torch.nn.Linear(3, 2).double(), 7)
    assert torch.allclose(m.weight.double(), m64.weight, atol=1e-7)
    assert (m.weight.abs() <= 1 / 3 ** 0.5).all()
