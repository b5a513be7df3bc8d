"""The eval stage: the TUM reference ATE, the external mode's files, the workspace mode on a tiny
slammed scene (ATE, run and rendering metrics, skip on rerun, self-contained report), bad input."""

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pipeline.errors import InputError
from pipeline.workspace import ARTIFACTS, Workspace
from spslam.config import EvalConfig
from tests.helpers import tiny_scene

DATA = Path(__file__).resolve().parents[1] / "data" / "tum-trajectories"
EST, GT = DATA / "fr2_desk_ORB.txt", DATA / "fr2_desk_groundtruth.txt"
FAST = {"mapping": {"iters_first": 4, "iters": 2},
        "tracking": {"iters": 2, "iters_no_velocity": 0, "pixels": 128},
        "pixeldb": {"per_frame": 500}}


def _srcs(html: str) -> list[str]:
    return re.findall(r"src=['\"]([^'\"]*)", html)


def test_tum_reference_ate():
    from pipeline.stages.evaluate import evaluate

    m = evaluate(EST, GT, options=EvalConfig())
    assert m["ate"]["rmse"] == pytest.approx(0.0081, abs=1e-4)
    assert m["ate"]["protocol"]["align"] == "se3" and m["ate"]["matched"] > 2000
    assert m["rpe"]["pairs"] > 0 and m["reconstruction"] is None
    json.dumps(m, allow_nan=False)  # plain, strict JSON
    sim3 = evaluate(EST, GT, options=EvalConfig(align="sim3"))
    assert sim3["ate"]["rmse"] <= m["ate"]["rmse"] + 1e-12


def _box(shift=0.0):
    b = trimesh.creation.box(extents=(1.0, 0.8, 0.6))
    b.apply_translation((shift, 0, 0))
    return b


def test_external_mode_writes_every_file(tmp_path):
    from pipeline.stages.evaluate import evaluate, run_external

    a = evaluate(EST, GT)["ate"]  # the estimate's world -> ground-truth world
    R, t = np.array(a["rotation"]), np.array(a["translation"])
    opts = EvalConfig(recon_points=5000, mesh_align="trajectory")
    _box().export(tmp_path / "gt.ply")
    pred = _box(0.01)  # 1 cm off in the ground-truth frame, stored in the estimate's frame
    pred.vertices = (pred.vertices - t) @ R
    pred.export(tmp_path / "pred.ply")
    out = tmp_path / "out"
    m = run_external(EST, tmp_path / "pred.ply", GT, tmp_path / "gt.ply", out, opts, log=print)
    names = ARTIFACTS["eval"]
    for k in ("metrics", "report_md", "report_html", "plot_trajectory", "plot_ate", "plot_mesh"):
        assert (out / names[k]).is_file(), k
    saved = json.loads((out / names["metrics"]).read_text())
    assert saved["ate"]["rmse"] == pytest.approx(m["ate"]["rmse"])
    r = saved["reconstruction"]
    assert r["f1_pct"] > 90 and "ATE se3" in r["protocol"]["pred_transform"]
    assert r["protocol"]["gt_culling"].startswith("none")
    html = (out / names["report_html"]).read_text()
    assert all(s.startswith("data:image/png") for s in _srcs(html)) and "mesh_accuracy.png" in html
    assert not list(tmp_path.glob(".tmp-*"))
    _box(0.01).export(tmp_path / "pred_gt_frame.ply")
    raw = run_external(EST, tmp_path / "pred_gt_frame.ply", GT, tmp_path / "gt.ply", out,
                       EvalConfig(recon_points=5000, mesh_align="none"), log=print)
    assert raw["reconstruction"]["f1_pct"] > 90
    assert raw["reconstruction"]["protocol"]["pred_transform"] == "none"
    run_external(EST, None, GT, None, out, opts, log=print)  # replaces the folder atomically
    assert not (out / names["plot_mesh"]).exists()


