import json
from dataclasses import replace

import pytest
import torch
from torch.autograd import gradcheck

from spslam import encoder as encmod
from spslam.encoder import (
    SHIPPED_WEIGHTS,
    EncoderWeightsError,
    PointEncoder,
    encode_frame,
    frame_points,
    load_encoder,
    load_prior_decoder,
    save_encoder,
    seeded_init_,
    sidecar,
)
from spslam.field import geometry_decoder
from spslam.geometry import depth_to_camera_points, normals_from_depth, pose_to_rt
from spslam.hashing import sha256_file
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


def test_load_encoder_seeded_random_and_path(tmp_path):
    a, b, c = load_encoder("random", 3), load_encoder("random", 3), load_encoder("random", 4)
    x = torch.rand(4, 6)
    assert torch.equal(a(x), b(x)) and not torch.equal(a(x), c(x))
    assert not a.training
    path = tmp_path / "enc.pt"
    torch.save({"state_dict": c.state_dict(), "config": {"hidden": 64}}, path)  # no sidecar
    assert torch.equal(load_encoder(str(path), 0)(x), c(x))
    torch.save(c.state_dict(), path)  # a bare state dict
    assert torch.equal(load_encoder(str(path), 0)(x), c(x))
    with pytest.raises(EncoderWeightsError, match="nope.pt: point-encoder weights file not found"):
        load_encoder(str(tmp_path / "nope.pt"), 0)


def test_shipped_weights_load_with_their_hash():
    rec = json.loads(sidecar(SHIPPED_WEIGHTS).read_text())
    assert rec["sha256"] == sha256_file(SHIPPED_WEIGHTS)
    assert SHIPPED_WEIGHTS.stat().st_size < 1_000_000
    assert rec["architecture"] == {"hidden": 64, "embed_dim": 8, "decoder": {
        "hidden": 32, "layers": 2, "point_input": "none"}} and "seed" in rec
    assert rec["val_l1"][-1] < rec["val_l1"][0]
    enc = load_encoder("shipped", 0)
    assert not torch.equal(enc.net[0].weight, load_encoder("random", 0).net[0].weight)


def test_wrong_hash_is_a_clear_error(tmp_path, monkeypatch):
    path = tmp_path / "w.pt"
    save_encoder(path, load_encoder("random", 1), {"seed": 1})
    assert load_encoder(str(path), 0) is not None
    data = bytearray(path.read_bytes())
    data[-30] ^= 0xFF  # one flipped byte
    path.write_bytes(bytes(data))
    with pytest.raises(EncoderWeightsError, match=r"w.pt: sha256 .* does not match w.json"):
        load_encoder(str(path), 0)
    monkeypatch.setattr(encmod, "SHIPPED_WEIGHTS", path)
    with pytest.raises(EncoderWeightsError, match="does not match"):
        load_encoder("shipped", 0)
    save_encoder(path, load_encoder("random", 1), {"seed": 1})
    sidecar(path).unlink()
    with pytest.raises(EncoderWeightsError, match="no hash record w.json"):
        load_encoder("shipped", 0)  # the shipped weights must carry their hash


def test_wrong_architecture_is_a_clear_error(tmp_path):
    path = tmp_path / "small.pt"
    save_encoder(path, seeded_init_(PointEncoder(hidden=32), 0), {"seed": 0})
    with pytest.raises(EncoderWeightsError, match=r"small.pt: does not fit the encoder "
                                                  r"architecture .*net.0.weight"):
        load_encoder(str(path), 0)
    assert load_encoder(str(path), 0, hidden=32).hidden == 32
    path.write_bytes(b"not a torch file")
    sidecar(path).unlink()
    with pytest.raises(EncoderWeightsError, match="unreadable weights file"):
        load_encoder(str(path), 0)


ARCH = {"hidden": 32, "layers": 2, "point_input": "none"}


