"""The refine stage: outputs, pass-through at 0 iterations, later stages use its outputs, a killed
run resumes to the same numbers, and bad inputs fail with one line."""

import json
import shutil

import numpy as np
import pytest
import torch

from pipeline.io.trajectory import read_tum
from tests.helpers import assert_one_line_error, kill_cli_after, run_cli, tiny_scene

# small, but enough mapping for the decoders to learn a zero crossing (the mesh stage needs one)
SLAM = ["mapping.iters_first=30", "mapping.iters=4", "tracking.iters=2", "tracking.pixels=128",
        "mapping.pixels=256", "pixeldb.per_frame=500", "slam.checkpoint.every=100"]
REFINE = ["refine.pixels=256", "refine.eval_pixels=64", "refine.checkpoint.every=3"]


def _sets(values):
    return [a for s in values for a in ("--set", s)]


@pytest.fixture(scope="module")
def slammed_ws(tmp_path_factory):
    """A workspace with ingest and slam done on 6 tiny generated frames (copied per test)."""
    from pipeline.cli import save_config
    from pipeline.recipes import load_recipe
    from pipeline.stages import ingest, slam
    from pipeline.workspace import Workspace

    root = tmp_path_factory.mktemp("refine-stage")
    cfg = load_recipe("synthetic", SLAM)
    ws = Workspace(root / "ws")
    ingest.run(ws, cfg, tiny_scene(root, frames=6), log=lambda m: None)
    slam.run(ws, cfg, log=lambda m: None)
    save_config(ws, cfg)
    return ws.root


def _copy(src, tmp_path, name="ws"):
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


def test_refine_outputs_and_later_stages_use_them(slammed_ws, tmp_path, capsys):
    ws = _copy(slammed_ws, tmp_path)
    code, out, err = run_cli(capsys, "refine", ws, "--iters", "6", *_sets(REFINE))
    assert code == 0, err
    assert "6 iterations over 6 frames" in out
    t_slam, p_slam = read_tum(ws / "slam" / "trajectory.txt")
    t_ref, p_ref = read_tum(ws / "refine" / "trajectory.txt")
    np.testing.assert_array_equal(t_ref, t_slam)
    np.testing.assert_allclose(p_slam[0], np.eye(4), atol=1e-9)
    assert not np.allclose(p_ref[1:], p_slam[1:], atol=1e-7)
    assert not np.allclose(p_ref[0], p_slam[0], atol=1e-9)  # moves too (refine.anchor_first)
    losses = json.loads((ws / "refine" / "losses.json").read_text())
    assert len(losses["iteration_losses"]) == 6
    assert len(losses["per_frame"]["before"]) == len(losses["per_frame"]["after"]) == 6
    s = losses["summary"]
    assert s["loss_after"] < s["loss_before"]
    assert (ws / "refine" / "losses.png").read_bytes()[:4] == b"\x89PNG"
    prov = json.loads((ws / "refine" / "provenance.json").read_text())
    assert prov["stage"] == "refine" and prov["config"]["refine"]["iters"] == 6
    assert not any((ws / "checkpoints" / "refine").rglob("*.pt"))
    code, out, err = run_cli(capsys, "mesh", ws)
    assert code == 0, err
    assert "of the refine stage" in out
    rec = json.loads((ws / "manifest.json").read_text())["stages"]
    assert rec["mesh"]["inputs"]["source"] == "refine"
    assert rec["mesh"]["inputs"]["model"] == rec["refine"]["outputs"]["model.pt"]
    code, out, err = run_cli(capsys, "eval", ws)
    assert code == 0, err
    metrics = json.loads((ws / "eval" / "metrics.json").read_text())
    assert metrics["inputs"]["estimate_from"] == "refine"


def test_zero_iterations_pass_slam_through(slammed_ws, tmp_path, capsys):
    ws = _copy(slammed_ws, tmp_path)
    code, out, err = run_cli(capsys, "refine", ws, "--iters", "0", *_sets(REFINE))
    assert code == 0, err
    for name in ("trajectory.txt", "model.pt"):
        assert (ws / "refine" / name).read_bytes() == (ws / "slam" / name).read_bytes(), name
    code, out, _ = run_cli(capsys, "refine", ws, "--iters", "0")
    assert code == 0 and "up to date" in out


def test_killed_refine_resumes_to_identical_result(slammed_ws, tmp_path, capsys):
    args = ["--iters", "12", *_sets(REFINE)]
    ws_a = _copy(slammed_ws, tmp_path, "ws_a")
    code, _, err = run_cli(capsys, "refine", ws_a, *args)
    assert code == 0, err
    ws_b = _copy(slammed_ws, tmp_path, "ws_b")

    # killed right after the checkpoint of iteration 6 (the second one) is complete
    kill_cli_after(["refine", ws_b, *args], "pipeline.io.checkpoints:save_checkpoint", calls=2)
    rec = json.loads((ws_b / "manifest.json").read_text())["stages"]["refine"]
    assert rec["status"] == "running" and not (ws_b / "refine").exists()
    code, out, err = run_cli(capsys, "refine", ws_b, *args)
    assert code == 0, err
    assert "resuming from checkpoint at iteration 6" in out
    for name in ("trajectory.txt", "losses.json", "losses.png"):
        assert (ws_a / "refine" / name).read_bytes() == (ws_b / "refine" / name).read_bytes()
    ma = torch.load(ws_a / "refine" / "model.pt", weights_only=True)
    mb = torch.load(ws_b / "refine" / "model.pt", weights_only=True)
    assert ma.keys() == mb.keys()
    for k in ma:
        assert torch.equal(ma[k], mb[k]), k


def test_refine_bad_inputs_are_one_line(slammed_ws, tmp_path, capsys):
    code, _, err = run_cli(capsys, "refine", tmp_path / "empty-ws")
    assert_one_line_error(code, err, "slam")
    ws = _copy(slammed_ws, tmp_path)
    code, _, err = run_cli(capsys, "refine", ws, "--iters", "-1")
    assert_one_line_error(code, err, "refine", "iters")
    (ws / "slam" / "model.pt").write_bytes(b"not a model")
    code, _, err = run_cli(capsys, "refine", ws, "--iters", "2", *_sets(REFINE))
    assert_one_line_error(code, err, "model.pt", "unreadable model")
    rec = json.loads((ws / "manifest.json").read_text())["stages"]["refine"]
    assert rec["status"] == "failed" and not (ws / "refine").exists()
    shutil.copyfile(slammed_ws / "slam" / "model.pt", ws / "slam" / "model.pt")
    (ws / "slam" / "pixeldb.pt").write_bytes(b"\x00" * 64)
    code, _, err = run_cli(capsys, "refine", ws, "--iters", "2", *_sets(REFINE))
    assert_one_line_error(code, err, "pixeldb.pt", "unreadable pixel database")
    assert json.loads((ws / "manifest.json").read_text())["stages"]["refine"]["status"] == "failed"
