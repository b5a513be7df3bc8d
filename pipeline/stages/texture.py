"""Stage ``texture``: the culled mesh (``WS/mesh/mesh.ply``) -> a UV-mapped, textured mesh.

The mesh is decimated to ``texture.max_faces`` when larger, unwrapped with xatlas, and every
texel on the surface is coloured (:mod:`spslam.texturing`): by the colour field at its surface
point (``texture.mode`` field), or by blending the input frames projected with the estimated
poses, the field filling what no frame sees (photometric). Seams are dilated by
``texture.padding`` texels. The scene model and poses are the refine stage's when it is done, else
the slam stage's.

Outputs (``WS/texture/``): ``mesh_textured.glb`` (texture embedded), ``mesh_textured.obj`` +
``.mtl`` + ``texture.png``, ``texture_stats.json`` (texel coverage and counts; the timings are
in the manifest and the provenance),
``preview.png`` (the atlas and a top-down colour view) and ``provenance.json``.

The GLB and OBJ are gravity aligned, +Y up, in metres (glTF's convention; Blender's default OBJ
import turns +Y up into its +Z up): up comes from the ground-truth world when the scan has poses
in a gravity-aligned one, else from the cameras' up direction
(:func:`pipeline.io.frames.gltf_transform`). ``mesh_transform.json`` records the 4x4 that takes the
estimated world (``mesh.ply``'s and ``trajectory.txt``'s frame) into theirs, and where up came
from.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch
import trimesh
from PIL import Image

from pipeline.errors import StageError
from pipeline.io.frames import gltf_transform
from pipeline.io.loaders import estimate_source, load_field, read_mesh
from pipeline.io.mcap_io import ScanReader
from pipeline.io.trajectory import read_tum
from pipeline.provenance import config_sections, write_stage_provenance
from pipeline.report.report import plot_texture_preview
from pipeline.workspace import ARTIFACTS, Workspace
from spslam.config import Config
from spslam.meshing import clean_mesh
from spslam.texturing import (
    PhotometricBaker,
    bake_field,
    dilate,
    face_normals,
    rasterise,
    surface_points,
    top_down_view,
    unwrap,
)

FIELD_SECTIONS = ("device", "volume", "triplane", "decoder")
_MATERIAL = "texture"


@dataclass(frozen=True)
class TextureResult:
    """What the stage produced."""

    out_dir: Path
    coverage: float
    skipped: bool
    stats: dict


def stage_config(cfg: Config) -> dict:
    """The parts of the config that change the texture stage's result."""
    return config_sections(cfg, ("texture", *FIELD_SECTIONS))


def _check(cfg: Config) -> None:
    """A one-line error when the device is not available (the config checked every range)."""
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise StageError(f"device '{cfg.device}' requested but CUDA is not available")


