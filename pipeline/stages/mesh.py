"""Stage ``mesh``: the scene model and trajectory -> a culled, cleaned, coloured mesh. They are the
refine stage's when it is done, else the slam stage's (:func:`pipeline.io.loaders.estimate_source`).

Outputs (``WS/mesh/``):

- ``mesh_raw.ply``: marching cubes over the allocated voxels, vertex colours from the colour
  decoder, before culling;
- ``mesh.ply``: culled to what the estimated cameras observed (``mesh.cull``: frustum, or frustum
  and a depth test against the ingested depth) and cleaned with pymeshlab (or, where it is not
  installed, the numpy cleaner: ``cleaner`` in mesh_stats.json);
- ``mesh_stats.json``: vertex / face counts, the counts removed by each step, timings;
- ``provenance.json``.

The stage streams the depth frames from the ingest MCAP (every ``mesh.frame_stride``-th), so memory
does not grow with the recording's length. Poses are camera-to-world, OpenCV camera frame.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import trimesh

from pipeline.errors import StageError
from pipeline.io.loaders import estimate_source, load_field
from pipeline.io.mcap_io import DepthStream, ScanReader
from pipeline.io.trajectory import read_tum
from pipeline.provenance import provenance, write_provenance
from pipeline.workspace import ARTIFACTS, Workspace
from spslam.config import Config, to_dict
from spslam.meshing import clean_mesh, cull_mesh, extract_mesh, mesh_cleaner, submesh

FIELD_SECTIONS = ("device", "volume", "triplane", "decoder")
"""Config sections that define the scene field the model is loaded into."""


@dataclass(frozen=True)
class MeshResult:
    """What the stage produced."""

    out_dir: Path
    vertices: int
    faces: int
    skipped: bool
    stats: dict


def stage_config(cfg: Config) -> dict:
    """The parts of the config that change the mesh stage's result."""
    full = to_dict(cfg)
    return {"mesh": full["mesh"], **{k: full[k] for k in FIELD_SECTIONS}}


def _write_ply(path: Path, v: np.ndarray, f: np.ndarray, c: np.ndarray) -> None:
    mesh = trimesh.Trimesh(vertices=v, faces=f, vertex_colors=c, process=False)
    mesh.export(path, file_type="ply", encoding="binary")


def _cull(v, f, c, cfg: Config, scan: Path, trajectory: Path) -> tuple[tuple, dict]:
    """Cull to the estimated cameras; returns the kept (v, f, c) and what was removed."""
    m = cfg.mesh
    _, poses = read_tum(trajectory)
    reader = ScanReader(scan)
    if len(poses) != len(reader):
        raise StageError(f"{trajectory}: {len(poses)} poses for {len(reader)} frames in {scan}")
    info = reader.info
    depth = DepthStream(reader) if m.cull == "frustum+depth" else None
    keep = cull_mesh(v, f, poses, info.K, info.width, info.height, depth_maps=depth,
                     rule=m.cull, tolerance=m.tolerance, frame_stride=m.frame_stride)
    kept = submesh(v, f, keep, c)
    cameras = len(range(0, len(poses), max(m.frame_stride, 1)))
    return kept, {"rule": m.cull, "cameras": cameras, "faces": int((~keep).sum()),
                  "vertices": int(len(v) - len(kept[0]))}


def _build(tmp: Path, cfg: Config, model: Path, trajectory: Path, scan: Path, log) -> dict:
    """Extract, cull, clean and write; returns the stats (also written to mesh_stats.json)."""
    names, m = ARTIFACTS["mesh"], cfg.mesh
    t0 = time.perf_counter()
    field = load_field(model, cfg)
    v, f, c = extract_mesh(field, step=m.step, block_voxels=m.block_voxels)
    if len(f) == 0:
        raise StageError(f"{model}: the scene model has no surface to mesh (empty volume)")
    _write_ply(tmp / names["raw"], v, f, c)
    raw = {"vertices": int(len(v)), "faces": int(len(f))}
    t1 = time.perf_counter()
    log(f"mesh: marching cubes at {m.step * 100:g} cm: {len(v)} vertices, {len(f)} faces")
    (v, f, c), culled = _cull(v, f, c, cfg, scan, trajectory)
    t2 = time.perf_counter()
    log(f"mesh: culling ({m.cull}) removed {culled['faces']} faces")
    v, f, c, removed = clean_mesh(v, f, c, min_component_faces=m.min_component_faces,
                                  min_component_diameter=m.min_component_diameter,
                                  decimate_to=m.decimate_to)
    if len(f) == 0:
        raise StageError(f"{model}: no face of the mesh survives culling and clean-up")
    _write_ply(tmp / names["mesh"], v, f, c)
    t3 = time.perf_counter()
    log("mesh: clean-up removed " + ", ".join(f"{k} {n}" for k, n in removed.items() if n)
        + f"; final {len(v)} vertices, {len(f)} faces")
    stats = {"raw": raw, "culled": culled, "cleaned": removed, "cleaner": mesh_cleaner(),
             "final": {"vertices": int(len(v)), "faces": int(len(f))},
             "timing_s": {"extract": round(t1 - t0, 3), "cull": round(t2 - t1, 3),
                          "clean": round(t3 - t2, 3), "total": round(t3 - t0, 3)}}
    (tmp / names["stats"]).write_text(json.dumps(stats, indent=2, sort_keys=True) + "\n")
    return stats


def _check(cfg: Config) -> None:
    """A one-line error when the device is not available (the config checked every range)."""
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise StageError(f"device '{cfg.device}' requested but CUDA is not available")


def run(ws: Workspace, cfg: Config, force: bool = False,
        log: Callable[[str], None] = print) -> MeshResult:
    """Mesh the scene model (refine's, else slam's), cull it to the estimated cameras and clean
    it."""
    _check(cfg)
    src = estimate_source(ws)
    est = ws.require_done(src)["outputs"]
    ingest = ws.require_done("ingest")["outputs"]
    sn = ARTIFACTS[src]
    inputs = {"source": src, "model": est[sn["model"]], "trajectory": est[sn["trajectory"]],
              "scan": ingest[ARTIFACTS["ingest"]["scan"]]}
    scfg = stage_config(cfg)

    def body(tmp: Path, key: str) -> dict:
        log(f"mesh: model and trajectory of the {src} stage")
        stats = _build(tmp, cfg, ws.artifact(src, "model"), ws.artifact(src, "trajectory"),
                       ws.artifact("ingest", "scan"), log)
        write_provenance(tmp / ARTIFACTS["mesh"]["provenance"],
                         provenance("mesh", scfg, inputs, key, {"stats": stats}))
        return stats

    outcome = ws.run_stage("mesh", scfg, inputs, body, force=force, log=log)
    stats = outcome.record.get("result", {})
    final = stats.get("final", {})
    return MeshResult(outcome.out_dir, final.get("vertices", 0), final.get("faces", 0),
                      outcome.skipped, stats)
