import io

import pytest
import torch

from spslam.rowstore import MIN_ROWS, append_rows, compact, is_prefix
from spslam.volume import SparseVolume, pack_coords

VS = 0.04


@pytest.mark.parametrize("dtype,row", [(torch.float32, (8,)), (torch.int64, ()),
                                       (torch.bool, ()), (torch.int64, (8,))])
def test_append_rows_equals_concatenation(dtype, row):
    g = torch.Generator().manual_seed(3)
    ref = torch.zeros((0,) + row, dtype=dtype)
    cur, store = ref.clone(), None
    ptrs = set()
    for _ in range(40):
        m = int(torch.randint(0, 400, (1,), generator=g))
        new = (torch.randn((m,) + row, generator=g) * 100).to(dtype)
        ref = torch.cat([ref, new])
        store, cur = append_rows(store, cur, new)
        assert torch.equal(cur, ref) and cur.dtype == dtype
        if m:
            assert is_prefix(cur, store) and store.shape[0] >= max(cur.shape[0], MIN_ROWS)
            ptrs.add(store.data_ptr())
    assert 1 < len(ptrs) < 20  # the backing tensor is reused, and grown geometrically


def test_append_rows_into_a_replaced_tensor_and_version_counter():
    store, cur = append_rows(None, torch.zeros(0, 3), torch.ones(5, 3))
    before = cur._version
    store2, cur2 = append_rows(store, cur, torch.full((2, 3), 2.0))
    assert store2 is store and cur._version == before  # earlier views are not marked modified
    assert torch.equal(cur, torch.ones(5, 3))  # and keep their rows
    other = cur2 * 3  # not the prefix of the store: a new one
    store3, cur3 = append_rows(store2, other, torch.zeros(1, 3))
    assert store3 is not store2 and torch.equal(cur3, torch.cat([other, torch.zeros(1, 3)]))
    assert torch.equal(cur2[:5], torch.ones(5, 3))  # the old store is left alone
    with pytest.raises(RuntimeError):
        append_rows(None, torch.zeros(0, 3), torch.ones(2, 4))


def test_compact_copies_views_into_larger_tensors_only():
    store, cur = append_rows(None, torch.zeros(0, 2), torch.ones(3, 2))
    c = compact(cur)
    assert c is not cur and torch.equal(c, cur)
    assert c.untyped_storage().nbytes() == c.numel() * c.element_size()
    plain = torch.ones(4, 2)
    assert compact(plain) is plain


def grown_volume(n_frames: int, seed: int = 0, vol: SparseVolume | None = None,
                 start: int = 0) -> SparseVolume:
    """A volume grown by frames of random encoded corners and band allocations."""
    vol = SparseVolume(VS, 8) if vol is None else vol
    for f in range(start, start + n_frames):
        g = torch.Generator().manual_seed(seed * 1000 + f)
        ijk = torch.randint(-30, 30, (600, 3), generator=g)
        keys = torch.unique(pack_coords(ijk))
        codes = torch.randn(keys.numel(), 8, generator=g)
        weights = torch.rand(keys.numel(), generator=g)
        vol.fuse(keys, codes, weights)
        vol.allocate_band(keys[:50], 1, init_std=0.1, generator=g)
        with torch.no_grad():  # an optimiser's in-place step between integrations
            vol.embeddings.add_(0.01)
    return vol


def test_volume_state_saved_without_spare_rows_and_resume_equals_uninterrupted():
    whole = grown_volume(12)
    part = grown_volume(6)
    sd = part.state_dict()
    for key, t in sd.items():
        assert t.untyped_storage().nbytes() == t.numel() * t.element_size(), key
    buf = io.BytesIO()
    torch.save(sd, buf)
    assert buf.tell() < 1.2 * sum(t.numel() * t.element_size() for t in sd.values()) + 20000
    buf.seek(0)
    resumed = SparseVolume(VS, 8)
    resumed.load_state_dict(torch.load(buf))
    grown_volume(6, vol=resumed, start=6)
    for (ka, a), (kb, b) in zip(whole.state_dict().items(), resumed.state_dict().items(),
                                strict=True):
        assert ka == kb and torch.equal(a, b), ka
    assert len(whole._voxel_index()) == len(resumed._voxel_index()) > 0
    assert torch.equal(whole._voxel_index().rows, resumed._voxel_index().rows)


def test_volume_growth_keeps_a_trainable_parameter():
    vol = grown_volume(3)
    vol.embeddings.requires_grad_(True)
    k = vol.num_corners
    opt = torch.optim.Adam([vol.embeddings], lr=0.1)
    pts = vol.voxel_centres().float()
    feat, valid = vol.query(pts)
    assert valid.all() and valid.numel() > 10
    feat.sum().backward()
    assert vol.embeddings.grad is not None and vol.embeddings.grad.shape == (k, 8)
    before = vol.embeddings.detach().clone()
    opt.step()
    assert not torch.equal(before, vol.embeddings.detach())
    grown_volume(2, vol=vol, start=3)  # growth after the step: a longer parameter, rows kept
    assert vol.num_corners > k and vol.embeddings.requires_grad
    assert isinstance(vol.embeddings, torch.nn.Parameter) and vol.embeddings.is_leaf
    assert vol.embeddings.shape[0] == vol.keys.shape[0] == vol.weights.shape[0]


def test_volume_moved_to_another_dtype_grows_on_new_stores():
    vol = grown_volume(3)
    ref = grown_volume(5)
    vol = vol.to(torch.float64)
    grown_volume(2, vol=vol, start=3)
    assert vol.embeddings.dtype == torch.float64
    assert torch.equal(vol.keys, ref.keys)
    assert torch.allclose(vol.embeddings.float(), ref.embeddings.detach(), atol=1e-5)
