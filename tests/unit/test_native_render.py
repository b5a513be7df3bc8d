"""The fused renderer (spslam.native.render_loss) against the torch code it replaces
(render_rays + total_loss, autograd): the loss and its gradients w.r.t. the rays to float
rounding in float32 and float64, for the default decoders and other depths and widths, rays that
miss the map, every colour threshold; the same bits for any thread split; where it does not
apply; and tracking with it equal to tracking without."""

import dataclasses

import pytest
import torch

from spslam import native
from spslam.config import Config, DecoderConfig, RenderConfig
from spslam.field import SceneField
from spslam.geometry import pixel_rays
from spslam.losses import ray_losses, total_loss
from spslam.mapping import JointOptimisation
from spslam.render import ray_samples, render_rays
from spslam.selection import select_frames
from spslam.tracking import frozen, track_frame
from spslam.volume import dilate_keys, pack_coords
from tests.unit.test_refine import _setup, slam_pass, stored_frame

pytestmark = pytest.mark.skipif(not native.available(),
                                reason="the C kernels could not be compiled here")

K = torch.tensor([[40.0, 0.0, 24.0], [0.0, 40.0, 18.0], [0.0, 0.0, 1.0]])


def _field(dtype=torch.float64, hidden=32, layers=2, seed=0) -> SceneField:
    """A field with a band of corners around the plane z = 1 (x, y in [-0.6, 0.6]), random
    embeddings, planes and decoders, and a hole in the band (rays through it miss the map)."""
    cfg = Config(decoder=DecoderConfig(hidden=hidden, layers=layers))
    field = SceneField(cfg, "cpu", dtype)
    g = torch.Generator().manual_seed(seed)
    ij = torch.stack(torch.meshgrid(torch.arange(-15, 15), torch.arange(-15, 15), indexing="ij"),
                     -1).reshape(-1, 2)
    ij = ij[~((ij[:, 0] > 4) & (ij[:, 1] > 4))]  # the hole
    ijk = torch.cat([ij, torch.full_like(ij[:, :1], 25)], dim=1)  # z = 1.0 at 4 cm voxels
    field.volume.allocate(dilate_keys(pack_coords(ijk), 2))
    field.triplane.ensure_covers(torch.tensor([-0.8, -0.8, 0.7]), torch.tensor([0.8, 0.8, 1.3]))
    with torch.no_grad():
        field.volume.embeddings.copy_(torch.randn(field.volume.embeddings.shape, generator=g,
                                                  dtype=dtype))
        field.triplane.features.copy_(0.3 * torch.randn(field.triplane.features.shape,
                                                        generator=g, dtype=dtype))
        for p in list(field.geo_decoder.parameters()) + list(field.color_decoder.parameters()):
            p.copy_(torch.randn(p.shape, generator=g, dtype=dtype) / p.shape[-1] ** 0.5)
    return field


def _rays(n=300, dtype=torch.float64, seed=1):
    """Rays of a camera 1 m in front of the plane, turned a little, with observed depths near
    the surface (some beyond the band, a few a long way off) and colours."""
    g = torch.Generator().manual_seed(seed)
    uv = torch.stack([torch.randint(0, 48, (n,), generator=g),
                      torch.randint(0, 36, (n,), generator=g)], -1)
    pose = torch.tensor([0.02, -0.01, 0.0, 0.03, -0.02, 0.01, 1.0], dtype=dtype)
    pose = torch.cat([pose[:3], pose[3:] / pose[3:].norm()])
    depth = 1.0 + 0.05 * torch.randn(n, generator=g, dtype=dtype)
    depth[:10] = 2.5
    rgb = torch.rand(n, 3, generator=g, dtype=dtype)
    return uv, pose, depth, rgb


def _torch_loss(field, origins, dirs, z, depth, rgb, cfg):
    out = render_rays(field, origins, dirs, depth, cfg, z=z)
    return total_loss(out, rgb, depth, cfg.loss, cfg.volume.truncation)[0]


def _fused_loss(tab, origins, dirs, z, depth, rgb, cfg):
    lw = cfg.loss
    return native.render_loss(tab, origins, dirs, z, depth, rgb, cfg.volume.truncation,
                              cfg.render.color_min_weight,
                              (lw.rgb, lw.depth, lw.sdf, lw.free_space))