def test_bad_trajectories_name_the_file(tmp_path):
    from pipeline.stages.evaluate import evaluate, run_external

    missing = tmp_path / "nope.txt"
    with pytest.raises(InputError, match="nope.txt"):
        evaluate(missing, GT)
    bad = tmp_path / "bad.txt"
    bad.write_text("1.0 0 0 0 0 0 0 1\n2.0 zero 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match="bad.txt.*line 2"):
        evaluate(bad, GT)
    nan = tmp_path / "nan.txt"
    nan.write_text("1.0 nan 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match="nan.txt"):
        evaluate(nan, GT)
    far = tmp_path / "far.txt"
    far.write_text("".join(f"{i}.0 0 0 0 0 0 0 1\n" for i in range(5)))
    with pytest.raises(InputError, match="far.txt.*no timestamps"):
        evaluate(far, GT)
    empty_mesh = tmp_path / "empty.ply"
    trimesh.Trimesh(vertices=np.zeros((3, 3)), faces=np.zeros((0, 3), int)).export(empty_mesh)
    with pytest.raises(InputError, match="empty.ply"):
        run_external(None, empty_mesh, None, empty_mesh, tmp_path / "o", EvalConfig())
    with pytest.raises(InputError, match="--gt-traj"):
        run_external(EST, None, None, None, tmp_path / "o", EvalConfig())
    with pytest.raises(InputError, match="nothing to evaluate"):
        run_external(None, None, None, None, tmp_path / "o", EvalConfig())
    assert not (tmp_path / "o").exists()


def test_workspace_mode(tmp_path):
    from pipeline.recipes import load_recipe
    from pipeline.stages import evaluate, ingest, slam
    from spslam.config import from_dict, to_dict

    scene = tiny_scene(tmp_path, frames=6, name="scene-eval")
    base = to_dict(load_recipe("synthetic", ()))
    for section, values in {**FAST, "eval": {"heldout_every": 3, "recon_points": 2000}}.items():
        base[section].update(values)
    cfg = from_dict(base)
    ws = Workspace(tmp_path / "ws")
    ingest.run(ws, cfg, scene, log=print)
    slam.run(ws, cfg, log=print)
    lines = []
    m = evaluate.run(ws, cfg, log=lines.append)
    out = ws.stage_dir("eval")
    saved = json.loads((out / ARTIFACTS["eval"]["metrics"]).read_text())
    assert saved == m
    assert m["ate"]["matched"] == 6 and m["ate"]["rmse"] < 0.05
    assert m["inputs"]["estimate_from"] == "slam" and m["inputs"]["gt_traj_from"] == "scan"
    assert (out / ARTIFACTS["eval"]["gt_trajectory"]).is_file()
    assert m["inputs"]["gt_traj"] == str(out / ARTIFACTS["eval"]["gt_trajectory"])
    run = m["run"]
    assert set(run["stages"]) >= {"ingest", "slam"} and run["stages"]["slam"]["wall_s"] > 0
    assert run["frames"] == 6 and run["track_ms_per_iter"] > 0 and run["map_ms_per_iter"] > 0
    assert run["tracking_fps"] > run["average_fps"] > 0 and "tracking_fps" in run["definitions"]
    assert run["model_params"] > 0
    assert run["model_mb"] == pytest.approx(4e-6 * run["model_params"], abs=1e-3)
    rend = m["rendering"]
    assert [f["frame"] for f in rend["per_frame"]] == [2, 5]
    # a barely trained field (FAST settings): finite numbers, not good ones
    assert 0 < rend["depth_l1_cm"] < 100 and 0 < rend["psnr_db"] < 60 and rend["frames"] == 2
    assert rend["protocol"]["heldout_excluded_from_mapping"] is False  # mapping.heldout_every 0
    html = (out / ARTIFACTS["eval"]["report_html"]).read_text()
    srcs = _srcs(html)  # trajectory, ATE, tracking, and the held-out frames beside their rendering
    assert len(srcs) == 4 and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert "frames.png" in html and (out / ARTIFACTS["eval"]["plot_frames"]).is_file()
    assert ws.record("eval")["status"] == "done" and "ATE RMSE" in lines[-1]
    again = []
    assert evaluate.run(ws, cfg, log=again.append) == m
    assert "up to date" in again[-1]
    changed = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, align="none"))
    m2 = evaluate.run(ws, changed, log=print)
    assert m2["ate"]["protocol"]["align"] == "none"


