"""The mesh stage on a tiny generated, ingested and slammed scene."""

import json
import shutil
import time

import numpy as np
import pytest
import torch
import trimesh

from pipeline.errors import PipelineError
from pipeline.recipes import load_recipe
from pipeline.stages import ingest, mesh, slam
from pipeline.workspace import ARTIFACTS, Workspace
from tests.helpers import tiny_scene

# small, but enough mapping for the decoders to learn a zero crossing
FAST = ["mapping.iters_first=30", "mapping.iters=4", "tracking.iters=2", "tracking.pixels=128",
        "mapping.pixels=256", "pixeldb.per_frame=500", "slam.checkpoint.every=100"]

def _slammed(tmp_path, frames=6, width=64, height=48, sets=FAST):
    scene = tiny_scene(tmp_path, frames=frames, width=width, height=height)
    cfg = load_recipe("synthetic", sets)
    ws = Workspace(tmp_path / "ws")
    def quiet(msg: str) -> None:
        pass

    ingest.run(ws, cfg, scene, log=quiet)
    t0 = time.perf_counter()
    slam.run(ws, cfg, log=quiet)
    return scene, ws, cfg, time.perf_counter() - t0


def test_mesh_stage_outputs_and_rerun(tmp_path):
    _, ws, cfg, slam_s = _slammed(tmp_path)
    lines = []
    t0 = time.perf_counter()
    res = mesh.run(ws, cfg, log=lines.append)
    mesh_s = time.perf_counter() - t0
    print(f"\nslam {slam_s:.2f} s, mesh {mesh_s:.2f} s ({100 * mesh_s / slam_s:.1f} %)")
    assert not res.skipped and res.faces > 0
    assert any("marching cubes" in ln for ln in lines) and any("culling" in ln for ln in lines)
    for name in ("raw", "mesh"):
        m = trimesh.load(res.out_dir / ARTIFACTS["mesh"][name], process=False)
        assert len(m.faces) > 0
        colours = m.visual.vertex_colors
        assert colours.shape == (len(m.vertices), 4) and colours[:, :3].std() > 0
    raw = trimesh.load(res.out_dir / "mesh_raw.ply", process=False)
    final = trimesh.load(res.out_dir / "mesh.ply", process=False)
    stats = json.loads((res.out_dir / "mesh_stats.json").read_text())
    assert stats["raw"] == {"vertices": len(raw.vertices), "faces": len(raw.faces)}
    assert stats["final"] == {"vertices": len(final.vertices), "faces": len(final.faces)}
    removed = stats["culled"]["faces"] + sum(n for k, n in stats["cleaned"].items()
                                             if k.endswith("_faces"))
    assert stats["raw"]["faces"] - removed == stats["final"]["faces"]
    prov = json.loads((res.out_dir / "provenance.json").read_text())
    assert prov["stage"] == "mesh" and prov["config"]["mesh"]["cull"] == "frustum+depth"
    assert ws.record("mesh")["status"] == "done"
    again = mesh.run(ws, cfg, log=lines.append)
    assert again.skipped and "up to date" in lines[-1]
    before = {n: (res.out_dir / n).read_bytes() for n in ("mesh_raw.ply", "mesh.ply")}
    forced = mesh.run(ws, cfg, force=True, log=lines.append)
    assert not forced.skipped  # a rerun (e.g. after a kill) gives the same bytes
    assert all((res.out_dir / n).read_bytes() == b for n, b in before.items())


def test_mesh_stage_bad_inputs(tmp_path):
    ws = Workspace(tmp_path / "empty")
    cfg = load_recipe("synthetic", FAST)
    with pytest.raises(PipelineError, match="slam"):
        mesh.run(ws, cfg, log=lambda m: None)
    _, ws, cfg, _ = _slammed(tmp_path)
    with pytest.raises(PipelineError, match="mesh.cull"):
        mesh.run(ws, load_recipe("synthetic", FAST + ["mesh.cull=nope"]), log=lambda m: None)
    model = ws.artifact("slam", "model")
    state = torch.load(model, weights_only=True)
    empty = {k: (v[:0] if k.startswith("volume.") else v) for k, v in state.items()}
    torch.save(empty, model)
    with pytest.raises(PipelineError, match="no surface"):
        mesh.run(ws, cfg, log=lambda m: None)
    model.write_bytes(b"not a model")
    with pytest.raises(PipelineError, match="unreadable model"):
        mesh.run(ws, cfg, log=lambda m: None)
    assert ws.record("mesh")["status"] == "failed" and not ws.stage_dir("mesh").exists()


