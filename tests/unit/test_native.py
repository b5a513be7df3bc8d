"""The fused CPU kernels (spslam.native) against the torch code they replace: values and
gradients to float rounding, float64 gradchecks, the same bits for any thread split, and the
build cache."""

import ctypes
import subprocess

import pytest
import torch
from torch.autograd import gradcheck

from spslam import native
from spslam.triplane import Triplane
from spslam.volume import SparseVolume, dilate_keys, pack_coords

pytestmark = pytest.mark.skipif(not native.available(),
                                reason="the C kernels could not be compiled here")


def _volume(dtype=torch.float32) -> SparseVolume:
    """A volume with a band of corners around a tilted plane, random embeddings."""
    g = torch.Generator().manual_seed(0)
    vol = SparseVolume(0.04, 8, dtype=dtype)
    xy = torch.stack(torch.meshgrid(torch.arange(-6, 6), torch.arange(-5, 7), indexing="ij"),
                     -1).reshape(-1, 2)
    ijk = torch.cat([xy, (xy[:, :1] // 3) + 10], dim=1)
    vol.allocate(dilate_keys(pack_coords(ijk), 1))
    with torch.no_grad():
        vol.embeddings.copy_(torch.randn(vol.embeddings.shape, generator=g, dtype=dtype))
    return vol


def _points(n: int, dtype=torch.float32) -> torch.Tensor:
    """Points around the volume's band, most of them inside, a few not finite or far away."""
    g = torch.Generator().manual_seed(1)
    p = torch.rand(n, 3, generator=g, dtype=dtype) * torch.tensor([0.5, 0.5, 0.12], dtype=dtype)
    p = p + torch.tensor([-0.25, -0.22, 0.34], dtype=dtype)
    p[0] = float("nan")
    p[1, 2] = float("inf")
    p[2] = 1e9
    p[3] = -1e9
    p[4] = torch.tensor([-0.04, -0.04, 0.4], dtype=dtype)  # on a voxel face: floor exact
    return p


def _query(vol: SparseVolume, p: torch.Tensor, fused: bool):
    p = p.clone().requires_grad_(True)
    vol.zero_grad(set_to_none=True)
    with native.use(fused):
        feat, idx, valid = vol.query_valid(p)
        w = torch.arange(feat.numel(), dtype=feat.dtype).reshape(feat.shape).sin()
        (feat * w).sum().backward()
    assert vol.embeddings.grad is not None
    return feat.detach(), idx, valid, p.grad, vol.embeddings.grad.clone()


def test_voxel_find_equals_the_block_index():
    vol = _volume()
    p = _points(5000)
    with native.use(False):
        _, idx_ref, valid_ref = vol.query_valid(p)
    pos = vol._voxel_index().find_points(p, vol.voxel_size)
    assert torch.equal(pos >= 0, valid_ref)
    assert valid_ref.any() and not valid_ref.all()
    assert (pos[:4] == -1).all()  # not finite, far away


def test_volume_query_and_gradients_equal_the_torch_path():
    vol = _volume()
    p = _points(5000)
    feat, idx, valid, gp, ge = _query(vol, p, True)
    feat_r, idx_r, valid_r, gp_r, ge_r = _query(vol, p, False)
    assert torch.equal(idx, idx_r) and torch.equal(valid, valid_r)
    assert torch.allclose(feat, feat_r, rtol=1e-5, atol=1e-6)
    assert torch.allclose(gp, gp_r, rtol=1e-4, atol=1e-4)
    assert torch.allclose(ge, ge_r, rtol=1e-5, atol=1e-6)
    assert ge.abs().sum() > 0 and gp[idx].abs().sum() > 0
    assert (gp[~valid] == 0).all()


def test_voxel_find_along_rays_equals_the_block_index():
    """Consecutive samples of a ray share a block (the search remembers the last one), then
    cross into the next, leave the band and come back."""
    vol = _volume()
    t = torch.linspace(0.0, 1.0, 400)[:, None]
    ends = torch.tensor([[[-0.3, -0.25, 0.2], [0.3, 0.3, 0.6]],
                         [[0.25, -0.2, 0.5], [-0.25, 0.25, 0.3]],
                         [[0.0, 0.0, 0.0], [0.0, 0.05, 0.8]]])
    p = torch.cat([a + t * (b - a) for a, b in ends])
    with native.use(False):
        _, _, valid_ref = vol.query_valid(p)
    pos = vol._voxel_index().find_points(p, vol.voxel_size)
    assert torch.equal(pos >= 0, valid_ref)
    assert valid_ref.sum() > 50 and (~valid_ref).sum() > 50


@pytest.mark.parametrize("need", ["points", "table"])
def test_one_sided_gradients_equal_the_torch_path(need):
    """Tracking differentiates the points only (a frozen field), a fixed-pose mapping the tables
    only; each equals the torch path's gradient."""
    vol, tp = _volume(), _triplane()
    p = _points(5000)
    p[4] = p[5]  # on a plane vertex grid_sample's one-sided derivative is another choice
    out = []
    for fused in (True, False):
        q = p.clone().requires_grad_(need == "points")
        vol.embeddings.requires_grad_(need == "table")
        tp.features.requires_grad_(need == "table")
        vol.embeddings.grad, tp.features.grad = None, None
        with native.use(fused):
            feat, idx, _ = vol.query_valid(q)
            col = tp.query(q)
            (feat.sin().sum() + (col * col).sum()).backward()
        out.append(q.grad if need == "points" else
                   torch.cat([vol.embeddings.grad.reshape(-1), tp.features.grad.reshape(-1)]))
    vol.embeddings.requires_grad_(True)
    tp.features.requires_grad_(True)
    assert out[0].abs().sum() > 0
    # float32 rounding of sums whose terms reach the gradient's largest magnitude
    assert torch.allclose(out[0], out[1], rtol=1e-4, atol=1e-5 * float(out[1].abs().max()))


def test_volume_gradcheck_float64():
    vol = _volume(torch.float64)
    p = _points(40, torch.float64)[5:]  # finite points; gradcheck perturbs them by 1e-6
    with native.use(True):
        _, idx, _ = vol.query_valid(p)
        p = p[idx[:12]].detach().requires_grad_(True)
        emb = vol.embeddings.detach().clone().requires_grad_(True)
        vox = vol._voxel_index()
        pos = vox.find_points(p, vol.voxel_size)

        def f(e, x):
            return native.trilerp(e, x, vox.rows, pos, vol.voxel_size)

        assert gradcheck(f, (emb, p))


def _triplane(dtype=torch.float32) -> Triplane:
    tp = Triplane(0.04, 6, init_std=1.0, seed=2, dtype=dtype)
    tp.ensure_covers(torch.tensor([-0.2, 0.0, 0.3]), torch.tensor([0.3, 0.2, 0.7]))
    return tp


def test_triplane_gradcheck_float64():
    tp = _triplane(torch.float64)
    g = torch.Generator().manual_seed(3)
    p = (torch.rand(10, 3, generator=g, dtype=torch.float64) * 0.5
         + torch.tensor([-0.25, -0.05, 0.25], dtype=torch.float64))  # some outside the box
    p.requires_grad_(True)
    feats = tp.features.detach().clone().requires_grad_(True)

    def f(x, pts):
        return native.triplane(x, pts, tp.origin, tp.size, tp.cell)

    assert gradcheck(f, (feats, p))


def test_non_finite_points_get_zero_features():
    tp = _triplane()
    p = torch.tensor([[0.0, float("nan"), 0.5], [float("inf"), 0.1, 0.5], [0.05, 0.1, 0.5]])
    with native.use(True):
        out = tp.query(p)
    with native.use(False):
        ref = tp.query(p)
    assert (out[:2] == 0).all() and (ref[:2] == 0).all()
    assert torch.allclose(out, ref, rtol=1e-5, atol=1e-6) and out[2].abs().sum() > 0


def test_same_bits_for_any_thread_split(monkeypatch):
    vol, tp = _volume(), _triplane()
    p = _points(20000)
    runs = []
    for threads, split in ((1, 10**9), (2, 1000), (3, 700)):
        monkeypatch.setattr(native, "_MIN_SPLIT", split)
        old = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            q = p.clone().requires_grad_(True)
            vol.embeddings.grad, tp.features.grad = None, None
            with native.use(True):
                feat, idx, _ = vol.query_valid(q)
                col = tp.query(q)
                (feat.sum() + (col * col).sum()).backward()
            runs.append((feat.detach(), col.detach(), q.grad, vol.embeddings.grad.clone(),
                         tp.features.grad.clone()))
        finally:
            torch.set_num_threads(old)
    for other in runs[1:]:
        assert all(torch.equal(a, b) for a, b in zip(runs[0], other, strict=True))


def test_usable_only_for_cpu_float_tensors():
    x = torch.zeros(2, 3)
    assert native.usable(x, x)
    assert not native.usable(x.long(), x.long())
    assert not native.usable(x, x.double())
    with native.use(False):
        assert not native.usable(x, x)


def test_build_is_cached_by_source(tmp_path, monkeypatch):
    monkeypatch.setenv("SPSLAM_NATIVE_DIR", str(tmp_path))
    src = native.source_bytes()
    lib = native._build(src)
    assert lib.is_file() and lib.parent == tmp_path
    mtime = lib.stat().st_mtime_ns
    assert native._build(src) == lib and lib.stat().st_mtime_ns == mtime
    assert [f.name for f in tmp_path.iterdir()] == [lib.name]  # no temporary left behind


def test_without_the_clones_the_build_falls_back_to_one_baseline_build(tmp_path, monkeypatch):
    """Where the x86-64-v3 clones do not compile (another architecture, an older compiler) the
    build is retried without them; that library computes what the cloned one does, to float
    rounding."""
    monkeypatch.setenv("SPSLAM_NATIVE_DIR", str(tmp_path))
    real, calls = subprocess.run, []

    def run(cmd, **kw):
        calls.append(cmd)
        if "-DSPSLAM_NO_CLONES" not in cmd:
            raise subprocess.CalledProcessError(1, cmd)
        return real(cmd, **kw)

    monkeypatch.setattr(native.subprocess, "run", run)
    lib = native._build(native.source_bytes())
    assert len(calls) == 2 and lib.is_file()
    assert [f.name for f in tmp_path.iterdir()] == [lib.name]
    vol, p = _volume(), _points(3000)
    want = _query(vol, p, True)
    monkeypatch.setitem(native._state, "lib", native._declare(ctypes.CDLL(str(lib))))
    got = _query(vol, p, True)
    assert torch.equal(got[1], want[1]) and torch.equal(got[2], want[2])
    for a, b in zip((got[0], got[3], got[4]), (want[0], want[3], want[4]), strict=True):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6)


def _lookups(dtype):
    """Both lookups' outputs and gradients (table and points), on points in and around them."""
    vol, tp = _volume(dtype), _triplane(dtype)
    feat, _, _, g_pts, g_emb = _query(vol, _points(3000, dtype), True)
    g = torch.Generator().manual_seed(5)
    p = (torch.rand(2000, 3, generator=g, dtype=dtype) * 0.5
         + torch.tensor([-0.25, -0.05, 0.25], dtype=dtype)).requires_grad_(True)
    feats = tp.features.detach().clone().requires_grad_(True)
    out = native.triplane(feats, p, tp.origin, tp.size, tp.cell)
    (out * torch.arange(out.numel(), dtype=dtype).reshape(out.shape).cos()).sum().backward()
    return feat, g_pts, g_emb, out.detach(), p.grad, feats.grad


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_lookups_vector_clones_give_the_baseline_builds_bits(tmp_path, monkeypatch, dtype):
    """The lookups' kernels run as an AVX2 clone where the CPU has it: wider vectors of the same
    multiplies and adds, no fused multiply-add, so the same bits as the baseline build."""
    monkeypatch.setenv("SPSLAM_NATIVE_DIR", str(tmp_path))
    real = subprocess.run

    def run(cmd, **kw):
        if "-DSPSLAM_NO_CLONES" not in cmd:
            raise subprocess.CalledProcessError(1, cmd)
        return real(cmd, **kw)

    want = _lookups(dtype)
    monkeypatch.setattr(native.subprocess, "run", run)
    lib = native._build(native.source_bytes())
    monkeypatch.setitem(native._state, "lib", native._declare(ctypes.CDLL(str(lib))))
    got = _lookups(dtype)
    for a, b in zip(got, want, strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_table_gradients_of_a_subset_by_index_equal_those_of_the_copied_rows(dtype):
    """Mapping's scatters read the points they need through an index list (no copy of the
    rows): the same bits as the scatter of the copied rows, for both tables."""
    vol, tp = _volume(dtype), _triplane(dtype)
    g = torch.Generator().manual_seed(7)
    p = _points(4000, dtype)
    vox = vol._voxel_index()
    pos = vox.find_points(p, vol.voxel_size)
    grad = torch.randn(p.shape[0], vol.embed_dim, generator=g, dtype=dtype)
    idx = torch.nonzero(pos >= 0).squeeze(1)
    assert 0 < idx.numel() < p.shape[0]
    want = native._table_grad("trilerp", vol.embeddings.detach(), vox.rows, pos[idx],
                              vol.voxel_size, p[idx].contiguous(), grad[idx].contiguous(),
                              split=False)
    got = native._table_grad("trilerp", vol.embeddings.detach(), vox.rows, pos, vol.voxel_size,
                             p, grad, split=False, idx=idx)
    assert torch.equal(got, want) and want.abs().sum() > 0
    q = (torch.rand(3000, 3, generator=g, dtype=dtype) * 0.5
         + torch.tensor([-0.25, -0.05, 0.25], dtype=dtype))
    gq = torch.randn(q.shape[0], tp.feat_dim, generator=g, dtype=dtype)
    sel = torch.nonzero(torch.rand(q.shape[0], generator=g) < 0.3).squeeze(1)
    feats = tp.features.detach()
    want = native._table_grad("triplane", feats, tp.origin, tp.size, tp.cell,
                              q[sel].contiguous(), gq[sel].contiguous(), split=False)
    got = native._table_grad("triplane", feats, tp.origin, tp.size, tp.cell, q, gq, split=False,
                             idx=sel)
    assert torch.equal(got, want) and want.abs().sum() > 0
    empty = sel[:0]
    assert not native._table_grad("triplane", feats, tp.origin, tp.size, tp.cell, q, gq,
                                  idx=empty).any()


@pytest.mark.parametrize("radius", [0, 1, 3])
def test_dilate_missing_equals_the_torch_dilation_minus_the_existing_keys(radius):
    g = torch.Generator().manual_seed(radius)
    for n in (1, 7, 900):
        keys = torch.unique(pack_coords(torch.randint(-30, 30, (n, 3), generator=g)))
        existing = torch.unique(pack_coords(torch.randint(-34, 34, (30000, 3), generator=g)))
        want = dilate_keys(keys, radius)
        want = want[~torch.isin(want, existing)]
        got = native.dilate_missing(keys, radius, existing)
        assert got is not None and torch.equal(got, want)
    empty = torch.zeros(0, dtype=torch.int64)
    assert torch.equal(native.dilate_missing(keys, radius, empty), dilate_keys(keys, radius))
    assert native.dilate_missing(empty, radius, existing).numel() == 0


def test_dilate_missing_leaves_the_key_range_edge_to_the_torch_code():
    """A corner within the radius of the packed range's edge (about 42 km out at 4 cm voxels):
    no result, so the caller's torch code runs and raises its error there."""
    edge = pack_coords(torch.tensor([[(1 << 20) - 2, 0, 0]]))
    assert native.dilate_missing(edge, 3, torch.zeros(0, dtype=torch.int64)) is None
    with pytest.raises(ValueError, match="out of range"):
        dilate_keys(edge, 3)
    with native.use(False):
        assert native.dilate_missing(edge[:0], 1, edge[:0]) is None


def test_allocate_band_appends_what_allocate_of_the_dilation_appends():
    """The same corners in the same rows, and with a drawn init the same draws."""
    for std in (0.0, 0.1):
        a, b = _volume(), _volume()
        g = torch.Generator().manual_seed(5)
        keys = pack_coords(torch.randint(-10, 10, (400, 3), generator=g)).repeat(2)  # duplicates
        na = a.allocate(dilate_keys(keys, 2), std, torch.Generator().manual_seed(1))
        nb = b.allocate_band(keys, 2, std, torch.Generator().manual_seed(1))
        assert na == nb > 0
        assert torch.equal(a.keys, b.keys) and torch.equal(a.embeddings, b.embeddings)
        assert torch.equal(a.weights, b.weights) and torch.equal(a._sorted_rows, b._sorted_rows)
        assert b.allocate_band(keys, 2) == 0


def test_appending_merges_the_lookup_index_as_a_full_sort_would_build_it():
    vol = _volume()
    g = torch.Generator().manual_seed(3)
    for _ in range(3):
        n = vol.allocate(pack_coords(torch.randint(-20, 20, (300, 3), generator=g)))
        assert n > 0
        keys, rows = torch.sort(vol.keys)
        assert torch.equal(vol._sorted_keys, keys) and torch.equal(vol._sorted_rows, rows)
    with native.use(False):  # the torch code sorts: the same index
        vol.allocate(pack_coords(torch.randint(-25, 25, (300, 3), generator=g)))
    keys, rows = torch.sort(vol.keys)
    assert torch.equal(vol._sorted_keys, keys) and torch.equal(vol._sorted_rows, rows)
    assert native.merge_sorted(keys, rows, keys[:0], 0) is not None


def test_voxel_corners_equal_the_unique_corner_keys():
    from spslam.volume import CORNER_OFFSETS, unpack_keys
    g = torch.Generator().manual_seed(9)
    vox = torch.unique(pack_coords(torch.randint(-15, 15, (500, 3), generator=g)))
    want = torch.unique(pack_coords(unpack_keys(vox)[:, None, :] + CORNER_OFFSETS))
    assert torch.equal(native.voxel_corners(vox), want)
    assert native.voxel_corners(vox[:0]).numel() == 0


@pytest.mark.parametrize("m,n", [(0, 5), (1, 3), (1000, 0), (1000, 7), (5000, 4000), (50, 900)])
def test_search_sorted_equals_torch_searchsorted(m, n):
    g = torch.Generator().manual_seed(m + n)
    keys = torch.unique(torch.randint(-(1 << 40), 1 << 40, (m,), generator=g))
    # queries: keys themselves, their neighbours, values beyond both ends, repeats
    pool = torch.cat([keys, keys + 1, keys - 1, torch.tensor([-(1 << 62), 1 << 62, 0])])
    pick = torch.randint(0, pool.numel(), (n,), generator=g)
    for q in (torch.sort(pool[pick]).values, pool[pick], torch.sort(pool[pick]).values.flip(0),
              pool[pick].reshape(-1, 1).expand(-1, 2).reshape(-1)):
        got = native.search_sorted(keys, q)
        assert got is not None and got.shape == q.shape
        assert torch.equal(got, torch.searchsorted(keys, q))
    q2 = pool[pick[: n - n % 2]].reshape(-1, 2)  # any shape
    assert torch.equal(native.search_sorted(keys, q2), torch.searchsorted(keys, q2.contiguous()))


def test_search_sorted_leaves_other_tensors_to_the_torch_code():
    keys = torch.arange(10)
    assert native.search_sorted(keys.float(), torch.ones(3)) is None
    assert native.search_sorted(keys.to(torch.int32), torch.ones(3, dtype=torch.int32)) is None
    with native.use(False):
        assert native.search_sorted(keys, keys) is None
