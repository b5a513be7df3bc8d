import math

import pytest
import torch

from spslam.config import MappingConfig
from spslam.selection import covisibility, select_frames, select_keyframes

CFG = MappingConfig()


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_paper_counts_20_90_90():
    current = 499
    covis = torch.zeros(current + 1)
    covis[100:300] = 0.5  # 200 co-visible older frames
    sel = select_frames(current, covis, CFG, _gen())
    assert sel.numel() == 200 and torch.unique(sel).numel() == 200
    recent = set(range(480, 500))
    assert recent <= set(sel.tolist())
    older = [i for i in sel.tolist() if i < 480]
    assert sum(100 <= i < 300 for i in older) >= 90


def test_small_history_takes_everything_once():
    for current in (0, 3, 19):
        sel = select_frames(current, torch.ones(current + 1), CFG, _gen())
        assert sel.tolist() == list(range(current + 1))


def test_fewer_covisible_than_requested_fills_with_random():
    current = 150
    covis = torch.zeros(current + 1)
    covis[:10] = 0.9
    sel = select_frames(current, covis, CFG, _gen())
    # 20 recent + 10 co-visible + 90 random from the remaining 121 older frames
    assert sel.numel() == 120
    assert set(range(10)) <= set(sel.tolist())


def test_threshold_is_strict_and_seeded():
    current = 300
    covis = torch.full((current + 1,), 0.10)
    a = select_frames(current, covis, CFG, _gen(1))
    b = select_frames(current, covis, CFG, _gen(1))
    assert torch.equal(a, b)
    assert a.numel() == 20 + 90  # nothing is co-visible at exactly the threshold


def test_bad_covis_shape():
    with pytest.raises(ValueError):
        select_frames(5, torch.zeros(3), CFG, _gen())


def test_keyframe_strategy_counts():
    kf = torch.arange(0, 400, 4)
    covis = torch.ones(401)
    sel = select_keyframes(400, kf, covis, CFG, _gen())
    assert sel.numel() == 1 + 2 + 18
    assert {400, 396, 392} <= set(sel.tolist())


def test_covisibility_known_values():
    K = torch.tensor([[100.0, 0, 49.5], [0, 100.0, 49.5], [0, 0, 1]])
    pts = torch.tensor([[[0.0, 0.0, 2.0], [0.0, 0.0, -1.0], [10.0, 0.0, 1.0], [0.1, 0.1, 1.0]]])
    valid = torch.ones(1, 4, dtype=torch.bool)
    eye = torch.eye(4)
    f = covisibility(pts, valid, eye[None], eye, K, 100, 100)
    assert f.item() == pytest.approx(0.5)
    # the current camera turned 180 degrees about y sees only the point behind
    turned = eye.clone()
    turned[:3, :3] = torch.tensor([[math.cos(math.pi), 0, math.sin(math.pi)], [0, 1, 0],
                                   [-math.sin(math.pi), 0, math.cos(math.pi)]])
    f2 = covisibility(pts, valid, eye[None], turned, K, 100, 100)
    assert f2.item() == pytest.approx(0.25)
    none = covisibility(pts, torch.zeros(1, 4, dtype=torch.bool), eye[None], eye, K, 100, 100)
    assert none.item() == 0