def test_culling_to_cameras_enters_the_protocol(tmp_path):
    """A camera 2 m in front of one face of a box sees only that face: the culled ground truth
    is that face (the depth test hides the rest): a prediction of only that face completes it."""
    from pipeline.stages.evaluate import evaluate

    gt = _box()
    gt.export(tmp_path / "gt.ply")
    front_faces = gt.faces[gt.face_normals[:, 2] < -0.5]
    front = trimesh.Trimesh(gt.vertices, front_faces, process=False)
    front.export(tmp_path / "front.ply")
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    T = np.eye(4)
    T[2, 3] = -2.0  # looking along +z at the face z = -0.3
    depth = np.full((48, 64), 1.7)  # the front face; the rest of the box is behind it
    cams = {"poses": T[None], "K": K, "width": 64, "height": 48, "depth": lambda i: depth}
    o = EvalConfig(recon_points=3000)
    m = evaluate(None, None, tmp_path / "front.ply", tmp_path / "gt.ply", o, cameras=cams)
    cull = m["reconstruction"]["protocol"]["gt_culling"]
    assert cull["faces_before"] == 12 and cull["faces_after"] == 2
    assert m["reconstruction"]["recall_pct"] > 99
    plain = evaluate(None, None, tmp_path / "front.ply", tmp_path / "gt.ply", o)
    assert plain["reconstruction"]["recall_pct"] < 50


def test_eval_culls_with_gt_traj_when_the_scan_has_no_poses(tmp_path, capsys):
    """A scan ingested without ground-truth poses (a ROS bag, say) plus --gt-traj: the ground
    truth mesh is culled with those poses; without them eval warns, loudly and in the report."""
    from tests.helpers import run_cli
    from tests.integration.test_run_chain import FAST as CHAIN_FAST

    scene = tiny_scene(tmp_path, frames=6, name="scene-nogt")
    gt_traj = tmp_path / "gt.txt"
    (scene / "groundtruth.txt").rename(gt_traj)
    ws = tmp_path / "ws"
    sets = [a for s in CHAIN_FAST + ["eval.recon_points=2000"] for a in ("--set", s)]
    code, out, err = run_cli(capsys, "run", scene, ws, "--recipe", "synthetic", "--to", "mesh",
                             *sets)
    assert code == 0, err
    code, out, err = run_cli(capsys, "eval", ws, "--gt-traj", gt_traj)
    assert code == 0, err
    m = json.loads((ws / "eval" / "metrics.json").read_text())
    cull = m["reconstruction"]["protocol"]["gt_culling"]
    assert isinstance(cull, dict), cull
    assert cull["cameras"] == 6 and cull["poses_from"].startswith("gt_traj")
    assert cull["depth_test"] and cull["faces_after"] < cull["faces_before"]
    assert m["inputs"]["gt_mesh_from"] == "source" and m["warnings"] == []
    assert "WARNING" not in out
    code, out, err = run_cli(capsys, "eval", ws, "--force")  # no poses at all: cannot cull
    assert code == 0, err
    m = json.loads((ws / "eval" / "metrics.json").read_text())
    assert m["reconstruction"]["protocol"]["gt_culling"].startswith("none: the scan carries no")
    assert len(m["warnings"]) == 1 and "NOT culled" in m["warnings"][0]
    assert "eval: WARNING: the ground-truth mesh is NOT culled" in out
    assert "NOT culled" in (ws / "eval" / "report.md").read_text()
    assert "NOT culled" in (ws / "eval" / "report.html").read_text()


def test_eval_scores_the_frames_that_have_ground_truth(tmp_path):
    """A recording whose ground truth misses some frames (TUM's motion capture starts after the
    camera): ATE over the frames that have a pose, not no ATE at all."""
    from pipeline.recipes import load_recipe
    from pipeline.stages import evaluate, ingest, slam
    from spslam.config import from_dict, to_dict

    scene = tiny_scene(tmp_path, frames=6, name="scene-partial-gt")
    gt_file = scene / "groundtruth.txt"
    lines = gt_file.read_text().splitlines()
    poses = [i for i, line in enumerate(lines) if line and not line.startswith("#")]
    gt_file.write_text("\n".join(s for i, s in enumerate(lines) if i not in poses[:2]) + "\n")
    base = to_dict(load_recipe("synthetic", ()))
    for section, values in {**FAST, "eval": {"recon_points": 2000}}.items():
        base[section].update(values)
    cfg = from_dict(base)
    ws = Workspace(tmp_path / "ws")
    ingest.run(ws, cfg, scene, log=print)
    slam.run(ws, cfg, log=print)
    m = evaluate.run(ws, cfg, log=print)
    assert m["ate"]["matched"] == 4 and m["ate"]["rmse"] < 0.05
    assert m["inputs"]["gt_traj_from"] == "scan"
