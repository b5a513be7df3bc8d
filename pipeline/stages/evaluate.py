"""Stage ``eval``: trajectory, reconstruction, rendering and run metrics, plots and the report.

Two modes share one protocol (:func:`evaluate`: it reads the files it is given, writes nothing
and returns plain data):

- workspace mode (:func:`run`): the estimate is the refined trajectory when ``refine`` is done,
  else the slam one; the mesh is the mesh stage's when done; the ground truth defaults to what
  the scan carries (its poses; the mesh its source names, e.g. ``synth``'s ``mesh.ply``). The
  ground-truth mesh is culled with the ground-truth poses eval has (``--gt-traj`` matched to the
  scan's frames by timestamp, else the scan's). Run metrics come from the manifest and
  ``frames.csv``; rendering metrics from the slam model on held-out frames (three of them also
  as pictures); ``health`` is the slam stage's scan verdict (no ground truth needed), at the top
  of the report too. Outputs go to ``WS/eval/`` through ``ws.run_stage``.
- external mode (:func:`run_external`): any system's TUM trajectory and mesh against given ground
  truth, written atomically into a folder of the user's choice (no cameras: no culling).

The report shows the predicted mesh coloured by its error (:mod:`pipeline.report.report_pictures`).
A protocol step that cannot be applied (an unculled ground-truth mesh) is a warning in
``metrics.json`` (``warnings``), at the top of the report, and on the console.

Poses are camera-to-world in the OpenCV camera frame; trajectories are TUM files.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path
from typing import Callable

import numpy as np
import trimesh

from pipeline.errors import InputError
from pipeline.io.loaders import load_field, read_mesh
from pipeline.io.mcap_io import DepthStream, ScanReader
from pipeline.io.trajectory import read_tum, write_tum
from pipeline.provenance import provenance, write_provenance
from pipeline.report import report
from pipeline.report.report_pictures import mesh_error_views
from pipeline.report.run_metrics import (
    DEFINITIONS,
    loop_costs,
    model_size,
    read_frame_rows,
    stage_costs,
)
from pipeline.workspace import ARTIFACTS, Workspace, replace_dir, sha256_json
from spslam.config import Config, EvalConfig, to_dict
from spslam.hashing import sha256_file
from spslam.recon_metrics import cull_to_cameras, reconstruction_metrics
from spslam.render_metrics import psnr, render_frame_metrics
from spslam.traj_metrics import associate, ate, rpe

SCHEMA = 1
FRAME_PICTURES = 3  # held-out frames shown beside their rendering in the report


# ---------------------------------------------------------------------------------------------
# inputs


def read_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(N,) stamps and (N, 4, 4) poses of a TUM file; missing, malformed or non-finite is an
    InputError naming the file."""
    t, poses = read_tum(path)
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(poses))):
        raise InputError(path, "NaN or infinite values in the trajectory")
    return t, poses


# ---------------------------------------------------------------------------------------------
# the protocol


def _trajectory_metrics(traj: Path, gt_traj: Path, o: EvalConfig
                        ) -> tuple[dict, np.ndarray | None]:
    """ATE, RPE and per-frame series; plus the mesh transform (estimate -> ground-truth world)."""
    t_est, p_est = read_trajectory(traj)
    t_gt, p_gt = read_trajectory(gt_traj)
    try:
        a = ate(t_est, p_est, t_gt, p_gt, max_diff=o.max_time_diff, align=o.align)
        r = rpe(t_est, p_est, t_gt, p_gt, delta=o.rpe_delta, unit=o.rpe_unit,
                max_diff=o.max_time_diff)
        T = _mesh_transform(a, p_est, p_gt, o.mesh_align)
    except ValueError as e:
        raise InputError(traj, f"cannot be evaluated against {gt_traj}: {e}") from None
    res = {"ate": {**a.to_dict(arrays=False), "estimated_frames": len(t_est),
                   "ground_truth_frames": len(t_gt)},
           "rpe": r.to_dict(arrays=False),
           "series": {"t": t_gt[a.idx_gt].tolist(), "ate_m": a.errors.tolist(),
                      "est_xyz": a.aligned_xyz.tolist(), "gt_xyz": a.gt_xyz.tolist()}}
    return res, T


