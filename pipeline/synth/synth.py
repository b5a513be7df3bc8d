"""Deterministic synthetic RGB-D sequences in TUM RGB-D layout, with exact ground truth.

A seeded room (:mod:`pipeline.synth.synth_scene`) is ray cast
(:mod:`pipeline.synth.synth_raycast`: open3d on the CPU, or torch on any device where open3d is
missing) from a smooth hand-held camera path (:mod:`pipeline.synth.synth_path`). Two families of
scenes: ``default``, one room and one kind of path (what the tests and the tuned settings know),
and ``wide`` (:mod:`pipeline.synth.synth_wide`): rooms, furniture, textures, lighting, exposure,
camera speeds and path kinds drawn per seed, its draws recorded in ``synth.json``.
Conventions, shared with the rest of the project:

- poses are camera-to-world 4x4 in the OpenCV camera frame (x right, y down, z forward); the world
  frame is z up, metres;
- pinhole model: pixel (u, v) has its centre at (u, v); the ray of pixel (u, v) has camera-frame
  direction ((u - cx) / fx, (v - cy) / fy, 1), so the ray parameter at the hit is the z-depth;
  fx = fy = width * 525 / 640, cx = (width - 1) / 2, cy = (height - 1) / 2;
- depth PNGs are uint16 with 5000 units per metre, 0 = no measurement.

Output of :func:`generate` (timestamps ``1000 + i / fps`` with 6 decimals, the same in every file)::

    rgb/<t>.png  depth/<t>.png  rgb.txt  depth.txt  groundtruth.txt  intrinsics.json
    mesh.ply (ground-truth mesh, world frame, vertex colours)  synth.json (options, seed, version;
    for the wide family also what the seed drew: ``scene``, ``path`` and ``exposure``)

The clean mode writes the exact render (depth rounded to the PNG grid only). ``noise=True`` adds a
Kinect-like model: depth-dependent Gaussian noise, disparity quantisation, dropouts at grazing
angles, at depth edges and in random holes, colour noise and a slow exposure drift (the wide
family's exposure changes over time in both modes).
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import InputError
from pipeline.synth.synth_path import CameraPath, camera_path
from pipeline.synth.synth_path import camera_poses as camera_poses  # re-exported: the tests use it
from pipeline.synth.synth_path import path_steps as path_steps
from pipeline.synth.synth_raycast import make_caster
from pipeline.synth.synth_scene import Scene, build_scene, scene_mesh, surface_colour, write_ply
from pipeline.synth.synth_wide import (
    MAX_FLAT_SURFACES,
    build_wide_scene,
    exposure,
    exposure_gain,
)

VERSION = 1
DEPTH_SCALE = 5000
FAMILIES = ("default", "wide")
"""The scene families (:class:`SynthOptions.family`)."""
_KINECT_DISPARITY = 0.075 * 580.0 * 8.0
"""Baseline (m) x focal length (px) x 1/8-pixel disparity steps of a Kinect-like sensor."""


@dataclass(frozen=True)
class SynthOptions:
    """What to generate. The scene and the camera path depend on ``seed`` only (not on the frame
    count or the resolution), so a short or small run shows the start of the same sequence."""

    frames: int = 300
    width: int = 640
    height: int = 480
    seed: int = 0
    noise: bool = False
    """Kinect-like depth and colour noise (seeded)."""
    fps: float = 30.0
    family: str = "default"
    """Which family of scenes the seed draws from (:data:`FAMILIES`)."""

    def __post_init__(self):
        if (
            self.frames < 1
            or self.width < 8
            or self.height < 8
            or self.seed < 0
            or not self.fps > 0
            or self.family not in FAMILIES
        ):
            raise ValueError(f"invalid synth options: {self}")


@dataclass(frozen=True)
class SynthResult:
    """Where :func:`generate` wrote the sequence; ``intrinsics`` is the content of
    intrinsics.json."""

    root: Path
    frames: int
    intrinsics: dict
    mesh_path: Path
    trajectory_path: Path


def intrinsics_for(width: int, height: int) -> dict:
    """Pinhole intrinsics (pixel centres at integer coordinates) and the depth scale."""
    f = width * 525.0 / 640.0
    return {
        "fx": f,
        "fy": f,
        "cx": (width - 1) / 2.0,
        "cy": (height - 1) / 2.0,
        "width": int(width),
        "height": int(height),
        "depth_scale": DEPTH_SCALE,
    }


def timestamps(frames: int, fps: float) -> list[str]:
    """The frame timestamps as written in every file: ``1000 + i / fps``, 6 decimals."""
    return [f"{1000.0 + i / fps:.6f}" for i in range(frames)]


# ---------------------------------------------------------------- poses in files


def pose_line(stamp: str, pose: np.ndarray) -> str:
    """A TUM trajectory line ``t tx ty tz qx qy qz qw`` (camera-to-world, qw >= 0, 9 decimals)."""
    q = Rotation.from_matrix(pose[:3, :3]).as_quat()
    q = -q if q[3] < 0 else q
    return stamp + "".join(f" {v:.9f}" for v in (*pose[:3, 3], *q))


def parse_pose_line(line: str) -> np.ndarray:
    """The camera-to-world 4x4 pose of a TUM trajectory line."""
    vals = [float(v) for v in line.split()[1:8]]
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat(vals[3:]).as_matrix()
    pose[:3, 3] = vals[:3]
    return pose


# ---------------------------------------------------------------- rendering


def pixel_rays(intr: dict) -> np.ndarray:
    """Camera-frame ray directions (H, W, 3) with z = 1: pixel (u, v) -> ((u-cx)/fx, (v-cy)/fy,
    1)."""
    u, v = np.meshgrid(
        np.arange(intr["width"], dtype=np.float64), np.arange(intr["height"], dtype=np.float64)
    )
    return np.stack(
        [(u - intr["cx"]) / intr["fx"], (v - intr["cy"]) / intr["fy"], np.ones_like(u)], axis=2
    )


def render(scene: Scene, caster, pose: np.ndarray, rays: np.ndarray):
    """Ray cast one view with a :mod:`pipeline.synth.synth_raycast` caster. ``rays`` (H, W, 3) from
    :func:`pixel_rays`, ``pose`` camera-to-world 4x4.

    Returns ``depth`` (H, W) float64 z-depth in metres (0 where nothing is hit), ``rgb`` (H, W, 3)
    float64 in [0, 1], and ``cos_inc`` (H, W): |cos| of the angle between ray and surface normal."""
    h, w, _ = rays.shape
    dirs = np.einsum(
        "nc,kc->nk", rays.reshape(-1, 3), pose[:3, :3]
    )  # R @ ray (einsum: no BLAS threads)
    t_hit, gid, normals = caster.cast(np.broadcast_to(pose[:3, 3], dirs.shape), dirs)
    ok = np.isfinite(t_hit)
    pts = pose[:3, 3] + t_hit[:, None] * dirs
    rgb = np.zeros((len(dirs), 3))
    valid = np.flatnonzero(ok)
    order = valid[np.argsort(gid[valid], kind="stable")]  # pixels grouped by object
    ids, starts = np.unique(gid[order], return_index=True)
    for k, sel in zip(ids, np.split(order, starts[1:]), strict=True):
        rgb[sel] = surface_colour(scene, int(k), pts[sel], normals[sel])
    cos_inc = np.abs(np.einsum("nc,nc->n", normals, dirs)) / np.linalg.norm(dirs, axis=1)
    depth = np.where(ok, t_hit, 0.0)
    return depth.reshape(h, w), rgb.reshape(h, w, 3), np.where(ok, cos_inc, 0.0).reshape(h, w)


# ---------------------------------------------------------------- sensor model


def _edge_mask(depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Pixels at depth discontinuities (a 4-neighbour differs by > 3 cm + 1 % of the depth),
    dilated by a seeded random amount."""
    pad = np.pad(depth, 1, mode="edge")
    diff = np.max(
        [
            np.abs(pad[1:-1, 1:-1] - pad[y : y + depth.shape[0], x : x + depth.shape[1]])
            for y, x in ((0, 1), (2, 1), (1, 0), (1, 2))
        ],
        axis=0,
    )
    edge = diff > 0.03 + 0.01 * depth
    r = max(1, round(depth.shape[1] / 320))
    kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    grown = cv2.dilate(edge.astype(np.uint8), kernel).astype(bool)
    return edge | (grown & (rng.random(depth.shape) < 0.5))