def _both(field, cfg, dtype, seed=1):
    uv, pose, depth, rgb = _rays(dtype=dtype, seed=seed)
    z = ray_samples(depth, cfg, torch.Generator().manual_seed(seed))
    res = []
    with frozen(field):
        tab = field.render_tables()
        assert tab is not None
        for fn, arg in ((_torch_loss, field), (_fused_loss, tab)):
            p = pose.clone().requires_grad_(True)
            origins, dirs = pixel_rays(uv.to(dtype), K.to(dtype), p)
            o, d = origins.detach().requires_grad_(True), dirs.detach().requires_grad_(True)
            loss = fn(arg, o, d, z, depth, rgb, cfg)
            g_o, g_d = torch.autograd.grad(loss, [o, d])
            res.append((loss.detach(), g_o, g_d))
    return res


@pytest.mark.parametrize("hidden,layers", [(32, 2), (16, 1), (32, 3), (24, 4)])
def test_loss_and_ray_gradients_equal_the_torch_code_float64(hidden, layers):
    field = _field(torch.float64, hidden, layers)
    (l0, o0, d0), (l1, o1, d1) = _both(field, field.cfg, torch.float64)
    assert l0 > 0
    assert torch.isclose(l1, l0, rtol=1e-10, atol=0)
    assert torch.allclose(o1, o0, rtol=1e-8, atol=1e-12)
    assert torch.allclose(d1, d0, rtol=1e-8, atol=1e-12)
    assert (o0.abs().sum(1) > 0).sum() > 100  # most rays reach the map and carry a gradient


def test_float32_agrees_to_rounding():
    field = _field(torch.float32)
    (l0, o0, d0), (l1, o1, d1) = _both(field, field.cfg, torch.float32)
    assert torch.isclose(l1, l0, rtol=1e-5, atol=0)
    scale = o0.abs().max()
    assert (o1 - o0).abs().max() < 1e-4 * scale
    assert (d1 - d0).abs().max() < 1e-4 * d0.abs().max()


@pytest.mark.parametrize("cmin", [0.0, 1e-2])
def test_every_colour_threshold(cmin):
    field = _field(torch.float64)
    cfg = dataclasses.replace(field.cfg, render=RenderConfig(color_min_weight=cmin))
    (l0, o0, d0), (l1, o1, d1) = _both(field, cfg, torch.float64)
    assert torch.isclose(l1, l0, rtol=1e-10, atol=0)
    assert torch.allclose(o1, o0, rtol=1e-8, atol=1e-12)
    assert torch.allclose(d1, d0, rtol=1e-8, atol=1e-12)


def test_rays_that_miss_the_map_and_no_rays():
    field = _field(torch.float64)
    cfg = field.cfg
    n = 5
    origins = torch.zeros(n, 3, dtype=torch.float64, requires_grad=True)
    dirs = torch.tensor([[0.0, 0.0, -1.0]] * n, dtype=torch.float64, requires_grad=True)
    depth = torch.full((n,), 1.0, dtype=torch.float64)
    rgb = torch.full((n, 3), 0.5, dtype=torch.float64)
    z = ray_samples(depth, cfg)
    with frozen(field):
        tab = field.render_tables()
        fused = _fused_loss(tab, origins, dirs, z, depth, rgb, cfg)
        ref = _torch_loss(field, origins, dirs, z, depth, rgb, cfg)
        assert torch.isclose(fused, ref, rtol=1e-12)
        # t = 1 everywhere: only the colour (the xy plane covers the rays) carries a gradient
        got = torch.autograd.grad(fused, [origins, dirs])
        want = torch.autograd.grad(ref, [origins, dirs])
        for a, b in zip(got, want, strict=True):
            assert torch.allclose(a, b, rtol=1e-10, atol=1e-14)
            assert (a[:, 2] == 0).all()  # the planes xz, yz are not reached
        empty = _fused_loss(tab, origins[:0], dirs[:0], z[:0], depth[:0], rgb[:0], cfg)
        assert float(empty.detach()) == 0.0


