"""Global refinement (spslam.refine) after a tiny SLAM pass: stratified rays, state round trip,
the fixed first pose, lower loss, and the error cases."""

import warnings

import numpy as np
import pytest
import torch

from pipeline.recipes import load_recipe
from spslam.refine import Refinement, frame_losses
from spslam.slam import SpSlam

FAST = ["mapping.iters_first=3", "mapping.iters=2", "tracking.iters=2", "tracking.pixels=64",
        "mapping.pixels=128", "pixeldb.per_frame=300", "refine.pixels=120",
        "refine.eval_pixels=64"]


@pytest.fixture(scope="module")
def slammed(tmp_path_factory):
    return slam_pass(tmp_path_factory)


def slam_pass(tmp_path_factory):
    """(K, state dict) of a SLAM pass over 6 generated 48x36 frames."""
    import cv2

    from pipeline.synth.synth import SynthOptions, generate

    root = tmp_path_factory.mktemp("refine") / "scene"
    generate(root, SynthOptions(frames=6, width=48, height=36))
    import json

    intr = json.loads((root / "intrinsics.json").read_text())
    K = torch.tensor([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1.0]])
    cfg = load_recipe("synthetic", FAST)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        slam = SpSlam(cfg, K, 48, 36)
    for rgb_p, d_p in zip(sorted((root / "rgb").iterdir()), sorted((root / "depth").iterdir()),
                          strict=True):
        rgb = torch.from_numpy(cv2.imread(str(rgb_p))[..., ::-1].copy())
        depth = torch.from_numpy(cv2.imread(str(d_p), cv2.IMREAD_UNCHANGED) / 5000.0).float()
        slam.step(rgb, depth)
    return K, slam.state_dict()


def stored_frame(slam, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(colour (36, 48, 3), depth (36, 48)) of frame k's stored pixels as a sparse frame (zero
    elsewhere)."""
    uv, rgb, d = slam.pixeldb.frame_pixels(k)
    depth = torch.zeros(36, 48)
    colour = torch.zeros(36, 48, 3)
    depth[uv[:, 1], uv[:, 0]] = d
    colour[uv[:, 1], uv[:, 0]] = rgb
    return colour, depth


def _setup(slammed, extra=()):
    K, state = slammed
    cfg = load_recipe("synthetic", FAST + list(extra))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        slam = SpSlam(cfg, K, 48, 36)
    slam.load_state_dict(state)
    return cfg, K, slam


def test_rays_are_stratified_over_every_frame(slammed):
    cfg, K, slam = _setup(slammed, ["refine.iters=2"])
    seen = []
    sample = slam.pixeldb.sample

    def spy(frame_ids, n, gen):
        seen.append((list(frame_ids.tolist()), n))
        return sample(frame_ids, n, gen)

    slam.pixeldb.sample = spy
    Refinement(slam.field, slam.poses, slam.pixeldb, K, cfg).run()
    assert seen == [(list(range(6)), 120 // 6)] * 2


def test_refinement_lowers_the_loss_and_keeps_frame_zero(slammed):
    cfg, K, slam = _setup(slammed, ["refine.iters=12", "refine.anchor_first=true"])
    before = frame_losses(slam.field, slam.poses, slam.pixeldb, K, cfg, 64)
    ref = Refinement(slam.field, slam.poses, slam.pixeldb, K, cfg)
    losses = ref.run()
    poses = ref.refined_poses()
    after = frame_losses(slam.field, poses, slam.pixeldb, K, cfg, 64)
    assert len(losses) == 12 and np.all(np.isfinite(losses))
    assert before.shape == (6,) and torch.isfinite(before).all()
    assert after.mean() < before.mean()
    assert torch.equal(poses[0], slam.poses[0])
    assert not torch.equal(poses[1:], slam.poses[1:])
    assert torch.allclose(poses[:, 3:].norm(dim=1), torch.ones(6), atol=1e-6)


def test_first_pose_moves_when_not_anchored(slammed):
    cfg, K, slam = _setup(slammed, ["refine.iters=4", "refine.anchor_first=false"])
    ref = Refinement(slam.field, slam.poses, slam.pixeldb, K, cfg)
    ref.run()
    poses = ref.refined_poses()
    assert not torch.equal(poses[0], slam.poses[0])
    assert torch.allclose(poses[:, 3:].norm(dim=1), torch.ones(6), atol=1e-6)


def test_state_round_trip_continues_identically(slammed):
    cfg, K, slam = _setup(slammed, ["refine.iters=6"])
    full = Refinement(slam.field, slam.poses, slam.pixeldb, K, cfg)
    full.run()
    cfg, K, part_slam = _setup(slammed, ["refine.iters=6"])
    part = Refinement(part_slam.field, part_slam.poses, part_slam.pixeldb, K, cfg)
    part.run(until=3)
    state = part.state_dict()
    assert state["iteration"] == 3 and len(state["losses"]) == 3
    cfg, K, fresh = _setup(slammed, ["refine.iters=6"])
    resumed = Refinement(fresh.field, fresh.poses, fresh.pixeldb, K, cfg, state)
    resumed.run()
    assert resumed.losses == full.losses
    assert torch.equal(resumed.refined_poses(), full.refined_poses())
    for k, v in full.field.state_dict().items():
        assert torch.equal(fresh.field.state_dict()[k], v), k


def test_zero_iterations_and_map_only(slammed):
    cfg, K, slam = _setup(slammed, ["refine.iters=0"])
    ref = Refinement(slam.field, slam.poses, slam.pixeldb, K, cfg)
    assert ref.run() == []
    assert torch.allclose(ref.refined_poses(), slam.poses, atol=1e-7)
    cfg, K, slam = _setup(slammed, ["refine.iters=2", "refine.optimise_poses=false"])
    ref = Refinement(slam.field, slam.poses, slam.pixeldb, K, cfg)
    ref.run()
    assert torch.equal(ref.refined_poses(), slam.poses)


def test_learning_rates_fall_linearly(slammed):
    cfg, K, slam = _setup(slammed, ["refine.iters=5", "refine.lr_final=0.2"])
    ref = Refinement(slam.field, slam.poses, slam.pixeldb, K, cfg)
    seen = []
    ref.run(lambda i: seen.append({g["name"]: g["lr"] for g in ref.joint.optimizer.param_groups}))
    assert seen[0]["poses"] == pytest.approx(cfg.refine.lr.pose)
    assert seen[-1]["poses"] == pytest.approx(0.2 * cfg.refine.lr.pose)
    assert seen[2]["embeddings"] == pytest.approx(0.6 * cfg.refine.lr.embed)


def test_poses_must_match_the_pixel_database(slammed):
    cfg, K, slam = _setup(slammed)
    with pytest.raises(ValueError, match="pixel database holds frames"):
        Refinement(slam.field, slam.poses[:4], slam.pixeldb, K, cfg)
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        frame_losses(slam.field, slam.poses[:, :3], slam.pixeldb, K, cfg, 8)
