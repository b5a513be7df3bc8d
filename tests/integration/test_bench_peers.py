"""The Open3D peer benchmark (bench/bench_peers.py) on a tiny generated scene: every mode tracks
it, its trajectory is scored with the eval protocol, and the results files are written."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

import bench_peers
from o3d_peers import MODES, Camera, run_mode, tracker

from pipeline.io.mcap_io import ScanReader
from pipeline.recipes import load_recipe
from pipeline.stages import ingest
from pipeline.workspace import Workspace
from spslam.config import EvalConfig
from spslam.traj_metrics import ate
from tests.helpers import tiny_scene

ATE_CM = 1.5
"""Largest ATE (eval protocol) of a mode on the scene: measured 0.06-0.9 cm."""
ANCHORED_CM = 6.0
"""Largest error of a mode's positions against the ground truth once its first pose is put on
the ground truth's (no further alignment): measured 0.1-3.8 cm. On this short, nearly straight
path rigid alignment hides a trajectory chained with inverted relative motions (it runs
backwards: the same ATE), while anchored it is 11-12 cm off."""


@pytest.fixture(scope="module")
def scan(tmp_path_factory) -> Workspace:
    tmp = tmp_path_factory.mktemp("peers")
    scene = tiny_scene(tmp, frames=12, width=160, height=120)
    ws = Workspace(tmp / "ws")
    ingest.run(ws, load_recipe("synthetic", []), scene, log=lambda m: None)
    return ws


VELOCITY = [m for m in MODES if m not in ("t-dense-slam", "legacy-color")]
"""The modes checked with the constant-velocity guess too: dense SLAM takes none, and the legacy
colour term, started from the previous motion, returns a 15 m jump marked successful on frame 6
of this scene (and keeps it: the guess carries it on)."""


@pytest.mark.parametrize(("mode", "init"), [(m, "identity") for m in MODES]
                         + [(m, "velocity") for m in VELOCITY])
def test_every_mode_tracks_the_scene(scan, mode, init):
    reader = ScanReader(scan.artifact("ingest", "scan"))
    gt = reader.gt_poses()
    cam = Camera(reader.info.K, reader.info.width, reader.info.height, init=init)
    run = run_mode(mode, cam, iter(reader), len(reader))
    assert run.failures == 0 and run.indices == list(range(12)) and run.seconds > 0
    row = bench_peers.score(run, gt, EvalConfig())
    assert row["frames"] == 12 and row["matched"] == 12 and row["fps"] > 0
    assert np.isfinite(row["ate_rmse_cm"]) and row["ate_rmse_cm"] < ATE_CM, row
    assert row["ate_max_cm"] >= row["ate_rmse_cm"]
    G = np.stack([gt[i] for i in run.indices])
    P = np.stack(run.poses)
    assert np.allclose(P[0], np.eye(4))
    t = np.array(run.stamps)
    anchored = ate(t, G[0] @ P, t, G, align="none")
    assert 100 * anchored.rmse < ANCHORED_CM, (mode, 100 * anchored.rmse)


def test_bench_writes_its_results(scan, tmp_path):
    scene = Path(ScanReader(scan.artifact("ingest", "scan")).info.raw["source_root"])
    out = tmp_path / "results"
    code = bench_peers.main(["--source", str(scene), "--recipe", "synthetic", "--frames", "5",
                             "--modes", "legacy-hybrid,t-hybrid", "--out", str(out),
                             "--work", str(tmp_path / "work")])
    assert code == 0 and not (tmp_path / "work").exists()
    files = sorted(out.iterdir())
    assert [f.suffix for f in files] == [".json", ".md"]
    assert files[0].name.startswith("peers-") and "frames5" in files[0].name
    res = json.loads(files[0].read_text())
    assert res["benchmark"] == "peers" and res["settings"]["depth_max_m"] == 4.0
    rows = res["results"]
    assert [r["mode"] for r in rows] == ["legacy-hybrid", "t-hybrid"]
    assert all(r["frames"] == 5 and r["case"] == scene.name for r in rows)
    assert "| t-hybrid | 5 |" in files[1].read_text()


def test_an_absent_recording_is_skipped_with_a_reason(tmp_path):
    code = bench_peers.main(["--source", str(tmp_path / "nowhere"), "--out", str(tmp_path),
                             "--work", str(tmp_path / "work")])
    assert code == 0
    res = json.loads(next(tmp_path.glob("peers-*.json")).read_text())
    assert res["results"] == [{"case": "nowhere", "skipped": res["results"][0]["skipped"]}]
    assert "not present" in res["results"][0]["skipped"]


def test_an_unknown_mode_or_init_is_an_error():
    cam = Camera(np.eye(3), 8, 8)
    with pytest.raises(ValueError, match="unknown mode"):
        tracker("icp", cam)
    with pytest.raises(ValueError, match="unknown init"):
        tracker("t-hybrid", Camera(np.eye(3), 8, 8, init="zero"))


def test_a_split_runs_its_scenes(tmp_path, monkeypatch):
    """``--split report`` asks for the split's wide-family scenes (narrowed by ``--seeds``, the
    split's run seeds), the way the pipeline benchmark does, and says so in the Markdown."""
    asked = []

    def fake(name, case, sets, cache, work, modes, depth_max, seed=None, init="identity",
             family="default"):
        asked.append((name, family, seed))
        return [{"case": name, "scene": f"{family}/{seed}", "mode": m, "frames": 3,
                 "ate_rmse_cm": 0.5 + seed / 1000, "failures": 0} for m in modes]

    monkeypatch.setattr(bench_peers, "run_case", fake)
    out = tmp_path / "results"
    assert bench_peers.main(["--split", "report", "--case", "noisy", "--modes", "legacy-hybrid",
                             "--out", str(out), "--work", str(tmp_path / "w")]) == 0
    assert asked == [("noisy", "wide", 100), ("noisy", "wide", 101), ("noisy", "wide", 102)]
    md = next(out.glob("peers-*-report-noisy-*.md")).read_text()
    assert md.startswith("Split `report`") and "Settings were not chosen on these scenes." in md
    assert "| noisy | wide/101 | legacy-hybrid |" in md
    assert "| noisy (mean of 3) |" in md
    asked.clear()
    assert bench_peers.main(["--split", "report", "--seeds", "101", "--case", "clean",
                             "--modes", "legacy-hybrid", "--out", str(out),
                             "--work", str(tmp_path / "w")]) == 0
    assert asked == [("clean", "wide", 101)]
    asked.clear()
    assert bench_peers.main(["--seeds", "3", "--case", "clean", "--modes", "legacy-hybrid",
                             "--out", str(out), "--work", str(tmp_path / "w")]) == 0
    assert asked == [("clean", "default", 3)]