MESH_ALIGN = ("first_pose", "trajectory", "none")


def _mesh_transform(a, p_est: np.ndarray, p_gt: np.ndarray, mode: str) -> np.ndarray | None:
    """(4, 4) similarity taking the estimate's world to the ground truth's (see
    ``EvalConfig.mesh_align``), or None for ``"none"``."""
    if mode not in MESH_ALIGN:
        raise ValueError(f"mesh_align must be one of {MESH_ALIGN}, got {mode!r}")
    if mode == "none":
        return None
    if mode == "first_pose":
        return p_gt[a.idx_gt[0]] @ np.linalg.inv(p_est[a.idx_est[0]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = a.scale * a.rotation, a.translation
    return T


def _transformed(mesh: trimesh.Trimesh, T: np.ndarray) -> trimesh.Trimesh:
    """A copy of ``mesh`` with vertices ``T[:3, :3] v + T[:3, 3]`` (the input is untouched)."""
    v = np.asarray(mesh.vertices, float) @ T[:3, :3].T + T[:3, 3]
    return trimesh.Trimesh(vertices=v, faces=np.array(mesh.faces), process=False)


NO_CAMERAS = "no camera poses (external mode)"


def culling_warning(why: str) -> str:
    """The warning for a ground-truth mesh that could not be culled, and why."""
    return (f"the ground-truth mesh is NOT culled to what the cameras saw ({why}): accuracy, "
            "completion and F1 count surfaces the recording never observed and are not "
            "comparable with culled results")


def _culled(gt: trimesh.Trimesh, cameras: dict | None, o: EvalConfig, gt_mesh: Path,
            why: str) -> tuple[trimesh.Trimesh, dict]:
    if not o.cull_gt or cameras is None:
        return gt, {"gt_culling": f"none: {'disabled' if not o.cull_gt else why}"}
    culled = cull_to_cameras(gt, cameras["poses"], cameras["K"], cameras["width"],
                             cameras["height"], cameras.get("depth"), o.cull_tolerance)
    if len(culled.faces) == 0:
        raise InputError(gt_mesh, "no face of the ground-truth mesh is seen by any camera")
    return culled, {"gt_culling": {"rule": "face centroid in a camera frustum, not occluded",
                                   "poses_from": cameras.get("poses_from", "given"),
                                   "depth_test": cameras.get("depth") is not None,
                                   "depth_tolerance_m": o.cull_tolerance,
                                   "cameras": int(len(cameras["poses"])),
                                   "faces_before": int(len(gt.faces)),
                                   "faces_after": int(len(culled.faces))}}


def _recon(mesh: Path, gt_mesh: Path, o: EvalConfig, alignment, cameras, seed: int,
           why: str = NO_CAMERAS, up_poses=None) -> tuple[dict, dict | None]:
    pred, gt = read_mesh(mesh), read_mesh(gt_mesh)
    steps = {"pred_transform": "none"}
    if alignment is not None:
        pred = _transformed(pred, alignment)
        how = "first matched pose" if o.mesh_align == "first_pose" else f"ATE {o.align}"
        steps["pred_transform"] = f"estimate world -> ground truth by the {how}"
        steps["pred_transform_matrix"] = alignment.tolist()
    gt, cull = _culled(gt, cameras, o, gt_mesh, why)
    res = reconstruction_metrics(pred, gt, n=o.recon_points, threshold=o.threshold, seed=seed)
    out = res.to_dict()
    out["protocol"] = {**out["protocol"], **steps, **cull}
    return out, mesh_error_views(pred.vertices, pred.faces, gt.vertices, gt.faces, up_poses)


def evaluate(traj: Path | None, gt_traj: Path | None, mesh: Path | None = None,
             gt_mesh: Path | None = None, options: EvalConfig = EvalConfig(),
             cameras: dict | None = None, seed: int = 0, no_cameras_why: str = NO_CAMERAS,
             pictures: dict | None = None) -> dict:
    """The evaluation protocol, shared by the workspace and the external mode.

    Args:
        traj, gt_traj: TUM trajectories (estimate, ground truth); ATE and RPE when both are given.
        mesh, gt_mesh: meshes in metres; reconstruction metrics when both are given. The estimate
            is moved into the ground-truth world first (``options.mesh_align``).
        options: the :class:`spslam.config.EvalConfig` protocol.
        cameras: for culling the ground truth: ``{"poses": (N, 4, 4) ground-truth camera-to-world,
            "K": (3, 3), "width", "height", "depth": None or i -> (H, W) metres, optional
            "poses_from": where the poses come from}``.
        seed: the surface sampling seed.
        no_cameras_why: why ``cameras`` is None, for the warning that the culling is skipped.
        pictures: filled (when given) with the images for the report: ``mesh_views``, the
            predicted mesh coloured by its error
            (:func:`pipeline.report.report_pictures.mesh_error_views`).
    Returns:
        plain JSON-serialisable data: ``ate``, ``rpe``, ``reconstruction`` (each with its
        protocol, None when not computed), ``inputs``, ``series`` (per-frame data for plots) and
        ``warnings`` (protocol steps that could not be applied, one sentence each).
    """
    out: dict = {
        "schema": SCHEMA,
        "warnings": [],
        "ate": None,
        "rpe": None,
        "reconstruction": None,
        "inputs": {
            k: None if v is None else str(v)
            for k, v in (("traj", traj), ("gt_traj", gt_traj), ("mesh", mesh), ("gt_mesh", gt_mesh))
        },
        "options": dataclasses.asdict(options),
        "series": {},
    }
    alignment = None
    if traj is not None and gt_traj is not None:
        res, alignment = _trajectory_metrics(Path(traj), Path(gt_traj), options)
        out["series"].update(res.pop("series"))
        out.update(res)
    if mesh is not None and gt_mesh is not None:
        up_poses = (
            cameras["poses"]
            if cameras
            else (read_trajectory(Path(gt_traj))[1] if gt_traj else None)
        )
        out["reconstruction"], views = _recon(
            Path(mesh), Path(gt_mesh), options, alignment, cameras, seed, no_cameras_why, up_poses
        )
        if pictures is not None:
            pictures["mesh_views"] = views
        if views is None:
            out["warnings"].append("the report's mesh pictures were skipped: open3d, their ray "
                                   "caster, is not installed")
        if options.cull_gt and cameras is None:
            out["warnings"].append(culling_warning(no_cameras_why))
    return out


def log_warnings(metrics: dict, log: Callable[[str], None]) -> None:
    """Each of the protocol's warnings as a loud line of the log (and the console)."""
    for w in metrics.get("warnings") or []:
        log(f"eval: WARNING: {w}")


def run_external(
    traj: Path | None,
    mesh: Path | None,
    gt_traj: Path | None,
    gt_mesh: Path | None,
    out_dir: Path,
    options: EvalConfig = EvalConfig(),
    log: Callable[[str], None] = print,
) -> dict:
    """Evaluate a third-party result with the same protocol; write the same files into
    ``out_dir`` atomically (a temp folder next to it, then a rename). Returns the metrics."""
    if (traj is None) != (gt_traj is None) or (mesh is None) != (gt_mesh is None):
        missing = (
            "--gt-traj"
            if traj is not None and gt_traj is None
            else ("--traj" if gt_traj is not None and traj is None else "--mesh / --gt-mesh pair")
        )
        raise InputError(out_dir, f"incomplete inputs: {missing} missing")
    if traj is None and mesh is None:
        raise InputError(
            out_dir, "nothing to evaluate: give --traj/--gt-traj and/or --mesh/--gt-mesh"
        )
    pictures: dict = {}
    metrics = evaluate(traj, gt_traj, mesh, gt_mesh, options, pictures=pictures)
    log_warnings(metrics, log)
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.with_name(f".tmp-{out_dir.name}-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        report.write_outputs(tmp, metrics, pictures=pictures)
        replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    page = out_dir / ARTIFACTS["eval"]["report_html"]
    log(f"eval: {report.headline(metrics)}; report in {page}")
    return metrics


# ---------------------------------------------------------------------------------------------
# workspace mode

EVAL_SECTIONS = ("seed", "device", "eval", "volume", "triplane", "decoder", "render")


def _done_artifact(ws: Workspace, stage: str, name: str) -> tuple[Path, str] | None:
    """``(path, sha256)`` of a done stage's artifact, or None when the stage is not done."""
    rec = ws.record(stage)
    if not rec or rec.get("status") != "done" or name not in ARTIFACTS.get(stage, {}):
        return None
    return ws.artifact(stage, name), rec["outputs"][ARTIFACTS[stage][name]]


def _upstream(ws: Workspace, stage: str, name: str) -> tuple[Path, str]:
    """``(path, sha256)`` of an artifact of a stage that must be done (StageError otherwise)."""
    ws.require_done(stage)
    got = _done_artifact(ws, stage, name)
    assert got is not None, f"{stage} has no artifact {name}"
    return got


def _scan_ground_truth(reader: ScanReader, every: int) -> tuple[list, list, list]:
    """One pass over the scan: (stamps, ground-truth poses or None, held-out frames)."""
    stamps, poses, held = [], [], []
    for f in reader:
        stamps.append(f.timestamp)
        poses.append(f.pose_gt)
        if every >= 1 and (f.index + 1) % every == 0:
            held.append(f)
    return stamps, poses, held


def _cameras(
    reader: ScanReader, stamps: list, scan_poses: list, gt_traj: Path | None, o: EvalConfig
) -> tuple[dict | None, str]:
    """The ground-truth cameras that cull the ground-truth mesh, from ``gt_traj`` when given
    (matched to the scan's frames by timestamp) else from the poses the scan carries; or None
    and why not."""
    if gt_traj is not None:
        t_gt, p_gt = read_trajectory(gt_traj)
        i_scan, i_gt = associate(np.asarray(stamps, float), t_gt, max_diff=o.max_time_diff)
        if len(i_scan) == 0:
            return None, f"no scan frame within {o.max_time_diff} s of a pose of {gt_traj}"
        order = np.argsort(i_scan)  # DepthStream reads forward
        frames, poses, source = i_scan[order], p_gt[i_gt[order]], f"gt_traj {gt_traj}"
    elif any(p is not None for p in scan_poses):
        frames = np.array([i for i, p in enumerate(scan_poses) if p is not None])
        poses, source = np.stack([scan_poses[i] for i in frames]), "scan"
    else:
        return None, "the scan carries no ground-truth poses and no --gt-traj was given"
    stream = DepthStream(reader)
    return {
        "poses": poses,
        "K": reader.info.K,
        "width": reader.info.width,
        "height": reader.info.height,
        "depth": lambda j: stream(int(frames[j])),
        "poses_from": source,
    }, ""


def source_gt_mesh(scan: Path) -> Path | None:
    """The ground-truth mesh the scan's source carries (recorded by ingest), when it exists. A
    damaged scan gives None here; reading its frames names the problem."""
    try:
        path = ScanReader(scan).info.raw.get("gt_mesh")
    except InputError:
        return None
    return Path(path) if isinstance(path, str) and Path(path).is_file() else None


def _rendering(held: list, traj: Path, field, cfg: Config, info, pictures: dict) -> dict | None:
    """Depth L1 / PSNR on the held-out frames, rendered from their estimated poses; the first,
    middle and last of them also as images, in ``pictures["frames"]``."""
    if not held:
        return None
    t_est, p_est = read_trajectory(traj)
    ie, ig = associate(t_est, [f.timestamp for f in held], max_diff=1e-3)
    shown = (
        {int(k) for k in np.linspace(0, len(ie) - 1, FRAME_PICTURES).round()} if len(ie) else set()
    )
    per_frame, pictures["frames"] = [], []
    for k, (e, g) in enumerate(zip(ie, ig, strict=True)):
        f = held[g]
        m = render_frame_metrics(
            field,
            f.rgb,
            f.depth,
            info.K,
            p_est[e],
            cfg,
            stride=cfg.eval.render_stride,
            images=k in shown,
        )
        if k in shown:
            pictures["frames"].append(
                {
                    "frame": f.index,
                    "rgb": f.rgb,
                    "depth": f.depth,
                    "rgb_render": m.pop("rgb_image"),
                    "depth_render": m.pop("depth_image"),
                }
            )
        per_frame.append({"frame": f.index, **m})
    ok = [m for m in per_frame if m["pixels"] > 0]
    if not ok:
        return None
    w = np.array([m["pixels"] for m in ok], float)
    mse = np.array([10.0 ** (-m["psnr_db"] / 10.0) for m in ok])
    return {
        "depth_l1_cm": float(np.sum(w * [m["depth_l1_cm"] for m in ok]) / w.sum()),
        "psnr_db": psnr(float(np.sum(w * mse) / w.sum())),
        "frames": len(ok),
        "per_frame": per_frame,
        "protocol": {
            "heldout": f"frames with (index + 1) % {cfg.eval.heldout_every} == 0",
            "heldout_excluded_from_mapping": cfg.mapping.heldout_every == cfg.eval.heldout_every,
            "pose": "estimated",
            "pixel_stride": cfg.eval.render_stride,
            "samples": "depth-guided, bin midpoints (deterministic)",
            "aggregate": "pixel-weighted mean depth L1; PSNR of the pooled MSE",
            "depth_unit": "cm",
            "colour_range": "[0, 1]",
        },
    }


def _run_section(ws: Workspace, stats: Path, field, cfg: Config) -> tuple[dict, list]:
    rows = read_frame_rows(stats)
    manifest = ws.read_manifest()
    slam_rec = manifest["stages"]["slam"]
    costs = stage_costs(manifest)
    run = {
        **costs,
        "peak_gpu_mb": slam_rec.get("result", {}).get("peak_gpu_mb"),
        "device": cfg.device,
        **loop_costs(rows, slam_rec.get("wall_s")),
        **model_size(field),
        "definitions": DEFINITIONS,
    }
    return run, rows


def _ground_truth_files(
    scan: Path,
    has_mesh: bool,
    gt_traj: Path | None,
    gt_mesh: Path | None,
    log: Callable[[str], None],
) -> tuple[dict[str, Path], str | None]:
    """The ground-truth files given (checked to exist), plus the mesh the source carries when
    none is given; and where the mesh comes from (``argument``, ``source`` or None)."""
    user = {k: Path(p) for k, p in (("gt_traj", gt_traj), ("gt_mesh", gt_mesh)) if p is not None}
    for k, p in user.items():
        if not p.is_file():
            raise InputError(p, f"no such file ({k})")
    if "gt_mesh" in user:
        if not has_mesh:
            log(
                "eval: a ground-truth mesh was given but the mesh stage is not done: "
                "no reconstruction metrics"
            )
        return user, "argument"
    carried = source_gt_mesh(scan)
    if carried is None:
        return user, None
    if has_mesh:
        log(f"eval: ground-truth mesh from the scan's source: {carried}")
    return {**user, "gt_mesh": carried}, "source"


def run(
    ws: Workspace,
    cfg: Config,
    gt_traj: Path | None = None,
    gt_mesh: Path | None = None,
    force: bool = False,
    log: Callable[[str], None] = print,
) -> dict:
    """Evaluate the workspace's results; outputs in ``WS/eval/``. Returns the metrics."""
    ws.require_done("slam")
    src = "refine" if _done_artifact(ws, "refine", "trajectory") else "slam"
    est = _upstream(ws, src, "trajectory")
    model = _done_artifact(ws, src, "model") or _upstream(ws, "slam", "model")
    stats = _upstream(ws, "slam", "stats")
    mesh = _done_artifact(ws, "mesh", "mesh")
    scan = _upstream(ws, "ingest", "scan")
    user, gt_mesh_from = _ground_truth_files(scan[0], mesh is not None, gt_traj, gt_mesh, log)
    # the verdict is the slam stage's result: new verdict rules with the same frames.csv rerun eval
    health = ws.read_manifest()["stages"]["slam"].get("result", {}).get("health")
    inputs = {"trajectory": est[1], "model": model[1], "stats": stats[1], "scan": scan[1],
              "mesh": mesh[1] if mesh else None, "health": sha256_json(health),
              **{k: sha256_file(p) for k, p in user.items()}}
    full = to_dict(cfg)
    scfg = {k: full[k] for k in EVAL_SECTIONS}

    def body(tmp: Path, key: str) -> dict:
        names = ARTIFACTS["eval"]
        reader = ScanReader(scan[0])
        stamps, gt_poses, held = _scan_ground_truth(reader, cfg.eval.heldout_every)
        # a recording's ground truth may miss some frames (TUM's motion capture starts after the
        # camera and has gaps): the trajectory metrics use the frames that have a pose
        with_gt = [i for i, p in enumerate(gt_poses) if p is not None]
        has_gt = bool(with_gt)
        gt = user.get("gt_traj")
        if gt is None and has_gt:
            gt = tmp / names["gt_trajectory"]
            write_tum(gt, [stamps[i] for i in with_gt], np.stack([gt_poses[i] for i in with_gt]))
        cams, why = _cameras(reader, stamps, gt_poses, user.get("gt_traj"), cfg.eval)
        pictures: dict = {}
        metrics = evaluate(
            est[0],
            gt,
            mesh[0] if mesh else None,
            user.get("gt_mesh"),
            cfg.eval,
            cams,
            seed=cfg.seed,
            no_cameras_why=why,
            pictures=pictures,
        )
        metrics["inputs"].update(
            estimate_from=src,
            gt_traj_from="argument" if "gt_traj" in user else ("scan" if has_gt else None),
            gt_mesh_from=gt_mesh_from,
        )
        if "gt_traj" not in user and has_gt:  # where it lies once the stage is in place
            metrics["inputs"]["gt_traj"] = str(ws.artifact("eval", "gt_trajectory"))
        field = load_field(model[0], cfg)
        metrics["run"], rows = _run_section(ws, stats[0], field, cfg)
        metrics["health"] = health
        metrics["rendering"] = _rendering(held, est[0], field, cfg, reader.info, pictures)
        report.write_outputs(tmp, metrics, rows, pictures)
        write_provenance(tmp / names["provenance"], provenance("eval", scfg, inputs, key))
        return {"headline": report.headline(metrics)}

    outcome = ws.run_stage("eval", scfg, inputs, body, force=force, log=log)
    metrics = json.loads((outcome.out_dir / ARTIFACTS["eval"]["metrics"]).read_text())
    log_warnings(metrics, log)
    if not outcome.skipped:
        log(
            f"eval: {report.headline(metrics)}; report in "
            f"{outcome.out_dir / ARTIFACTS['eval']['report_html']}"
        )
    return metrics