def _hole_mask(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A few random elliptical holes (sizes relative to the image width)."""
    mask = np.zeros(shape, np.uint8)
    for _ in range(rng.poisson(3)):
        centre = (int(rng.integers(shape[1])), int(rng.integers(shape[0])))
        axes = tuple(int(max(1, a)) for a in rng.uniform(0.004, 0.02, 2) * shape[1])
        cv2.ellipse(mask, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    return mask.astype(bool)


def noisy_depth(depth: np.ndarray, cos_inc: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Kinect-like depth (H, W) metres, 0 = dropout, from the exact z-depth (H, W) and |cos| of the
    incidence angle (H, W): Gaussian noise of std 1.2 mm + 1.9 mm (z - 0.4)^2, disparity
    quantisation (1/8 px at 0.075 m x 580 px), dropouts at grazing angles (ramp 72-82 degrees),
    at depth edges, in random holes, and below 0.4 m."""
    angle = np.degrees(np.arccos(np.clip(cos_inc, 0.0, 1.0)))
    grazing = rng.random(depth.shape) < np.clip((angle - 72.0) / 10.0, 0.0, 1.0)
    drop = grazing | _edge_mask(depth, rng) | _hole_mask(depth.shape, rng) | (depth < 0.4)
    z = depth + rng.standard_normal(depth.shape) * (0.0012 + 0.0019 * (depth - 0.4) ** 2)
    disparity = np.round(_KINECT_DISPARITY / np.maximum(z, 1e-3))
    z = _KINECT_DISPARITY / np.maximum(disparity, 1.0)
    return np.where(drop | (depth <= 0), 0.0, z)


def noisy_rgb(rgb: np.ndarray, gain: float, rng: np.random.Generator) -> np.ndarray:
    """Colour (H, W, 3) in [0, 1] times the exposure ``gain``, plus Gaussian noise of std
    2.5/255."""
    return np.clip(rgb * gain + rng.standard_normal(rgb.shape) * (2.5 / 255.0), 0.0, 1.0)


def exposure_gains(seed: int, times: np.ndarray) -> np.ndarray:
    """Slow, smooth exposure drift (N,) around 1 (about +-8 %) at ``times`` seconds."""
    ph = np.random.default_rng([seed, 2]).uniform(0, 2 * np.pi, 2)
    w = 2 * np.pi * np.asarray(times, dtype=np.float64)
    return 1.0 + 0.05 * np.sin(w / 6.3 + ph[0]) + 0.03 * np.sin(w / 2.9 + ph[1])


def depth_to_png(depth: np.ndarray) -> np.ndarray:
    """Metres (H, W) to uint16 at 5000 units per metre; 0 stays 0, beyond 65535/5000 m becomes 0."""
    units = np.round(depth * DEPTH_SCALE)
    return np.where((units > 0) & (units <= 65535), units, 0).astype(np.uint16)


# ---------------------------------------------------------------- output


def _write_lists(root: Path, stamps: list[str], pose_lines: list[str]) -> None:
    for kind, title in (("rgb", "color images"), ("depth", "depth maps")):
        lines = [f"# {title}", "# file: 'spslam-pipeline synth'", "# timestamp filename"]
        lines += [f"{s} {kind}/{s}.png" for s in stamps]
        (root / f"{kind}.txt").write_text("\n".join(lines) + "\n")
    head = [
        "# ground truth trajectory",
        "# file: 'spslam-pipeline synth' (camera-to-world, OpenCV camera frame)",
        "# timestamp tx ty tz qx qy qz qw",
    ]
    (root / "groundtruth.txt").write_text("\n".join(head + pose_lines) + "\n")


def _write_meta(
    root: Path, opts: SynthOptions, intr: dict, scene: Scene, caster: str, path: CameraPath
) -> None:
    (root / "intrinsics.json").write_text(json.dumps(intr, indent=2) + "\n")
    options = asdict(opts)
    if opts.family == "default":
        del options["family"]  # the default family's files stay as they were before families
    meta = {
        "generator": "pipeline.synth",
        "version": VERSION,
        "seed": opts.seed,
        "options": options,
        "depth_scale": DEPTH_SCALE,
        "world_frame": "z up, metres; poses camera-to-world, OpenCV camera",
        "objects": [o.name for o in scene.objects],
        "raycaster": caster,
    }
    if opts.family == "wide":
        meta.update(scene=scene.info, path=path.info, exposure=exposure(opts.seed))
    (root / "synth.json").write_text(json.dumps(meta, indent=2) + "\n")
    write_ply(root / "mesh.ply", *scene_mesh(scene))


def _write_frames(
    root: Path, opts: SynthOptions, scene: Scene, caster, poses, stamps, progress
) -> None:
    rays = pixel_rays(intrinsics_for(opts.width, opts.height))
    times = np.arange(opts.frames) / opts.fps
    wide = opts.family == "wide"
    gains = exposure_gain(exposure(opts.seed), times) if wide else exposure_gains(opts.seed, times)
    (root / "rgb").mkdir()
    (root / "depth").mkdir()
    for i, (stamp, pose) in enumerate(zip(stamps, poses, strict=True)):
        depth, rgb, cos_inc = render(scene, caster, pose, rays)
        if opts.noise:
            rng = np.random.default_rng([opts.seed, 3, i])
            depth, rgb = noisy_depth(depth, cos_inc, rng), noisy_rgb(rgb, gains[i], rng)
        elif wide:
            rgb = np.clip(rgb * gains[i], 0.0, 1.0)
        colour = np.round(rgb * 255.0).astype(np.uint8)
        cv2.imwrite(str(root / "rgb" / f"{stamp}.png"), cv2.cvtColor(colour, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "depth" / f"{stamp}.png"), depth_to_png(depth))
        if progress is not None:
            progress(i + 1, opts.frames)


def scene_and_path(opts: SynthOptions, raycaster: str = "auto", device: str = "cpu"):
    """The seed's scene, its ray caster and its camera path. A wide-family seed whose paths all
    fail the view check (too much of some view near-uniform) gets fewer near-uniform room
    surfaces (two, then one, then none), its geometry and every other draw unchanged."""
    if opts.family != "wide":
        scene = build_scene(opts.seed)
        rc = make_caster(scene, raycaster, device)
        return scene, rc, camera_path(opts.seed, rc)
    scene = build_wide_scene(opts.seed)
    rc = make_caster(scene, raycaster, device)  # the geometry is the same for every cap
    for max_flat in range(MAX_FLAT_SURFACES - 1, -1, -1):
        try:
            return scene, rc, camera_path(opts.seed, rc, "wide", scene)
        except RuntimeError:
            scene = build_wide_scene(opts.seed, max_flat)
    return scene, rc, camera_path(opts.seed, rc, "wide", scene)


def generate(
    out: Path,
    opts: SynthOptions = SynthOptions(),
    progress: Callable[[int, int], object] | None = None,
    raycaster: str = "auto",
    device: str = "cpu",
) -> SynthResult:
    """Write a synthetic sequence to the folder ``out`` (new, or empty) and return where it lies.

    The folder is built next to ``out`` under ``<name>.partial`` and renamed into place at the end,
    so a crash never leaves a half-written sequence at ``out``. ``progress(done, total)`` is called
    after each frame. The same options and ray caster give byte-identical files; ``raycaster``
    (open3d, torch or auto) and ``device`` choose the caster
    (:func:`pipeline.synth.synth_raycast.make_caster`);
    the two casters' images agree to float rounding (a depth unit at a few silhouette pixels)."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(out, "output folder exists and is not empty")
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        scene, rc, path = scene_and_path(opts, raycaster, device)
        stamps = timestamps(opts.frames, opts.fps)
        gt = path.poses(np.arange(opts.frames) / opts.fps)
        lines = [pose_line(s, p) for s, p in zip(stamps, gt, strict=True)]
        poses = [parse_pose_line(line) for line in lines]  # render exactly what the file says
        intr = intrinsics_for(opts.width, opts.height)
        _write_lists(tmp, stamps, lines)
        _write_meta(tmp, opts, intr, scene, rc.name, path)
        _write_frames(tmp, opts, scene, rc, poses, stamps, progress)
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return SynthResult(out, opts.frames, intr, out / "mesh.ply", out / "groundtruth.txt")
