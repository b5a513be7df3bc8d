"""Point-encoder pretraining: procedural views, a tiny run's loss goes down, seeded runs repeat
bit for bit, and the CLI writes weights that load."""

import json
from dataclasses import replace

import pytest
import torch

from pipeline.recipes import PRETRAIN_RECIPE, load_pretrain_recipe
from spslam.encoder import PointEncoder, load_encoder, save_encoder, seeded_init_
from spslam.field import geometry_decoder
from spslam.hashing import sha256_file
from spslam.pretrain import PretrainConfig, _step, interpolate_codes, make_view, pretrain
from spslam.shapes import crop_intrinsics, random_shape, render_depth
from spslam.volume import CORNER_OFFSETS, pack_coords, point_voxels
from tests.helpers import assert_one_line_error, run_cli

TINY = PretrainConfig(steps=12, views_per_step=2, width=32, height=24, val_views=4, val_every=4,
                      threads=1, lr=3e-3)


def test_views_are_labelled_in_the_voxels_of_their_points():
    gen = torch.Generator().manual_seed(0)
    views = [make_view(TINY, gen) for _ in range(6)]
    assert sum(v.points.shape[0] > 0 for v in views) >= 4
    for v in views:
        assert v.points.shape == v.normals.shape and v.points.dtype == torch.float32
        assert v.queries.shape == (v.targets.shape[0], 3) and (v.targets.abs() <= 1).all()
        if v.points.shape[0]:
            assert torch.allclose(v.normals.norm(dim=-1), torch.ones(v.normals.shape[0]), atol=1e-4)
            vox = torch.unique(pack_coords(point_voxels(v.points, TINY.voxel_size)[0]))
            assert v.queries.shape[0] == TINY.queries_per_voxel * vox.numel()
            qv = pack_coords(point_voxels(v.queries, TINY.voxel_size)[0])
            assert torch.isin(qv, vox).all()  # every query lies in a voxel that holds a point
            # voxels of surface points: most queries are inside the truncation band
            assert float((v.targets.abs() < 1).float().mean()) > 0.5


def test_interpolate_codes_known_values():
    keys = pack_coords(CORNER_OFFSETS.long() + torch.tensor([2, -1, 0]))
    order = torch.argsort(keys)
    keys, codes = keys[order], torch.arange(16.0).reshape(8, 2)[order]
    vs = 0.04
    origin = int((CORNER_OFFSETS.abs().sum(1) == 0).nonzero()[0])
    at = interpolate_codes(keys, codes, (torch.tensor([[2.0, -1.0, 0.0]]) + 1e-6) * vs, vs)
    assert torch.allclose(at, torch.arange(16.0).reshape(8, 2)[origin:origin + 1], atol=1e-3)
    centre = interpolate_codes(keys, codes, torch.tensor([[2.5, -0.5, 0.5]]) * vs, vs)
    assert torch.allclose(centre, torch.arange(16.0).reshape(8, 2).mean(0, keepdim=True))
    # a query in a voxel with no encoded corner decodes from zero codes
    far = interpolate_codes(keys, codes, torch.tensor([[20.5, 0.5, 0.5]]) * vs, vs)
    assert torch.equal(far, torch.zeros(1, 2))


def test_render_depth_of_a_known_sphere():
    K = crop_intrinsics(16, 12, 10.0)
    T = torch.eye(4, dtype=torch.float64)
    T[2, 3] = -2.0  # camera 2 m in front of the origin, looking along +z

    def sphere(p: torch.Tensor) -> torch.Tensor:
        return p.norm(dim=-1) - 0.5

    depth, cos = render_depth(sphere, K, T, 16, 12)
    hit = depth > 0
    assert 0 < int(hit.sum()) < depth.numel() and not bool(hit[0, 0])
    v, u = torch.nonzero(hit, as_tuple=True)
    z = depth[v, u]
    p = torch.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z - 2.0], dim=-1)
    assert torch.allclose(p.norm(dim=-1), torch.full_like(z, 0.5), atol=1e-3)
    assert float(depth[5:7, 7:9].min()) > 1.5 - 1e-3 and (cos[5:7, 7:9] > 0.9).all()
    f, _ = random_shape(torch.Generator().manual_seed(3))
    assert f(torch.zeros(4, 3, dtype=torch.float64)).shape == (4,)


