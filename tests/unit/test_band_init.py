"""Projective band init (``volume.band_init``), the tracking pixels restricted to the encoded
map (``tracking.observed_only``) and the odometry trust region (``tracking.odometry_trust_m``)."""

import dataclasses
import io
import math

import pytest
import torch

from spslam.config import Config, VolumeConfig
from spslam.encoder import load_encoder, load_prior_decoder
from spslam.field import SceneField
from spslam.geometry import matrix_to_pose7, pixel_rays, pose7_to_matrix
from spslam.health import pose_jump
from spslam.render import render_rays
from spslam.tracking import PixelSampler, observed_sample, trust_region
from spslam.volume import unpack_keys

K = torch.tensor([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])
H, W = 24, 32
TR = 0.08


def plane_depth(d: float = 1.0) -> torch.Tensor:
    u = torch.arange(W, dtype=torch.float32).expand(H, W)
    return d + 0.002 * u  # a slightly tilted wall


def shifted(x: float) -> torch.Tensor:
    T = torch.eye(4)
    T[:3, 3] = torch.tensor([x, -0.2, 0.1])
    return T


def cfg_with(**volume) -> Config:
    return dataclasses.replace(Config(seed=0), volume=VolumeConfig(**volume))


def projective_tsdf(points: torch.Tensor, depth: torch.Tensor, T: torch.Tensor):
    """(t, seen) of world points in the camera T (the rule the band init follows)."""
    pc = (points.double() - T[:3, 3].double()) @ T[:3, :3].double()
    z = pc[:, 2]
    u = torch.round(K[0, 0] * pc[:, 0] / z + K[0, 2]).long()
    v = torch.round(K[1, 1] * pc[:, 1] / z + K[1, 2]).long()
    inside = (z > 0.1) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    d = torch.zeros_like(z)
    d[inside] = depth[v[inside], u[inside]].double()
    seen = inside & (d > 0.1) & (z <= d + TR)
    return ((d - z) / TR).clamp(-1, 1), seen