@pytest.mark.slow
def test_mesh_f1_on_generated_scene(tmp_path):
    """Paper settings on 20 frames at 160x120: F1 at 5 cm of the mesh, moved into the ground-truth
    world by the first frame (the slam world is the first camera's), against the GT mesh culled to
    the GT cameras (the slam pass takes about a minute on 2 cores)."""
    from pipeline.io.mcap_io import ScanReader
    from pipeline.io.trajectory import read_tum
    from spslam.recon_metrics import cull_to_cameras, reconstruction_metrics
    from spslam.traj_metrics import ate

    # Pinned to the seeded random encoder this threshold was set with. Measured on this scene
    # (2026-12-13): the shipped pretrained weights track it worse (ATE 1.36 vs 0.71 cm, F1 75.1 vs
    # 94.1 %), while with ground-truth poses they map it to F1 99.9 %; see the README's status.
    scene, ws, cfg, slam_s = _slammed(tmp_path, 20, 160, 120, sets=("encoder.weights=random",))
    t0 = time.perf_counter()
    res = mesh.run(ws, cfg, log=print)
    mesh_s = time.perf_counter() - t0
    reader = ScanReader(ws.artifact("ingest", "scan"))
    t_gt, p_gt = read_tum(scene / "groundtruth.txt")
    t_est, p_est = read_tum(ws.artifact("slam", "trajectory"))
    traj = ate(t_est, p_est, t_gt, p_gt)
    depth = np.stack([f.depth for f in reader])
    gt = cull_to_cameras(trimesh.load(scene / "mesh.ply", process=False), p_gt,
                         reader.info.K, reader.info.width, reader.info.height, depth_maps=depth)
    pred = trimesh.load(res.out_dir / "mesh.ply", process=False)
    anchor = p_gt[0] @ np.linalg.inv(p_est[0])
    pred_v = pred.vertices @ anchor[:3, :3].T + anchor[:3, 3]
    r = reconstruction_metrics((pred_v, pred.faces), gt, n=100_000, threshold=0.05)
    print(f"\nslam {slam_s:.1f} s, mesh {mesh_s:.1f} s ({100 * mesh_s / slam_s:.1f} %); "
          f"ATE {traj.rmse * 100:.2f} cm; F1 {r.f1_pct:.2f} % (precision {r.precision_pct:.2f} %, "
          f"recall {r.recall_pct:.2f} %; accuracy {r.accuracy_cm:.2f} cm, completion "
          f"{r.completion_cm:.2f} cm); {res.stats}")
    assert r.f1_pct > 90.0


def test_killed_mesh_leaves_no_done_record_and_reruns_identically(tmp_path, capsys):
    from tests.helpers import kill_cli_after, run_cli

    _, ws_a, cfg, _ = _slammed(tmp_path)
    ws = Workspace(tmp_path / "ws_b")
    shutil.copytree(ws_a.root, ws.root)
    code, _, err = run_cli(capsys, "mesh", ws_a.root)
    assert code == 0, err
    done = {n: (ws_a.root / "mesh" / n).read_bytes() for n in ("mesh_raw.ply", "mesh.ply")}

    # killed once the raw mesh is in the temp folder, before the culled one is written
    kill_cli_after(["mesh", ws.root], "pipeline.stages.mesh:_write_ply", calls=1)
    (tmp,) = ws.root.glob(".tmp-mesh-*")
    assert (tmp / "mesh_raw.ply").is_file() and not (tmp / "mesh.ply").exists()
    rec = json.loads((ws.root / "manifest.json").read_text())["stages"]["mesh"]
    assert rec["status"] == "running" and not (ws.root / "mesh").exists()
    code, _, err = run_cli(capsys, "mesh", ws.root)
    assert code == 0, err
    assert json.loads((ws.root / "manifest.json").read_text())["stages"]["mesh"]["status"] == \
        "done"
    assert not any(ws.root.glob(".tmp-mesh-*"))
    for name, data in done.items():
        assert (ws.root / "mesh" / name).read_bytes() == data, name
