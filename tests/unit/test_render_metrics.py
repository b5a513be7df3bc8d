"""Rendering metrics on an analytic wall: known depth L1 and PSNR, depth 0 ignored, errors."""

import math

import numpy as np
import pytest
import torch

from spslam.config import Config
from spslam.render_metrics import psnr, render_frame_metrics

TR = Config().volume.truncation
K = np.array([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])
COLOUR = (0.2, 0.5, 0.9)


class WallField:
    """The wall z = d0 (world): t = tanh((d0 - z) / tr), one colour; no parameters."""

    def __init__(self, d0: float):
        self.d0 = d0

    def geometry(self, p):
        t = torch.tanh((self.d0 - p[:, 2]) / TR)
        return t, torch.ones_like(t, dtype=torch.bool)

    def color(self, p):
        return torch.tensor(COLOUR, dtype=p.dtype).expand(p.shape[0], 3)


def _frame(d0=1.5, h=24, w=32):
    rgb = np.broadcast_to(np.array(COLOUR), (h, w, 3)).copy()
    return rgb, np.full((h, w), d0)


def test_exact_view_scores_zero_depth_error_and_infinite_psnr():
    rgb, depth = _frame()
    m = render_frame_metrics(WallField(1.5), rgb, depth, K, np.eye(4), Config(), stride=4)
    assert m["pixels"] == 8 * 6
    assert m["depth_l1_cm"] < 0.3  # bin-midpoint sampling floor (render tests: < 3 mm)
    assert m["psnr_db"] > 60


def test_known_colour_error_and_depth_offset():
    rgb, depth = _frame()
    rgb[..., 0] += 0.1  # MSE over 3 channels = 0.01 / 3
    depth_obs = depth + 0.02  # the wall stays at 1.5 m: rendered depth is off by 2 cm
    m = render_frame_metrics(WallField(1.5), rgb, depth_obs, K, np.eye(4), Config(), stride=1)
    assert m["pixels"] == 24 * 32
    assert m["psnr_db"] == pytest.approx(10 * math.log10(300), abs=1e-6)
    assert m["depth_l1_cm"] == pytest.approx(2.0, abs=0.3)


def test_depth_zero_pixels_are_ignored_and_uint8_colour():
    rgb, depth = _frame()
    rgb8 = np.round(rgb * 255).astype(np.uint8)
    bad = np.zeros_like(depth, dtype=bool)
    bad[::2, ::2] = True  # every pixel the stride-2 grid renders in even rows/cols
    depth[bad] = 0.0
    depth[1, 1] = np.nan
    rgb8[bad] = 0  # wildly wrong colour where there is no depth: must not count
    m = render_frame_metrics(WallField(1.5), rgb8, depth, K, np.eye(4), Config(), stride=1)
    assert m["pixels"] == 24 * 32 - bad.sum() - 1
    assert m["psnr_db"] > 45  # only uint8 quantisation left
    empty = render_frame_metrics(WallField(1.5), rgb8, np.zeros_like(depth), K, np.eye(4),
                                 Config())
    assert empty == {"depth_l1_cm": None, "psnr_db": None, "pixels": 0}


def test_moved_camera_pose_is_used():
    """A camera 0.5 m closer to the wall sees it at 1.0 m: observed depth 1.0 matches."""
    rgb, _ = _frame()
    T = np.eye(4)
    T[2, 3] = 0.5
    m = render_frame_metrics(WallField(1.5), rgb, np.full((24, 32), 1.0), K, T, Config())
    assert m["depth_l1_cm"] < 0.3


def test_input_errors_and_psnr():
    rgb, depth = _frame()
    with pytest.raises(ValueError):
        render_frame_metrics(WallField(1.5), rgb[:-1], depth, K, np.eye(4), Config())
    with pytest.raises(ValueError):
        render_frame_metrics(WallField(1.5), rgb, depth, K, np.eye(4), Config(), stride=0)
    with pytest.raises(ValueError):
        render_frame_metrics(WallField(1.5), rgb, depth, K, np.full((4, 4), np.nan), Config())
    assert psnr(0.0) == math.inf and psnr(0.01) == pytest.approx(20.0)


def test_scene_field_runs_in_its_dtype():
    from spslam.encoder import load_encoder
    from spslam.field import SceneField

    cfg = Config(seed=0)
    field = SceneField(cfg)
    depth = np.full((24, 32), 1.0, dtype=np.float32)
    field.integrate(torch.from_numpy(depth), torch.tensor(K, dtype=torch.float32), torch.eye(4),
                    load_encoder("random", 0))
    rgb = np.full((24, 32, 3), 128, np.uint8)
    m = render_frame_metrics(field, rgb, depth, K, np.eye(4), cfg, stride=4, chunk=10)
    assert m["pixels"] == 48 and math.isfinite(m["depth_l1_cm"]) and math.isfinite(m["psnr_db"])


def test_images_hold_the_rendered_grid():
    rgb, depth = _frame(h=23, w=31)
    depth[4, 8] = 0.0  # no reading at grid cell (1, 2): not rendered
    m = render_frame_metrics(WallField(1.5), rgb, depth, K, np.eye(4), Config(), stride=4, images=True)
    assert m["rgb_image"].shape == (6, 8, 3) and m["depth_image"].shape == (6, 8)
    rendered = np.isfinite(m["depth_image"])
    assert rendered.sum() == m["pixels"] == 6 * 8 - 1 and not rendered[1, 2]
    assert np.allclose(m["depth_image"][rendered], 1.5, atol=0.003)
    assert np.allclose(m["rgb_image"][rendered], COLOUR, atol=1e-6)
    assert np.isnan(m["rgb_image"][1, 2]).all()
    assert "rgb_image" not in render_frame_metrics(WallField(1.5), rgb, depth, K, np.eye(4), Config())