def test_same_bits_for_any_thread_split():
    field = _field(torch.float32)
    cfg = field.cfg
    uv, pose, depth, rgb = _rays(n=2000, dtype=torch.float32)
    z = ray_samples(depth, cfg, torch.Generator().manual_seed(0))
    origins, dirs = pixel_rays(uv.float(), K, pose)
    threads = torch.get_num_threads()
    out = []
    with frozen(field):
        tab = field.render_tables()
        try:
            for n in (1, 2, 3):
                torch.set_num_threads(n)
                o, d = origins.clone().requires_grad_(True), dirs.clone().requires_grad_(True)
                loss = _fused_loss(tab, o, d, z, depth, rgb, cfg)
                out.append((loss.detach(), *torch.autograd.grad(loss, [o, d])))
        finally:
            torch.set_num_threads(threads)
    for other in out[1:]:
        for a, b in zip(out[0], other, strict=True):
            assert torch.equal(a, b)


def test_seconds_split_is_reported():
    field = _field(torch.float32)
    cfg = field.cfg
    uv, pose, depth, rgb = _rays(dtype=torch.float32)
    z = ray_samples(depth, cfg)
    origins, dirs = pixel_rays(uv.float(), K, pose.requires_grad_(True))
    seconds: list[float] = []
    with frozen(field):
        lw = cfg.loss
        native.render_loss(field.render_tables(), origins, dirs, z, depth, rgb,
                           cfg.volume.truncation, cfg.render.color_min_weight,
                           (lw.rgb, lw.depth, lw.sdf, lw.free_space), seconds)
    assert len(seconds) == 2 and seconds[0] > 0 and seconds[1] > 0


def test_where_it_does_not_apply(monkeypatch):
    import spslam.gather as gather

    field = _field(torch.float32)
    assert field.render_tables() is not None
    with native.use(False):
        assert field.render_tables() is None
    monkeypatch.setattr(gather, "SYNC_FREE", True)
    assert field.render_tables() is None
    monkeypatch.setattr(gather, "SYNC_FREE", None)
    world = SceneField(Config(decoder=DecoderConfig(point_input="world")), "cpu")
    assert world.render_tables() is None
    empty = SceneField(Config(), "cpu")
    assert empty.render_tables() is None  # no voxels yet


@pytest.fixture(scope="module")
def slammed(tmp_path_factory):
    return slam_pass(tmp_path_factory)