def _read_mesh(path: Path, max_faces: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """The culled mesh, decimated to ``max_faces`` when larger; empty is an InputError."""
    mesh = read_mesh(path)
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    info = {"input_faces": int(len(f)), "decimated": False}
    if max_faces and len(f) > max_faces:
        v, f, _, _ = clean_mesh(v, f, np.zeros_like(v, dtype=np.uint8), min_component_faces=0,
                                decimate_to=max_faces)
        info["decimated"] = True
    info.update(faces=int(len(f)), vertices=int(len(v)))
    return v, f, info


def _poses(scan: Path, trajectory: Path) -> tuple[ScanReader, np.ndarray]:
    """The scan's reader and the trajectory's (N, 4, 4) poses, one per frame of the scan."""
    reader = ScanReader(scan)
    _, poses = read_tum(trajectory)
    if len(poses) != len(reader):
        raise StageError(f"{trajectory}: {len(poses)} poses for {len(reader)} frames in {scan}")
    return reader, poses


def _mesh_frame(tmp: Path, scan: Path, trajectory: Path) -> np.ndarray:
    """The estimated world -> gravity-aligned +Y-up transform, recorded in
    ``mesh_transform.json``."""
    reader, poses = _poses(scan, trajectory)
    T, info = gltf_transform(poses, reader.gt_poses(), reader.info.format)
    record = {"matrix": T.tolist(), **info,
              "from": "the estimated world (mesh.ply, trajectory.txt), metres",
              "to": "mesh_textured.glb / .obj: gravity aligned, +Y up, metres",
              "use": "p_file = matrix @ [p_estimated, 1]"}
    (tmp / ARTIFACTS["texture"]["transform"]).write_text(json.dumps(record, indent=2) + "\n")
    return T


def _photometric(colours, points, normals, cfg: Config, scan: Path, trajectory: Path, log):
    """Blend the input frames into ``colours`` (T, 3) where some frame sees the texel; returns
    the fraction of texels seen."""
    t = cfg.texture
    reader, poses = _poses(scan, trajectory)
    baker = PhotometricBaker(points, normals, t.depth_tolerance, t.min_cos)
    K = np.asarray(reader.info.K, np.float64)
    for frame in reader:
        if frame.index % t.frame_stride == 0:
            baker.add_view(frame.rgb, frame.depth, poses[frame.index], K)
    blended, seen = baker.result()
    colours[seen] = blended[seen]
    log(f"texture: {int(seen.sum())} of {len(seen)} texels seen by the frames")
    return float(seen.mean()) if len(seen) else 0.0


def _write_obj(path: Path, mtl: str, v: np.ndarray, f: np.ndarray, uv: np.ndarray) -> None:
    """Wavefront OBJ with one ``vt`` per vertex (an atlas vertex has one UV) and one material."""
    with open(path, "w") as out:
        out.write(f"# spslam-pipeline textured mesh\nmtllib {mtl}\nusemtl {_MATERIAL}\n")
        np.savetxt(out, v, fmt="v %.6f %.6f %.6f")
        np.savetxt(out, uv, fmt="vt %.6f %.6f")
        i = f + 1
        np.savetxt(out, np.repeat(i, 2, axis=1), fmt="f %d/%d %d/%d %d/%d")


def _export(tmp: Path, v: np.ndarray, f: np.ndarray, uv: np.ndarray, image: np.ndarray) -> None:
    """GLB with the texture embedded; OBJ + MTL + PNG."""
    names = ARTIFACTS["texture"]
    png = Image.fromarray(image)
    png.save(tmp / names["texture"], compress_level=3)
    visual = trimesh.visual.TextureVisuals(uv=uv, image=png)
    mesh = trimesh.Trimesh(vertices=v, faces=f, visual=visual, process=False)
    glb = mesh.export(file_type="glb")
    assert isinstance(glb, bytes), "trimesh exports GLB as bytes"
    (tmp / names["glb"]).write_bytes(glb)
    _write_obj(tmp / names["obj"], names["mtl"], v, f, uv)
    (tmp / names["mtl"]).write_text(f"newmtl {_MATERIAL}\nKa 1.0 1.0 1.0\nKd 1.0 1.0 1.0\n"
                                    f"Ks 0.0 0.0 0.0\nmap_Kd {names['texture']}\n")


def _bake(tmp: Path, cfg: Config, model: Path, trajectory: Path, ws: Workspace, log) -> dict:
    t, clock = cfg.texture, [time.perf_counter()]
    v0, f0, info = _read_mesh(ws.artifact("mesh", "mesh"), t.max_faces)
    field = load_field(model, cfg)
    vmap, faces, uv = unwrap(v0, f0, t.size, t.padding)
    v = v0[vmap]
    clock.append(time.perf_counter())
    texel, face, bary = rasterise(uv, faces, t.size)
    points = surface_points(v, faces, face, bary)
    colours = bake_field(field, points, t.chunk)
    seen = None
    if t.mode == "photometric":
        seen = _photometric(colours, points, face_normals(v, faces)[face], cfg,
                            ws.artifact("ingest", "scan"), trajectory, log)
    image = np.zeros((t.size * t.size, 3), np.uint8)
    mask = np.zeros(t.size * t.size, bool)
    image[texel], mask[texel] = colours, True
    image, grown = dilate(image.reshape(t.size, t.size, 3), mask.reshape(t.size, t.size),
                          t.padding)
    clock.append(time.perf_counter())
    T = _mesh_frame(tmp, ws.artifact("ingest", "scan"), trajectory)
    _export(tmp, v @ T[:3, :3].T + T[:3, 3], faces, uv, image)
    coverage = float(mask.mean())
    small = cv2.resize(image, (t.preview_size, t.preview_size), interpolation=cv2.INTER_AREA)
    plot_texture_preview(tmp / ARTIFACTS["texture"]["preview"], small,
                         top_down_view(points, colours, t.preview_size, splat=2),
                         f"{len(faces)} faces, {t.size}x{t.size} texture, "
                         f"{100 * coverage:.1f} % texel coverage ({t.mode})")
    clock.append(time.perf_counter())
    stats = {"mesh": {**info, "atlas_vertices": int(len(v))}, "mode": t.mode, "size": t.size,
             "texels": int(texel.size), "texel_coverage": coverage,
             "texel_coverage_dilated": float(grown.mean()), "photometric_seen": seen}
    (tmp / ARTIFACTS["texture"]["stats"]).write_text(json.dumps(stats, indent=2, sort_keys=True)
                                                     + "\n")
    timing = {"unwrap": round(clock[1] - clock[0], 3), "bake": round(clock[2] - clock[1], 3),
              "export": round(clock[3] - clock[2], 3), "total": round(clock[3] - clock[0], 3)}
    return {**stats, "timing_s": timing}  # timings go to the manifest, not to the outputs


def run(ws: Workspace, cfg: Config, force: bool = False,
        log: Callable[[str], None] = print) -> TextureResult:
    """UV-unwrap the culled mesh, bake its texture and export GLB and OBJ + MTL + PNG."""
    _check(cfg)
    src = estimate_source(ws)
    est = ws.require_done(src)["outputs"]
    mesh = ws.require_done("mesh")["outputs"]
    names = ARTIFACTS[src]
    scan = ws.require_done("ingest")["outputs"][ARTIFACTS["ingest"]["scan"]]
    inputs = {"source": src, "mesh": mesh[ARTIFACTS["mesh"]["mesh"]],
              "model": est[names["model"]], "trajectory": est[names["trajectory"]], "scan": scan}
    scfg = stage_config(cfg)

    def body(tmp: Path, key: str) -> dict:
        log(f"texture: mesh {ws.artifact('mesh', 'mesh')}, model of the {src} stage")
        stats = _bake(tmp, cfg, ws.artifact(src, "model"), ws.artifact(src, "trajectory"), ws,
                      log)
        write_stage_provenance(tmp, "texture", scfg, inputs, key, {"stats": stats})
        log(f"texture: {stats['mesh']['faces']} faces, {stats['size']}x{stats['size']} texels, "
            f"coverage {100 * stats['texel_coverage']:.1f} % of the texels "
            f"({100 * stats['texel_coverage_dilated']:.1f} % after seam dilation), "
            f"{stats['timing_s']['total']:.1f} s")
        return stats

    outcome = ws.run_stage("texture", scfg, inputs, body, force=force, log=log)
    stats = outcome.record.get("result", {})
    return TextureResult(outcome.out_dir, stats.get("texel_coverage", 0.0), outcome.skipped,
                         stats)
