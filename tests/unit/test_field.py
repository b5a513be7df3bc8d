import dataclasses
import io

import pytest
import torch
from torch.autograd import gradcheck

from spslam.config import Config, DecoderConfig, EncoderConfig, VolumeConfig
from spslam.encoder import load_encoder
from spslam.field import SceneField, mlp, point_features
from spslam.geometry import matrix_to_pose7, pixel_rays

K = torch.tensor([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])
H, W = 24, 32


def plane_depth(d: float = 1.0) -> torch.Tensor:
    u = torch.arange(W, dtype=torch.float32).expand(H, W)
    return d + 0.002 * u  # a slightly tilted wall


def pose() -> torch.Tensor:
    T = torch.eye(4)
    T[:3, 3] = torch.tensor([0.3, -0.2, 0.1])
    return T


@pytest.fixture(scope="module")
def encoder():
    return load_encoder("random", 0)


@pytest.fixture(scope="module")
def field(encoder):
    f = SceneField(Config(seed=0))
    f.integrate(plane_depth(), K, pose(), encoder)
    return f


def test_decoder_architecture():
    f = SceneField(Config())
    geo = [(m.in_features, m.out_features) for m in f.geo_decoder if isinstance(m, torch.nn.Linear)]
    col = [(m.in_features, m.out_features) for m in f.color_decoder
           if isinstance(m, torch.nn.Linear)]
    assert geo == [(8, 32), (32, 32), (32, 1)] and col == [(32, 32), (32, 32), (32, 3)]
    assert len(mlp(4, 8, 0, 2)) == 1
    for mode, n_in in (("world", 11), ("periodic", 14), ("none", 8)):
        cfg = Config(decoder=DecoderConfig(point_input=mode))
        assert SceneField(cfg).geo_decoder[0].in_features == n_in
    with pytest.raises(ValueError, match="point_input"):
        SceneField(Config(decoder=DecoderConfig(point_input="xyz")))


def test_point_features():
    p = torch.tensor([[0.01, 0.02, -0.03], [1.0, 2.0, 3.0]])
    assert torch.equal(point_features(p, "world", 0.04), p)
    assert point_features(p, "none", 0.04).shape == (2, 0)
    per = point_features(p, "periodic", 0.04)
    a = p * (2 * torch.pi / 0.04)
    assert torch.allclose(per, torch.cat([a.sin(), a.cos()], dim=1))
    # translation-invariant by whole voxels
    assert torch.allclose(point_features(p + 0.04 * 7, "periodic", 0.04), per, atol=1e-4)


def test_forward_shapes_ranges_and_free_space(field):
    pts = torch.tensor([[0.3, -0.2, 1.1], [50.0, 50.0, 50.0], [float("nan"), 0.0, 0.0]])
    tsdf, rgb, valid = field(pts)
    assert tsdf.shape == (3,) and rgb.shape == (3, 3) and valid.tolist() == [True, False, False]
    assert (tsdf.abs() <= 1).all() and (tsdf[1:] == 1).all()
    assert ((rgb >= 0) & (rgb <= 1)).all() and torch.isfinite(rgb).all()
    with pytest.raises(ValueError):
        field(torch.zeros(3, 2))


def test_invalid_points_have_no_geometry_gradient(field):
    field.zero_grad()
    tsdf, _, valid = field(torch.tensor([[50.0, 50.0, 50.0], [-9.0, 0.0, 0.0]]))
    assert not valid.any()
    tsdf.sum().backward()
    grads = [p.grad for p in [field.volume.embeddings, *field.geo_decoder.parameters()]]
    assert all(g is None or (g == 0).all() for g in grads)


