"""``spslam-pipeline run``: the whole stage chain, and a rerun that does no work."""

import json

from pipeline.runner import stage_range
from pipeline.errors import PipelineError
from tests.helpers import run_cli, tiny_scene

FAST = ["mapping.iters_first=30", "mapping.iters=4", "tracking.iters=2", "tracking.pixels=128",
        "mapping.pixels=256", "pixeldb.per_frame=500", "slam.checkpoint_every=100",
        "refine.iters=4", "refine.pixels=256", "refine.eval_pixels=64", "texture.size=256",
        "texture.max_faces=2000"]


def _sets():
    return [a for s in FAST for a in ("--set", s)]


def _ended(ws):
    stages = json.loads((ws / "manifest.json").read_text())["stages"]
    return {k: (v["status"], v.get("ended")) for k, v in stages.items()}


def test_run_chain_then_rerun_does_nothing(tmp_path, capsys):
    scene = tiny_scene(tmp_path, frames=6)
    ws = tmp_path / "ws"
    code, out, err = run_cli(capsys, "run", scene, ws, "--recipe", "synthetic",
                             "--gt-mesh", scene / "mesh.ply", *_sets())
    assert code == 0, err
    first = _ended(ws)
    metrics = json.loads((ws / "eval" / "metrics.json").read_text())
    assert metrics["reconstruction"] is not None and metrics["ate"]["matched"] == 6
    assert metrics["inputs"]["estimate_from"] == "refine"
    for stage in ("ingest", "slam", "refine", "mesh", "texture", "eval"):
        assert first[stage][0] == "done", (stage, first)
    assert (ws / "eval" / "report.html").exists()
    # the workspace alone: ingest is done, so the chain starts after it; nothing is rerun
    code, out, err = run_cli(capsys, "run", ws, "--gt-mesh", scene / "mesh.ply")
    assert code == 0, err
    assert _ended(ws) == first


def test_run_needs_a_source_for_a_fresh_workspace(tmp_path, capsys):
    code, out, err = run_cli(capsys, "run", tmp_path / "fresh")
    assert code == 2 and "SRC" in err


def test_stage_range():
    assert stage_range("slam", "mesh") == ("slam", "refine", "mesh")
    assert stage_range(None, None)[0] == "ingest" and stage_range(None, None)[-1] == "eval"
    try:
        stage_range("eval", "slam")
    except PipelineError as e:
        assert "after" in str(e)
    else:
        raise AssertionError("a reversed range must fail")
