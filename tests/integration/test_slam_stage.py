"""The slam stage: outputs, a killed run resumes to the same numbers, bad checkpoints."""

import json
from pathlib import Path

import numpy as np
import torch

from pipeline.io.checkpoints import list_checkpoints
from pipeline.io.mcap_io import ScanReader
from pipeline.io.trajectory import read_tum
from tests.helpers import assert_one_line_error, copy_sources, kill_cli_after, run_cli, tiny_scene

FAST = ["--set", "mapping.iters_first=4", "--set", "mapping.iters=2", "--set", "tracking.iters=2",
        "--set", "tracking.pixels=128", "--set", "mapping.pixels=256",
        "--set", "pixeldb.per_frame=500", "--set", "slam.checkpoint.every=2"]


def _ingested(tmp_path, capsys, name="ws", frames=8):
    scene = tiny_scene(tmp_path, frames=frames, name=f"scene-{name}")
    ws = tmp_path / name
    code, _, err = run_cli(capsys, "ingest", scene, ws, "--recipe", "synthetic")
    assert code == 0, err
    return scene, ws


def _model(ws: Path) -> dict:
    return torch.load(ws / "slam" / "model.pt", weights_only=True)


def test_slam_outputs(tmp_path, capsys):
    _, ws = _ingested(tmp_path, capsys)
    code, out, err = run_cli(capsys, "slam", ws, *FAST)
    assert code == 0, err
    t, poses = read_tum(ws / "slam" / "trajectory.txt")
    assert len(t) == 8 and np.allclose(poses[0], np.eye(4))
    t_scan = [f.timestamp for f in ScanReader(ws / "ingest" / "scan.mcap")]
    np.testing.assert_allclose(t, t_scan, atol=1e-6)
    rec = json.loads((ws / "manifest.json").read_text())["stages"]["slam"]
    assert rec["status"] == "done" and rec["result"]["frames"] == 8
    assert rec["result"]["voxels"] > 0 and rec["result"]["model_mb"] > 0
    prof = rec["result"]["profile_ms_per_frame"]
    for section in ("encode", "pixeldb", "track_forward", "track_backward", "track_optimiser",
                    "map_forward", "map_backward", "map_optimiser", "selection",
                    "checkpoint_io"):
        assert prof[section] > 0, section
    assert len(rec["result"]["frame_ms_per_hundred"]) == 1
    assert (ws / "slam" / "poses.mcap").stat().st_size > 0
    ckpts = ws / "checkpoints" / "slam"
    assert not ckpts.exists() or not any(ckpts.rglob("*.pt"))
    code, out, _ = run_cli(capsys, "slam", ws, *FAST)
    assert code == 0 and "up to date" in out


def test_slam_reruns_for_its_own_code_only(tmp_path, capsys, monkeypatch):
    """A report.py edit leaves a done slam pass current; a render.py edit reruns it (the code
    version is read from copies of the tree, never from an edited real one)."""
    from pipeline import code_version

    _, ws = _ingested(tmp_path, capsys, frames=2)
    code, _, err = run_cli(capsys, "slam", ws, *FAST)
    assert code == 0, err
    monkeypatch.setattr(code_version, "PROJECT_ROOT",
                        copy_sources(tmp_path / "src-a", edit="pipeline/report/report.py"))
    code, out, err = run_cli(capsys, "slam", ws, *FAST)
    assert code == 0 and "up to date" in out, err
    monkeypatch.setattr(code_version, "PROJECT_ROOT",
                        copy_sources(tmp_path / "src-b", edit="spslam/render.py"))
    code, out, err = run_cli(capsys, "slam", ws, *FAST)
    assert code == 0 and "up to date" not in out, err
    assert json.loads((ws / "manifest.json").read_text())["stages"]["slam"]["status"] == "done"


def test_slam_without_ingest_is_one_line(tmp_path, capsys):
    code, _, err = run_cli(capsys, "slam", tmp_path / "empty-ws")
    assert_one_line_error(code, err, "ingest")


def _assert_same_result(ws_a: Path, ws_b: Path) -> None:
    traj = Path("slam", "trajectory.txt")
    assert (ws_a / traj).read_text() == (ws_b / traj).read_text()
    ma, mb = _model(ws_a), _model(ws_b)
    assert ma.keys() == mb.keys()
    for k in ma:
        assert torch.equal(ma[k], mb[k]), k
    # the per-frame stats but the timings: the health measures and flags use running statistics
    # that the state dict carries across the resume
    rows_a, rows_b = (_untimed_rows(ws / "slam" / "frames.csv") for ws in (ws_a, ws_b))
    assert rows_a == rows_b and "flags" in rows_a[0] and "loss_ratio" in rows_a[0]
    ha, hb = (json.loads((ws / "manifest.json").read_text())["stages"]["slam"]["result"]["health"]
              for ws in (ws_a, ws_b))
    assert ha == hb