def test_integrate_allocates_band_and_covers_planes(encoder):
    f = SceneField(Config(seed=0))
    stats = f.integrate(plane_depth(), K, pose(), encoder)
    assert stats.points > 0 and stats.corners_encoded > 0
    assert stats.corners_new == f.volume.num_corners > stats.corners_encoded
    assert stats.plane_remap is not None and stats.plane_remap.numel() == 0
    # every ray sample within tr of the observed depth finds all 8 corners of its voxel
    uv = torch.stack(torch.meshgrid(torch.arange(3.0, W - 3), torch.arange(3.0, H - 3),
                                    indexing="xy"), -1).reshape(-1, 2)
    o, d = pixel_rays(uv, K, pose())
    D = plane_depth()[uv[:, 1].long(), uv[:, 0].long()]
    z = D[:, None] + torch.linspace(-0.0799, 0.0799, 9)
    _, _, valid = f((o[:, None] + z[..., None] * d[:, None]).reshape(-1, 3))
    assert valid.all()
    lo, hi = f.volume.bounds()
    tlo, thi = f.triplane.bounds()
    assert (tlo <= lo - 0.49).all() and (thi >= hi + 0.49).all()  # grow_margin 0.5
    # a second, overlapping frame does not regrow the planes
    assert f.integrate(plane_depth(1.05), K, pose(), encoder).plane_remap is None


def test_integrate_empty_frame_and_depth_zero(encoder):
    f = SceneField(Config(seed=0))
    depth = torch.zeros(H, W)
    depth[3, 3] = float("nan")
    stats = f.integrate(depth, K, torch.eye(4), encoder)
    assert stats.points == 0 and stats.corners_new == 0 and stats.plane_remap is None
    assert f.volume.num_corners == 0 and f.triplane.bounds() is None
    tsdf, _, valid = f(torch.rand(5, 3))
    assert not valid.any() and (tsdf == 1).all()


def test_integrate_pose7_equals_matrix_and_fusion(encoder):
    fused = dataclasses.replace(Config(seed=0), volume=VolumeConfig(fusion=True))
    a, b = SceneField(fused), SceneField(fused)
    a.integrate(plane_depth(), K, pose(), encoder)
    b.integrate(plane_depth(), K, matrix_to_pose7(pose()), encoder)
    assert torch.equal(a.volume.keys, b.volume.keys)
    assert torch.allclose(a.volume.embeddings, b.volume.embeddings, atol=1e-6)
    w1, e1 = a.volume.weights.clone(), a.volume.embeddings.detach().clone()
    a.integrate(plane_depth(), K, pose(), encoder)  # same frame again: same codes, weights add
    assert torch.allclose(a.volume.weights, 2 * w1) and torch.allclose(a.volume.embeddings, e1,
                                                                        atol=1e-6)
    cfg = dataclasses.replace(Config(seed=0), volume=VolumeConfig(fusion=False))
    b.integrate(plane_depth(), K, pose(), encoder, cfg)
    assert torch.equal(b.volume.weights, w1)


def test_normal_init_allocates_the_same_corners_with_random_embeddings(encoder):
    a = SceneField(Config(seed=0))
    a.integrate(plane_depth(), K, pose(), encoder)
    cfg = dataclasses.replace(Config(seed=0), encoder=EncoderConfig(init="normal"))
    b, c = SceneField(cfg), SceneField(cfg)
    b.integrate(plane_depth(), K, pose(), encoder, generator=torch.Generator().manual_seed(1))
    c.integrate(plane_depth(), K, pose(), encoder, generator=torch.Generator().manual_seed(1))
    assert torch.equal(torch.sort(a.volume.keys).values, torch.sort(b.volume.keys).values)
    emb = b.volume.embeddings.detach()
    assert torch.equal(emb, c.volume.embeddings.detach())  # seeded
    assert (b.volume.weights == 0).all() and (emb != 0).all()
    assert abs(float(emb.std()) - 0.01) < 0.001 and abs(float(emb.mean())) < 0.001
    b.integrate(plane_depth(), K, pose(), encoder, generator=torch.Generator().manual_seed(2))
    assert torch.equal(b.volume.embeddings.detach(), emb)  # seen corners are never overwritten


def test_gradcheck_through_field_embeddings_and_planes(encoder):
    f = SceneField(Config(seed=0), dtype=torch.float64)
    f.integrate(plane_depth(), K, pose(), encoder)
    # off the 4 cm grid: trilinear / bilinear interpolation has kinks on voxel and cell faces
    pts = torch.tensor([[0.31, -0.19, 1.113], [0.35, -0.25, 1.05], [0.25, -0.15, 1.207]],
                       dtype=torch.float64)
    assert f(pts)[2].all()
    emb = f.volume.embeddings.detach().clone().requires_grad_(True)
    feats = f.triplane.features.detach().clone().requires_grad_(True)

    def run(e, p, x):
        tsdf, rgb, _ = torch.func.functional_call(
            f, {"volume.embeddings": e, "triplane.features": p}, (x,))
        return tsdf, rgb

    assert gradcheck(run, (emb, feats, pts.requires_grad_(True)), fast_mode=True)