def decoded(field: SceneField, emb: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return torch.tanh(field.geo_decoder(emb)[:, 0])


@pytest.fixture(scope="module")
def shipped():
    return load_encoder("shipped", 0)


def shipped_field(cfg: Config) -> SceneField:
    f = SceneField(cfg)
    d = cfg.decoder
    load_prior_decoder("shipped", f.geo_decoder,
                       {"hidden": d.hidden, "layers": d.layers, "point_input": d.point_input})
    return f


def test_band_corners_take_the_nearest_encoded_code(shipped):
    cfg = cfg_with(band_init="projective")
    f = shipped_field(cfg)
    T = shifted(0.3)
    f.integrate(plane_depth(), K, T, shipped, cfg)
    vol = f.volume
    enc = vol.weights > 0
    band = ~enc & vol.settled
    assert enc.any() and band.sum() > 50 and (~vol.settled).any()
    assert torch.equal(vol.settled, enc | band)
    pts = unpack_keys(vol.keys).double() * vol.voxel_size
    t, seen = projective_tsdf(pts, plane_depth(), T)
    # settled are exactly the band corners seen in front of (or within tr behind) the surface
    assert torch.equal(band, ~enc & seen)
    pool = decoded(f, vol.embeddings[enc])  # the first frame's codes are the encoded corners'
    got = decoded(f, vol.embeddings[band])
    best = (pool[None, :] - t[band, None].float()).abs().min(dim=1).values
    assert torch.allclose((got - t[band].float()).abs(), best, atol=1e-6)
    assert torch.equal(vol.prior[band], vol.embeddings[band].detach())


def test_projective_band_renders_the_surface_where_zero_band_does_not(shipped):
    """Before any mapping, the band of a zero init reads as surfaces that are not there."""
    T = shifted(0.3)
    errs = {}
    for mode in ("zero", "projective"):
        cfg = cfg_with(band_init=mode)
        f = shipped_field(cfg)
        f.integrate(plane_depth(), K, T, shipped, cfg)
        uv = torch.stack(torch.meshgrid(torch.arange(4.0, W - 4), torch.arange(4.0, H - 4),
                                        indexing="xy"), -1).reshape(-1, 2)
        o, d = pixel_rays(uv, K, matrix_to_pose7(T))
        D = plane_depth()[uv[:, 1].long(), uv[:, 0].long()]
        with torch.no_grad():
            out = render_rays(f, o, d, D, cfg)
        errs[mode] = float((out["depth"] - D).abs().median())
    assert errs["projective"] < 0.02 < errs["zero"]
    assert errs["projective"] < 0.25 * errs["zero"]


def test_unseen_band_corners_settle_in_a_later_frame_within_the_window(shipped):
    cfg = cfg_with(band_init="projective", band_init_window=2)
    f = shipped_field(cfg)
    f.integrate(plane_depth(), K, shifted(0.3), shipped, cfg)
    vol = f.volume
    pending = torch.nonzero(~vol.settled).squeeze(1)
    pts = unpack_keys(vol.keys[pending]).double() * vol.voxel_size
    T2 = shifted(0.42)  # overlapping view, moved along the wall
    _, seen2 = projective_tsdf(pts, plane_depth(), T2)
    assert seen2.any()
    f.integrate(plane_depth(), K, T2, shipped, cfg)
    assert vol.settled[pending[seen2]].all()
    n1 = int(vol.marks[1])  # the rows before the second integration: the first frame's
    assert vol.marks[0] == 0 and n1 > int(pending.max())


def test_band_init_window_bounds_the_rows_checked(shipped):
    """Corners of the first frame that a later frame sees are settled when they are within the
    window of integrations, and left as they are when two other frames came in between."""
    out = {}
    for window in (2, 5):
        cfg = cfg_with(band_init="projective", band_init_window=window)
        f = shipped_field(cfg)
        f.integrate(plane_depth(), K, shifted(0.3), shipped, cfg)
        n0 = f.volume.num_corners
        for x in (1.5, 2.7):  # elsewhere on the wall: no overlap with the first frame's band
            f.integrate(plane_depth(), K, shifted(x), shipped, cfg)
        pending = torch.nonzero(~f.volume.settled[:n0]).squeeze(1)
        before = f.volume.embeddings[pending].detach().clone()
        f.integrate(plane_depth(), K, shifted(0.42), shipped, cfg)
        assert f.volume.marks.numel() == min(window, 4)
        out[window] = (f.volume.settled[pending], f.volume.embeddings[pending].detach(), before)
    settled5, emb5, before5 = out[5]
    assert settled5.any()
    settled2, emb2, before2 = out[2]
    assert not settled2.any() and torch.equal(emb2, before2)
    assert not torch.equal(emb5, before5)


def test_zero_band_init_leaves_band_corners_at_zero(shipped):
    cfg = cfg_with(band_init="zero")
    f = shipped_field(cfg)
    f.integrate(plane_depth(), K, shifted(0.3), shipped, cfg)
    vol = f.volume
    band = vol.weights <= 0
    assert band.any() and (vol.embeddings[band] == 0).all()
    assert torch.equal(vol.settled, ~band) and vol.marks.numel() == 0


def test_settled_and_marks_round_trip_and_old_states_load(shipped):
    cfg = cfg_with(band_init="projective")
    f = shipped_field(cfg)
    f.integrate(plane_depth(), K, shifted(0.3), shipped, cfg)
    buf = io.BytesIO()
    torch.save(f.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    g = SceneField(cfg)
    g.load_state_dict(state)
    assert torch.equal(g.volume.settled, f.volume.settled)
    assert torch.equal(g.volume.marks, f.volume.marks)
    old = {k: v for k, v in state.items() if not k.endswith(("settled", "marks"))}
    h = SceneField(cfg)
    h.load_state_dict(old)
    assert torch.equal(h.volume.settled, f.volume.weights > 0) and h.volume.marks.numel() == 0


def test_observed_sample_keeps_pixels_on_the_encoded_map(shipped):
    cfg = cfg_with(band_init="projective")
    f = shipped_field(cfg)
    f.integrate(plane_depth(), K, shifted(0.3), shipped, cfg)
    depth = plane_depth()
    sampler = PixelSampler(depth, 0.1, 10.0)
    start = matrix_to_pose7(shifted(0.6))  # half of this view is outside the first frame's
    uv = observed_sample(f.volume, sampler, 256, torch.Generator().manual_seed(0), depth, K,
                         start)
    assert 0 < uv.shape[0] <= 256
    o, d = pixel_rays(uv.float(), K, start)
    pts = o + depth[uv[:, 1], uv[:, 0]][:, None] * d
    assert f.volume.encoded(pts).all()
    # draws of the same generator: the pixels are the first observed ones of the 4 n drawn
    cand = sampler.sample(1024, torch.Generator().manual_seed(0))
    o, d = pixel_rays(cand.float(), K, start)
    keep = f.volume.encoded(o + depth[cand[:, 1], cand[:, 0]][:, None] * d)
    assert 0 < int(keep.sum()) < 1024
    assert torch.equal(uv, cand[keep][:256])
    # nowhere near the map: the first n drawn
    far = matrix_to_pose7(shifted(5.0))
    uv = observed_sample(f.volume, sampler, 64, torch.Generator().manual_seed(1), depth, K, far)
    assert torch.equal(uv, sampler.sample(256, torch.Generator().manual_seed(1))[:64])


def test_trust_region_moves_the_pose_back_to_the_radius():
    start = matrix_to_pose7(shifted(0.3))
    R = torch.tensor([[math.cos(0.01), -math.sin(0.01), 0.0], [math.sin(0.01), math.cos(0.01), 0.0],
                      [0.0, 0.0, 1.0]])
    T = shifted(0.31)
    T[:3, :3] = R
    pose = matrix_to_pose7(T)  # 1 cm and 0.573 deg away
    assert torch.equal(trust_region(start, pose, 0.02, 1.0), pose)  # inside: unchanged
    out = trust_region(start, pose, 0.005, 1.0)  # the distance binds: half way
    m, deg = pose_jump(start, out)
    assert m == pytest.approx(0.005, rel=1e-4) and deg == pytest.approx(0.2865, rel=2e-3)
    out = trust_region(start, pose, 1.0, 0.1)  # the angle binds
    m, deg = pose_jump(start, out)
    assert deg == pytest.approx(0.1, rel=2e-3) and m == pytest.approx(0.01 * 0.1 / 0.5730,
                                                                      rel=2e-3)
    assert torch.allclose(pose7_to_matrix(out)[:3, 3],
                          pose7_to_matrix(start)[:3, 3] + torch.tensor([0.01, 0, 0]) * m / 0.01,
                          atol=1e-6)
