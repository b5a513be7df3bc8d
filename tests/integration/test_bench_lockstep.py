"""The lockstep benchmark (bench/bench_lockstep.py) on a tiny generated scene: both mapping
paths compared at every iteration, and a run that steps with the torch code reproduces the
plain loop."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

import bench_lockstep

from spslam import native
from tests.helpers import tiny_scene

pytestmark = pytest.mark.skipif(not native.available(),
                                reason="the C kernels could not be compiled here")

SETS = ["mapping.iters_first=20", "mapping.iters=4"]


def test_every_iteration_is_compared_and_the_paths_agree(tmp_path):
    scene = tiny_scene(tmp_path, frames=6, width=160, height=120)
    case = {"source": scene, "recipe": "base"}
    fused = bench_lockstep.run_case("tiny", case, SETS, tmp_path / "cache", tmp_path / "w1")
    assert fused["steps_with"] == "fused" and fused["frames"] == 6
    assert fused["compared"] == fused["iterations"] > 20
    assert fused["max_rel_loss"] < 1e-4 and fused["zero_in_one_path_max"] < 1e-6
    groups = fused["max_rel_grad"]
    assert {k.split("[")[0] for k in groups} >= {"embeddings", "planes", "decoders", "poses"}
    for key, rel in groups.items():
        assert rel < (5e-2 if key.startswith("decoders") else 1e-3), (key, rel)
    torch_steps = bench_lockstep.run_case("tiny", case, [*SETS, "render.fused_mapping=false"],
                                          tmp_path / "cache", tmp_path / "w2")
    assert torch_steps["steps_with"] == "torch"
    # the same loop without the comparison: the comparison has no side effects
    plain = bench_lockstep.plain_ate_cm(case, [*SETS, "render.fused_mapping=false"],
                                        tmp_path / "cache", tmp_path / "w3")
    assert torch_steps["ate_rmse_cm"] == plain
    assert "| tiny |" in bench_lockstep._table([torch_steps])