def test_param_groups(field):
    groups = field.param_groups()
    assert [g["name"] for g in groups] == ["embeddings", "planes", "decoders"]
    assert [g["lr"] for g in groups] == [0.004, 0.004, 0.001]
    assert groups[0]["params"][0] is field.volume.embeddings
    assert groups[1]["params"][0] is field.triplane.features
    n_all = sum(p.numel() for p in field.parameters())
    assert n_all == sum(p.numel() for g in groups for p in g["params"])
    torch.optim.Adam(groups)  # accepted as is
    assert field.nbytes > 0


def test_seeded_and_state_dict_round_trip(field):
    pts = torch.rand(64, 3) * torch.tensor([1.0, 1.0, 0.4]) + torch.tensor([-0.2, -0.6, 0.9])
    other = SceneField(Config(seed=0))
    other.load_state_dict(field.state_dict())
    buf = io.BytesIO()
    torch.save(field.state_dict(), buf)
    buf.seek(0)
    third = SceneField(Config(seed=1))
    third.load_state_dict(torch.load(buf, weights_only=True))
    ref = field(pts)
    for f in (other, third):
        out = f(pts)
        assert all(torch.equal(a, b) for a, b in zip(ref, out, strict=True))
    w0 = SceneField(Config(seed=0)).color_decoder[0].weight
    assert torch.equal(w0, SceneField(Config(seed=0)).color_decoder[0].weight)
    assert not torch.equal(w0, SceneField(Config(seed=1)).color_decoder[0].weight)


def _reference_integrate(f: SceneField, depth, T, encoder, cfg: Config) -> None:
    """integrate() spelled out naively: encode every point, fuse, dilate every corner reached."""
    from spslam.encoder import encode_frame, frame_points
    from spslam.volume import dilate_keys, unpack_keys

    v, e = cfg.volume, cfg.encoder
    p, n = frame_points(depth, K, T, v.min_depth, v.max_depth, e.normal_radius_px, e.pixel_stride)
    keys, codes, weights = encode_frame(p, n, v.voxel_size, encoder, e.full_weight_points)
    f.volume.fuse(keys, codes, weights, fusion=v.fusion, mode=v.fusion_mode)
    band = dilate_keys(keys, v.band_voxels)
    f.volume.allocate(band)
    ijk = unpack_keys(band).to(torch.float64) * v.voxel_size
    m = cfg.triplane.grow_margin
    bmin, bmax = ijk.min(0).values, ijk.max(0).values
    if not f.triplane.covers(bmin, bmax):
        f.triplane.ensure_covers(bmin - m, bmax + m)


@pytest.mark.parametrize("fusion", [False, True])
def test_integrate_equals_encoding_every_point(encoder, fusion):
    """integrate() encodes (with fusion off) only the points of voxels with a missing corner and
    dilates only corners whose band is not allocated yet: the volume and planes equal the naive
    result's."""
    cfg = dataclasses.replace(Config(seed=0), volume=VolumeConfig(fusion=fusion, band_init="zero"),
                              encoder=EncoderConfig(pixel_stride=1))
    fast, ref = SceneField(cfg), SceneField(cfg)
    moved = pose()
    frames = [(plane_depth(), pose())]
    moved[:3, 3] += torch.tensor([0.2, 0.1, -0.02])  # overlapping views, past the first band
    frames += [(plane_depth(1.04), moved), (plane_depth(0.97), pose())]
    for depth, T in frames:
        stats = fast.integrate(depth, K, T, encoder, cfg)
        _reference_integrate(ref, depth, T, encoder, cfg)
        for name in ("keys", "weights", "prior"):
            assert torch.equal(getattr(fast.volume, name), getattr(ref.volume, name)), name
        assert torch.allclose(fast.volume.embeddings, ref.volume.embeddings, atol=1e-6)
        assert torch.equal(fast.triplane.origin, ref.triplane.origin)
        assert torch.equal(fast.triplane.size, ref.triplane.size)
    assert stats.corners_encoded > 0 and stats.points > 0