def test_pretrained_decoder_round_trip_and_errors(tmp_path):
    path = tmp_path / "w.pt"
    dec = seeded_init_(geometry_decoder(8, 32, 2, "none"), 3)
    save_encoder(path, load_encoder("random", 1), {"seed": 1}, dec, ARCH)
    assert load_encoder(str(path), 0) is not None  # the encoder loads as before
    field_dec = seeded_init_(geometry_decoder(8, 32, 2, "none"), 0)
    load_prior_decoder(str(path), field_dec, ARCH)
    for (k, a), b in zip(dec.state_dict().items(), field_dec.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    other = {**ARCH, "point_input": "world"}
    with pytest.raises(EncoderWeightsError, match=r"w.pt: its decoder .*'none'.* does not fit "
                                                  r"the scene's geometry decoder .*'world'"):
        load_prior_decoder(str(path), geometry_decoder(8, 32, 2, "world"), other)
    with pytest.raises(EncoderWeightsError, match="random encoder has no pretrained decoder"):
        load_prior_decoder("random", field_dec, ARCH)
    save_encoder(path, load_encoder("random", 1), {"seed": 1})  # an encoder-only file
    with pytest.raises(EncoderWeightsError, match=r"w.pt: holds no pretrained geometry decoder"):
        load_prior_decoder(str(path), field_dec, ARCH)
    with pytest.raises(EncoderWeightsError, match="not found"):
        load_prior_decoder(str(tmp_path / "missing.pt"), field_dec, ARCH)


def test_shipped_decoder_initialises_the_scene_field():
    from spslam.config import Config
    from spslam.slam import SpSlam

    K = torch.tensor([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
    shipped = SpSlam(Config(), K, 32, 24).field.geo_decoder.state_dict()
    blob = torch.load(SHIPPED_WEIGHTS, weights_only=True)
    assert all(torch.equal(shipped[k], v) for k, v in blob["decoder"].items())
    cfg = Config()
    plain = SpSlam(replace(cfg, encoder=replace(cfg.encoder, init_decoder=False)), K, 32, 24)
    assert not torch.equal(plain.field.geo_decoder.state_dict()["0.weight"], shipped["0.weight"])


def test_frame_points_back_project_a_plane():
    K = torch.tensor([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
    T = torch.eye(4)
    T[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    p, n = frame_points(torch.full((24, 32), 2.0), K, T, 0.1, 10.0, 2)
    assert p.shape == ((24 - 4) * (32 - 4), 3) and n.shape == p.shape
    assert torch.allclose(p[:, 2], torch.full((p.shape[0],), 5.0))
    assert torch.allclose(n, torch.tensor([0.0, 0.0, -1.0]).expand_as(n))
    p2, _ = frame_points(torch.full((24, 32), 2.0), K, T, 0.1, 10.0, 2, pixel_stride=2)
    assert p2.shape[0] == 10 * 14
    assert frame_points(torch.zeros(24, 32), K, T, 0.1, 10.0, 2)[0].shape == (0, 3)


@pytest.mark.parametrize("radius,stride", [(2, 2), (4, 2), (3, 3), (2, 1)])
def test_frame_points_strided_shortcut_equals_the_full_resolution_path(radius, stride):
    """Where the normals' neighbours are strided pixels themselves (radius a multiple of the
    stride) only those pixels are back-projected: the points and normals of the full-resolution
    point image, bit for bit."""
    g = torch.Generator().manual_seed(radius)
    depth = 1.0 + torch.rand(40, 52, generator=g)
    depth[torch.rand(40, 52, generator=g) < 0.05] = 0.0
    K = torch.tensor([[50.0, 0, 25.5], [0, 50.0, 19.5], [0, 0, 1]])
    T = torch.tensor([0.1, -0.2, 0.3, 0.1, 0.2, 0.3, 0.927])
    T[3:] = T[3:] / T[3:].norm()
    pts, nrm = frame_points(depth, K, T, 0.1, 1.8, radius, stride)
    full, valid = depth_to_camera_points(depth, K, 0.1, 1.8)
    want_n = normals_from_depth(full, radius, valid, stride=stride)
    keep = valid[::stride, ::stride] & (want_n.abs().sum(-1) > 0)
    R, t = pose_to_rt(T)
    assert keep.sum() > 30
    assert torch.equal(pts, full[::stride, ::stride][keep] @ R.transpose(0, 1) + t)
    assert torch.equal(nrm, want_n[keep] @ R.transpose(0, 1))


def test_seeded_init_device_independent_values():
    m = seeded_init_(torch.nn.Linear(3, 2), 7)
    m64 = seeded_init_(torch.nn.Linear(3, 2).double(), 7)
    assert torch.allclose(m.weight.double(), m64.weight, atol=1e-7)
    assert (m.weight.abs() <= 1 / 3 ** 0.5).all()
