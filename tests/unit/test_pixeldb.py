import io

import pytest
import torch

from spslam.pixeldb import MAX_DEPTH, PixelDB

H, W = 20, 30


def frame(seed: int, holes: bool = True):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.randint(0, 256, (H, W, 3), generator=g, dtype=torch.uint8)
    depth = torch.rand(H, W, generator=g) * 4 + 0.5
    if holes:
        depth[:5] = 0.0
        depth[5, :10] = float("nan")
    return rgb, depth


def test_sizes_and_bytes_per_frame():
    db = PixelDB(per_frame=15000, capacity=2)
    assert db.bytes_per_frame == 15000 * 9 + 12
    assert db.nbytes == 2 * db.bytes_per_frame
    actual = sum(t.numel() * t.element_size() for t in
                 (db._uv, db._rgb, db._depth, db._count, db._frame_ids))
    assert actual == db.nbytes
    assert 1000 * db.bytes_per_frame < 150e6  # 1000 frames at Mk = 15000: 135 MB


def test_add_frame_samples_valid_pixels_consistently():
    rgb, depth = frame(0)
    db = PixelDB(per_frame=100)
    assert db.add_frame(7, rgb, depth, torch.Generator().manual_seed(1)) == 100
    uv, col, d = db.frame_pixels(7)
    assert uv.shape == (100, 2) and col.shape == (100, 3) and d.shape == (100,)
    u, v = uv[:, 0], uv[:, 1]
    assert (torch.isfinite(depth) & (depth > 0))[v, u].all()
    assert torch.equal((col * 255).round().to(torch.uint8), rgb[v, u])
    assert (d - depth[v, u]).abs().max() <= 1e-4 + 1e-7  # 0.2 mm steps: <= 0.1 mm error
    assert uv.unique(dim=0).shape[0] == 100  # without replacement


def test_seeded_choice_and_sampling_reproducible():
    rgb, depth = frame(0)
    a, b = PixelDB(50), PixelDB(50)
    a.add_frame(0, rgb, depth, torch.Generator().manual_seed(3))
    b.add_frame(0, rgb, depth, torch.Generator().manual_seed(3))
    assert torch.equal(a.frame_pixels(0)[0], b.frame_pixels(0)[0])
    sa = a.sample([0], 20, torch.Generator().manual_seed(5))
    sb = b.sample([0], 20, torch.Generator().manual_seed(5))
    assert all(torch.equal(x, y) for x, y in zip(sa, sb, strict=True))


def test_sample_frames_and_indices():
    db = PixelDB(per_frame=40, capacity=1)
    for i in range(5):  # grows past its capacity
        db.add_frame(10 * i, *frame(i), generator=torch.Generator().manual_seed(i))
    assert len(db) == 5 and db.capacity >= 5 and db.frame_ids == [0, 10, 20, 30, 40]
    fidx, uv, rgb, d = db.sample(torch.tensor([40, 0]), 7, torch.Generator().manual_seed(0))
    assert fidx.tolist() == [0] * 7 + [1] * 7  # positions in the given list
    assert uv.dtype == torch.int64 and rgb.dtype == torch.float32 and d.dtype == torch.float32
    rgb40, depth40 = frame(4)
    u, v = uv[:7, 0], uv[:7, 1]
    assert torch.equal((rgb[:7] * 255).round().to(torch.uint8), rgb40[v, u])
    assert (d[:7] - depth40[v, u]).abs().max() <= 1.1e-4
    with pytest.raises(KeyError):
        db.sample([3], 2)


def test_empty_frame_few_pixels_and_depth_limits():
    rgb, _ = frame(0)
    db = PixelDB(per_frame=100)
    assert db.add_frame(0, rgb, torch.zeros(H, W)) == 0
    depth = torch.zeros(H, W)
    depth[1, 2], depth[3, 4], depth[5, 6] = 1.0, MAX_DEPTH + 1.0, 13.0
    assert db.add_frame(1, rgb, depth) == 2  # fewer valid pixels than per_frame: all kept
    fidx, uv, _, d = db.sample([0, 1], 10, torch.Generator().manual_seed(0))
    assert (fidx == 1).all() and fidx.numel() == 10
    assert set(map(tuple, uv.tolist())) <= {(2, 1), (6, 5)}
    assert set(d.tolist()) <= {1.0, 13.0}  # both exact in 0.2 mm steps
    fidx, *_ = db.sample([0], 5)
    assert fidx.numel() == 0


def test_errors():
    rgb, depth = frame(0)
    db = PixelDB(per_frame=10)
    with pytest.raises(ValueError):
        db.add_frame(0, rgb[..., :2], depth)
    with pytest.raises(ValueError):
        db.add_frame(0, rgb.float(), depth)
    db.add_frame(0, rgb, depth)
    with pytest.raises(ValueError):
        db.add_frame(0, rgb, depth)  # duplicate id
    with pytest.raises(ValueError):
        PixelDB(per_frame=0)


def test_state_dict_round_trip():
    db = PixelDB(per_frame=30)
    for i in range(3):
        db.add_frame(i + 100, *frame(i), generator=torch.Generator().manual_seed(i))
    buf = io.BytesIO()
    torch.save(db.state_dict(), buf)
    buf.seek(0)
    back = PixelDB(per_frame=30)
    back.load_state_dict(torch.load(buf, weights_only=True))
    assert back.frame_ids == db.frame_ids
    for fid in db.frame_ids:
        assert all(torch.equal(a, b)
                   for a, b in zip(back.frame_pixels(fid), db.frame_pixels(fid), strict=True))
    s1 = db.sample([101, 102], 9, torch.Generator().manual_seed(2))
    s2 = back.sample([101, 102], 9, torch.Generator().manual_seed(2))
    assert all(torch.equal(a, b) for a, b in zip(s1, s2, strict=True))
    back.add_frame(200, *frame(9))  # still growable after loading
    assert len(back) == 4
    with pytest.raises(ValueError):
        PixelDB(per_frame=31).load_state_dict(db.state_dict())