def test_tiny_run_loss_goes_down():
    cfg = replace(TINY, steps=30, val_every=10, lr=1e-2)
    res = pretrain(cfg)
    assert len(res.train_loss) == cfg.steps and res.val_steps == [0, 10, 20, 30]
    assert res.val_l1[-1] < 0.95 * res.val_l1[0]  # fresh shapes every step: held-out views
    assert all(t >= l1 for t, l1 in zip(res.val_total, res.val_l1, strict=True))


def test_fixed_batch_is_fitted():
    gen = torch.Generator().manual_seed(5)
    batch = [v for v in (make_view(TINY, gen) for _ in range(4)) if v.points.shape[0]]
    enc = seeded_init_(PointEncoder(), 0)
    dec = seeded_init_(geometry_decoder(8, 32, 2, "none"), 1)
    opt = torch.optim.Adam(list(enc.parameters()) + list(dec.parameters()), lr=3e-3)
    losses = [_step(batch, enc, dec, opt, TINY) for _ in range(50)]
    assert losses[-1] < 0.7 * losses[0]


def test_same_seed_same_weights_other_seed_differs(tmp_path):
    cfg = replace(TINY, steps=3, val_every=3)
    before = (torch.get_num_threads(), torch.are_deterministic_algorithms_enabled())
    a, b, c = pretrain(cfg), pretrain(cfg), pretrain(replace(cfg, seed=1))
    assert (torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()) == before
    for (k, va), vb in zip(a.encoder.state_dict().items(), b.encoder.state_dict().values(),
                           strict=True):
        assert torch.equal(va, vb), k
    assert a.val_l1 == b.val_l1
    assert not torch.equal(a.encoder.net[0].weight, c.encoder.net[0].weight)
    ha = save_encoder(tmp_path / "a.pt", a.encoder, {"seed": 0})
    hb = save_encoder(tmp_path / "sub" / "b.pt", b.encoder, {"seed": 0})
    assert ha == hb == sha256_file(tmp_path / "a.pt")


def test_pretrain_recipe_is_the_default_config():
    assert load_pretrain_recipe() == PretrainConfig()
    assert load_pretrain_recipe(PRETRAIN_RECIPE, ["steps=3"]).steps == 3


def test_cli_writes_loadable_weights_and_curves(tmp_path, capsys):
    recipe = tmp_path / "tiny.yaml"
    recipe.write_text("steps: 2\nviews_per_step: 1\nwidth: 24\nheight: 16\nval_views: 2\n"
                      "val_every: 1\nthreads: 1\n")
    out = tmp_path / "enc" / "w.pt"
    code, stdout, err = run_cli(capsys, "pretrain-encoder", "--out", out, "--recipe", recipe)
    assert code == 0, err
    rec = json.loads((tmp_path / "enc" / "w.json").read_text())
    assert rec["sha256"] == sha256_file(out) and rec["config"]["steps"] == 2
    assert rec["seed"] == 0 and len(rec["val_l1"]) == 3
    assert (tmp_path / "enc" / "w_loss.png").stat().st_size > 0
    assert len(json.loads((tmp_path / "enc" / "w_loss.json").read_text())["train_loss"]) == 2
    load_encoder(str(out), 0)
    assert "sha256" in stdout


@pytest.mark.parametrize("args, needle", [
    (["--set", "stepz=3"], "stepz"),
    (["--recipe", "missing.yaml"], "missing.yaml"),
])
def test_cli_bad_recipe_is_one_line(tmp_path, capsys, args, needle):
    code, _, err = run_cli(capsys, "pretrain-encoder", "--out", tmp_path / "w.pt", *args)
    assert_one_line_error(code, err, needle)