def _untimed_rows(path: Path) -> list[dict]:
    import csv

    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if not k.endswith("_ms")} for r in csv.DictReader(f)]


def _killed_after_two_checkpoints(tmp_path, capsys, frames: int) -> tuple[Path, Path]:
    """(ws_a, ws_b): ws_a's slam pass done uninterrupted, ws_b's killed right after its second
    checkpoint (frame 4) is complete."""
    _, ws_a = _ingested(tmp_path, capsys, "ws_a", frames=frames)
    code, _, err = run_cli(capsys, "slam", ws_a, *FAST)
    assert code == 0, err
    _, ws_b = _ingested(tmp_path, capsys, "ws_b", frames=frames)
    kill_cli_after(["slam", ws_b, *FAST], "pipeline.io.checkpoints:save_checkpoint", calls=2)
    assert json.loads((ws_b / "manifest.json").read_text())["stages"]["slam"]["status"] == "running"
    return ws_a, ws_b


def test_killed_slam_resumes_to_identical_result(tmp_path, capsys):
    ws_a, ws_b = _killed_after_two_checkpoints(tmp_path, capsys, frames=8)
    code, out, err = run_cli(capsys, "slam", ws_b, *FAST)
    assert code == 0, err
    assert "resuming from checkpoint at frame 4" in out
    _assert_same_result(ws_a, ws_b)


def test_corrupt_newest_checkpoint_falls_back(tmp_path, capsys):
    """A damaged newest checkpoint is skipped with a warning; the run resumes from the older one
    and ends with the numbers of an uninterrupted run."""
    ws_a, ws_b = _killed_after_two_checkpoints(tmp_path, capsys, frames=6)
    (ck,) = (ws_b / "checkpoints" / "slam").iterdir()
    assert [p.name for p in list_checkpoints(ck)] == ["ckpt-00000002.pt", "ckpt-00000004.pt"]
    (ck / "ckpt-00000004.pt").write_bytes(b"garbage")  # its recorded hash no longer matches
    code, out, err = run_cli(capsys, "slam", ws_b, *FAST)
    assert code == 0, err
    assert "ckpt-00000004.pt: checkpoint is corrupt" in out and "skipped" in out
    assert "resuming from checkpoint at frame 2" in out
    _assert_same_result(ws_a, ws_b)
    assert not ck.exists()


def test_slam_tracks_a_tiny_generated_sequence(tmp_path, capsys):
    """Paper settings on 20 frames at 160x120: the trajectory must follow the ground truth."""
    from spslam.traj_metrics import ate

    scene = tiny_scene(tmp_path, frames=20, width=160, height=120, name="scene-track")
    ws = tmp_path / "ws"
    code, _, err = run_cli(capsys, "ingest", scene, ws, "--recipe", "synthetic")
    assert code == 0, err
    code, _, err = run_cli(capsys, "slam", ws)
    assert code == 0, err
    t_est, p_est = read_tum(ws / "slam" / "trajectory.txt")
    t_gt, p_gt = read_tum(scene / "groundtruth.txt")
    res = ate(t_est, p_est, t_gt, p_gt)
    travelled = np.linalg.norm(np.diff(p_gt[:, :3, 3], axis=0), axis=1).sum()
    assert res.matched == 20
    assert travelled > 0.1  # the camera really moves
    assert res.rmse < 0.015, f"ATE {res.rmse * 100:.2f} cm over {travelled * 100:.0f} cm of path"


def test_bad_encoder_weights_are_one_line(tmp_path, capsys):
    from spslam.encoder import load_encoder, save_encoder

    _, ws = _ingested(tmp_path, capsys, frames=2)
    bad = tmp_path / "enc.pt"
    save_encoder(bad, load_encoder("random", 0), {"seed": 0})
    bad.write_bytes(bad.read_bytes()[:-1] + b"x")
    code, _, err = run_cli(capsys, "slam", ws, *FAST, "--set", f"encoder.weights={bad}")
    assert_one_line_error(code, err, "enc.pt", "sha256")
    code, _, err = run_cli(capsys, "slam", ws, *FAST, "--set", "encoder.init=zeros")
    assert_one_line_error(code, err, "encoder.init")


def test_random_embedding_ablation_runs(tmp_path, capsys):
    _, ws = _ingested(tmp_path, capsys, frames=2)
    code, _, err = run_cli(capsys, "slam", ws, *FAST, "--set", "encoder.init=normal",
                           "--set", "tracking.enabled=false")
    assert code == 0, err
    emb = _model(ws)["volume.embeddings"]
    assert emb.shape[0] > 0 and 0.005 < float(emb.std()) < 0.05
