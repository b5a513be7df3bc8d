"""``spslam-pipeline run``: the whole stage chain, and a rerun that does no work."""

import json

from pipeline.errors import PipelineError
from pipeline.runner import stage_range
from tests.helpers import run_cli, tiny_scene

FAST = ["mapping.iters_first=30", "mapping.iters=4", "tracking.iters=2", "tracking.pixels=128",
        "mapping.pixels=256", "pixeldb.per_frame=500", "slam.checkpoint.every=100",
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
    # no --gt-mesh: the ground truth a synth scene carries (mesh.ply) is used by default
    code, out, err = run_cli(capsys, "run", scene, ws, "--recipe", "synthetic", *_sets())
    assert code == 0, err
    first = _ended(ws)
    metrics = json.loads((ws / "eval" / "metrics.json").read_text())
    assert metrics["reconstruction"] is not None and metrics["ate"]["matched"] == 6
    assert metrics["inputs"]["gt_mesh_from"] == "source"
    assert metrics["reconstruction"]["protocol"]["gt_culling"]["poses_from"] == "scan"
    assert metrics["inputs"]["estimate_from"] == "refine"
    for stage in ("ingest", "slam", "refine", "mesh", "texture", "eval"):
        assert first[stage][0] == "done", (stage, first)
    assert (ws / "eval" / "report.html").exists()
    # the workspace alone: ingest is done, so the chain starts after it; nothing is rerun
    code, out, err = run_cli(capsys, "run", ws)
    assert code == 0, err
    assert _ended(ws) == first
    code, out, err = run_cli(capsys, "status", ws, "--json")
    assert code == 0, err
    rows = {r["stage"]: r for r in json.loads(out)}
    assert rows["eval"]["status"] == "done" and rows["slam"]["wall_s"] > 0


def test_run_passes_ingest_options(tmp_path, capsys):
    from pipeline.io.mcap_io import ScanReader

    scene = tiny_scene(tmp_path, frames=6)
    ws = tmp_path / "ws"
    code, out, err = run_cli(capsys, "run", scene, ws, "--recipe", "synthetic", "--to", "ingest",
                             "--format", "tum", "--stride", "2", "--start", "1", "--end", "6")
    assert code == 0, err
    info = ScanReader(ws / "ingest" / "scan.mcap").info
    assert info.num_frames == 3 and info.format == "tum"  # frames 1, 3, 5
    assert info.raw["selection"]["stride"] == 2 and info.raw["selection"]["start"] == 1
    code, out, err = run_cli(capsys, "run", scene, tmp_path / "ws2", "--to", "ingest",
                             "--format", "replica")
    assert code == 2, err  # the layout asked for, not auto-detection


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