def _count_calls(monkeypatch, name: str) -> list:
    """Replace ``spslam.native.<name>`` by a wrapper that appends to the returned list."""
    calls: list = []
    real = getattr(native, name)

    def counted(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(native, name, counted)
    return calls


def test_tracking_with_and_without_the_fused_renderer(slammed, monkeypatch):
    calls = _count_calls(monkeypatch, "render_loss")
    out, used = {}, {}
    for fused in (False, True):
        cfg, K6, slam = _setup(slammed, [f"render.fused={str(fused).lower()}"])
        colour, depth = stored_frame(slam, slam.num_frames - 1)
        init = slam.poses[slam.num_frames - 1].clone()
        calls.clear()
        out[fused] = track_frame(slam.field, colour, depth, K6, init, cfg,
                                 torch.Generator().manual_seed(3), iters=5)
        used[fused] = len(calls)
    assert used == {False: 0, True: 5}
    assert len(out[True].losses) == 5
    assert out[True].losses == pytest.approx(out[False].losses, rel=1e-5)
    assert torch.allclose(out[True].pose, out[False].pose, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ray_losses_are_each_rays_share_of_the_loss_in_both_codes(dtype):
    field = _field(dtype)
    cfg = field.cfg
    uv, pose, depth, rgb = _rays(dtype=dtype)
    z = ray_samples(depth, cfg, torch.Generator().manual_seed(1))
    origins, dirs = pixel_rays(uv.to(dtype), K.to(dtype), pose)
    lw = cfg.loss
    with frozen(field), torch.no_grad():
        out = render_rays(field, origins, dirs, depth, cfg, z=z)
        want = ray_losses(out, rgb, depth, cfg.loss, cfg.volume.truncation)
        total = total_loss(out, rgb, depth, cfg.loss, cfg.volume.truncation)[0]
        tab = field.render_tables()
        got = native.ray_losses(tab, origins, dirs, z, depth, rgb, cfg.volume.truncation,
                                cfg.render.color_min_weight,
                                (lw.rgb, lw.depth, lw.sdf, lw.free_space))
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    assert want.shape == (uv.shape[0],) and (want > 0).all()
    assert torch.isclose(want.mean(), total, rtol=tol)
    assert torch.allclose(got, want, rtol=tol, atol=tol * float(want.max()))
    assert float(want.max()) > 2 * float(want.min())  # per ray, not one value repeated


def test_tracking_leaves_out_the_outlier_rays_in_both_codes(slammed, monkeypatch):
    """With tracking.outlier_ratio the rays far above the median loss at the start are dropped
    before the first step, the same ones with and without the fused renderer; 0 keeps all."""
    drawn: dict = {}
    real = native.render_loss

    def spy(tab, origins, *a, **k):
        drawn.setdefault("n", []).append(origins.shape[0])
        return real(tab, origins, *a, **k)

    monkeypatch.setattr(native, "render_loss", spy)
    out = {}
    for fused, ratio in ((True, 0), (True, 1.5), (False, 1.5)):
        cfg, K6, slam = _setup(slammed, [f"render.fused={str(fused).lower()}",
                                         f"tracking.outlier_ratio={ratio}"])
        colour, depth = stored_frame(slam, slam.num_frames - 1)
        init = slam.poses[slam.num_frames - 1].clone()
        init[:3] += torch.tensor([0.01, -0.01, 0.0], dtype=init.dtype)
        drawn.clear()
        out[(fused, ratio)] = track_frame(slam.field, colour, depth, K6, init, cfg,
                                          torch.Generator().manual_seed(3), iters=4)
        if fused:
            out[(fused, ratio, "rays")] = drawn["n"]
    all_rays = out[(True, 0, "rays")]
    kept = out[(True, 1.5, "rays")]
    assert len(set(all_rays)) == 1 and len(set(kept)) == 1  # the same rays every iteration
    assert all_rays[0] // 2 <= kept[0] < all_rays[0]
    assert out[(False, 1.5)].losses == pytest.approx(out[(True, 1.5)].losses, rel=1e-4)
    assert out[(True, 1.5)].losses[0] < out[(True, 0)].losses[0]


def _mapping_grads(slammed, fused: bool, extra=()):
    cfg, K6, slam = _setup(slammed, [f"render.fused_mapping={str(fused).lower()}", *extra])
    n = slam.num_frames
    ids = select_frames(n - 1, slam.covisibility(n - 1).cpu(), cfg.mapping, slam.gen)
    joint = JointOptimisation(slam.field, slam.poses, ids, slam.pixeldb, K6, cfg,
                              cfg.mapping.pixels, cfg.mapping.lr)
    loss = joint.iteration(torch.Generator().manual_seed(0))
    names = [g["name"] for g in joint.optimizer.param_groups for _ in g["params"]]
    grads = [p.grad.clone() for g in joint.optimizer.param_groups for p in g["params"]]
    return loss, names, grads


@pytest.mark.parametrize("threads", [1, 2])
def test_mapping_gradients_equal_the_torch_code(slammed, threads, monkeypatch):
    calls = _count_calls(monkeypatch, "render_grads")
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        l0, names, g0 = _mapping_grads(slammed, False)
        assert not calls
        l1, _, g1 = _mapping_grads(slammed, True)
        assert len(calls) == 1
    finally:
        torch.set_num_threads(old)
    assert torch.isclose(l1, l0, rtol=1e-5, atol=0)
    assert "poses" in names
    for name, a, b in zip(names, g0, g1, strict=True):
        assert a.shape == b.shape and torch.isfinite(b).all()
        scale = float(a.abs().max())
        assert scale > 0, name  # every group is reached
        assert float((a - b).abs().max()) <= 2e-4 * scale, name


def test_mapping_gradients_same_bits_for_any_thread_count(slammed):
    old = torch.get_num_threads()
    out = []
    try:
        for n in (1, 2, 3):
            torch.set_num_threads(n)
            out.append(_mapping_grads(slammed, True))
    finally:
        torch.set_num_threads(old)
    for loss, _, grads in out[1:]:
        assert torch.equal(loss, out[0][0])
        for a, b in zip(grads, out[0][2], strict=True):
            assert torch.equal(a, b)


def test_mapping_without_pose_optimisation(slammed):
    cfg, K6, slam = _setup(slammed, ["render.fused_mapping=true"])
    ids = torch.tensor([1, 2, 3])
    joint = JointOptimisation(slam.field, slam.poses, ids, slam.pixeldb, K6, cfg,
                              cfg.mapping.pixels, cfg.mapping.lr, optimise_poses=False)
    assert joint.pose_param is None
    loss = joint.iteration(torch.Generator().manual_seed(0))
    assert loss is not None and torch.isfinite(loss)
    assert float(slam.field.volume.embeddings.grad.abs().sum()) > 0
