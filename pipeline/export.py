"""``export``: a workspace's final trajectory with its scan's frames, in the formats other tools
read (the ``export`` command).

- ``colmap``: a COLMAP text model, ``sparse/0/cameras.txt`` (one PINHOLE camera),
  ``images.txt`` (world-to-camera quaternion ``QW QX QY QZ`` and translation per image; COLMAP's
  camera frame is OpenCV's, as ours) and an empty ``points3D.txt``, with the colour frames in
  ``images/`` (the ``images/`` + ``sparse/0/`` layout COLMAP, gsplat and 3D Gaussian Splatting
  read; the latter two start from points3D, which COLMAP's point_triangulator can fill).
- ``nerfstudio``: ``transforms.json`` (``camera_model`` OPENCV without distortion, ``fl_x fl_y cx
  cy w h``, per frame ``file_path``, ``depth_file_path`` and ``transform_matrix``, the
  camera-to-world in nerfstudio's OpenGL camera frame: x right, y up, z backwards), ``images/``,
  ``depth/`` (16-bit PNG in millimetres, 0 = invalid: nerfstudio's default
  ``depth_unit_scale_factor`` 0.001, an option of its dataparser; the key in transforms.json only
  records it) and ``sparse_pc.ply`` (the fused point cloud, the ``ply_file_path`` that
  splatfacto starts from).
- ``open3d``: ``camera_trajectory.json`` (an Open3D PinholeCameraTrajectory: intrinsics and the
  world-to-camera extrinsic per frame), ``camera_intrinsic.json``, ``color/`` and ``depth/``
  (millimetres, Open3D's default depth scale 1000).
- ``ply``: ``points.ply``, the frames' depth back-projected with the final poses and their
  colours, averaged per ``voxel`` (binary PLY, metres).

Everything is in the estimated world (``trajectory.txt``'s frame, metres). The trajectory is the
final one (refine's when it is done, else slam's: :func:`pipeline.io.loaders.estimate_source`). The
output folder (default ``WS/export/<format>/``) is written beside its place and renamed into it;
``export.json`` in it records what it was made from.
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
import open3d as o3d
from scipy.spatial.transform import Rotation

from pipeline.errors import StageError
from pipeline.io.loaders import estimate_source
from pipeline.io.mcap_io import ScanFrame, ScanReader
from pipeline.io.trajectory import read_tum
from pipeline.progress import progress_bar
from pipeline.workspace import Workspace, replace_dir
from spslam.hashing import sha256_file

FORMATS = ("colmap", "nerfstudio", "open3d", "ply")
RECORD = "export.json"
OPENGL_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
"""Right-multiplied onto an OpenCV camera-to-world, gives the OpenGL (nerfstudio) one."""


@dataclass(frozen=True)
class ExportOptions:
    """What to export: every ``every``-th frame; the fused cloud's TSDF voxel (metres) and
    depth cut-off (metres)."""

    every: int = 1
    voxel: float = 0.01
    max_depth: float = 5.0


@dataclass(frozen=True)
class ExportResult:
    """What ``export`` wrote."""

    out_dir: Path
    format: str
    source: str
    frames: int


@dataclass
class _Job:
    reader: ScanReader
    poses: np.ndarray
    opts: ExportOptions

    def frames(self):
        """The exported frames, in order, with their camera-to-world poses (a progress bar)."""
        with progress_bar(len(self.reader), "export", "frame") as bar:
            for f in self.reader:
                if f.index % self.opts.every == 0:
                    yield f, self.poses[f.index]
                bar.update(1)


def frame_name(index: int) -> str:
    return f"frame_{index:06d}.png"


def _write_rgb(path: Path, frame: ScanFrame) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))


def depth_mm(depth: np.ndarray) -> np.ndarray:
    """(H, W) float metres (0 = invalid) -> uint16 millimetres, rounded; beyond 65.535 m is 0."""
    mm = np.round(np.asarray(depth, np.float64) * 1000.0)
    return np.where((mm > 0) & (mm <= 65535), mm, 0).astype(np.uint16)


def _write_depth(path: Path, frame: ScanFrame) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), depth_mm(frame.depth))


def world_to_camera(c2w: np.ndarray) -> np.ndarray:
    """The inverse of a rigid 4x4 camera-to-world."""
    R, t = c2w[:3, :3], c2w[:3, 3]
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R.T, -R.T @ t
    return out


def _colmap(tmp: Path, job: _Job) -> int:
    K, info = job.reader.info.K, job.reader.info
    sparse = tmp / "sparse" / "0"
    sparse.mkdir(parents=True)
    params = " ".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    (sparse / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n# Number of cameras: 1\n"
        f"1 PINHOLE {info.width} {info.height} {params}\n")
    lines = []
    for n, (frame, c2w) in enumerate(job.frames(), 1):
        w2c = world_to_camera(c2w)
        qx, qy, qz, qw = Rotation.from_matrix(w2c[:3, :3]).as_quat()
        vals = " ".join(repr(float(v)) for v in (qw, qx, qy, qz, *w2c[:3, 3]))
        lines += [f"{n} {vals} 1 {frame_name(frame.index)}", ""]
        _write_rgb(tmp / "images" / frame_name(frame.index), frame)
    (sparse / "images.txt").write_text(
        "# Image list with two lines of data per image:\n"
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
        "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
        f"# Number of images: {len(lines) // 2}, mean observations per image: 0\n"
        + "\n".join(lines) + "\n")
    (sparse / "points3D.txt").write_text(
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        "# Number of points: 0, mean track length: 0\n")
    return len(lines) // 2


def _nerfstudio(tmp: Path, job: _Job) -> int:
    K, info = job.reader.info.K, job.reader.info
    frames = []
    for frame, c2w in job.frames():
        name = frame_name(frame.index)
        _write_rgb(tmp / "images" / name, frame)
        _write_depth(tmp / "depth" / name, frame)
        frames.append({"file_path": f"images/{name}", "depth_file_path": f"depth/{name}",
                       "transform_matrix": (c2w @ OPENGL_FROM_OPENCV).tolist()})
    _fuse(tmp / "sparse_pc.ply", job)
    meta = {"camera_model": "OPENCV", "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]),
            "cx": float(K[0, 2]), "cy": float(K[1, 2]), "w": info.width, "h": info.height,
            "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "depth_unit_scale_factor": 0.001,
            "ply_file_path": "sparse_pc.ply", "frames": frames}
    (tmp / "transforms.json").write_text(json.dumps(meta, indent=2) + "\n")
    return len(frames)


def _intrinsic(reader: ScanReader) -> o3d.camera.PinholeCameraIntrinsic:
    K, info = reader.info.K, reader.info
    return o3d.camera.PinholeCameraIntrinsic(info.width, info.height, K[0, 0], K[1, 1],
                                             K[0, 2], K[1, 2])


def _open3d(tmp: Path, job: _Job) -> int:
    intrinsic = _intrinsic(job.reader)
    trajectory = o3d.camera.PinholeCameraTrajectory()
    params = []
    for frame, c2w in job.frames():
        p = o3d.camera.PinholeCameraParameters()
        p.intrinsic, p.extrinsic = intrinsic, world_to_camera(c2w)
        params.append(p)
        _write_rgb(tmp / "color" / frame_name(frame.index), frame)
        _write_depth(tmp / "depth" / frame_name(frame.index), frame)
    trajectory.parameters = params
    o3d.io.write_pinhole_camera_trajectory(str(tmp / "camera_trajectory.json"), trajectory)
    o3d.io.write_pinhole_camera_intrinsic(str(tmp / "camera_intrinsic.json"), intrinsic)
    return len(params)


def _fuse(path: Path, job: _Job, chunk: int = 16) -> int:
    """Back-project every exported frame's valid depth with its colour and pose, merge the
    clouds and average the points within each ``voxel`` (Open3D's voxel down-sampling, after
    every ``chunk`` frames and at the end, so memory stays bounded); write the binary PLY and
    return its point count. (Open3D 0.20's ScalableTSDFVolume integrates nothing in this
    build, so the fusion is the voxel average of the back-projected points.)"""
    o = job.opts
    intrinsic, cloud = _intrinsic(job.reader), o3d.geometry.PointCloud()
    for n, (frame, c2w) in enumerate(job.frames(), 1):
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(frame.rgb)),
            o3d.geometry.Image(np.ascontiguousarray(frame.depth, np.float32)),
            depth_scale=1.0, depth_trunc=o.max_depth, convert_rgb_to_intensity=False)
        cloud += o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intrinsic,
                                                                world_to_camera(c2w))
        if n % chunk == 0:
            cloud = cloud.voxel_down_sample(o.voxel)
    cloud = cloud.voxel_down_sample(o.voxel)
    if len(cloud.points) == 0:
        raise StageError(f"{job.reader.path}: no valid depth within {o.max_depth:g} m to fuse")
    if not o3d.io.write_point_cloud(str(path), cloud, write_ascii=False):
        raise StageError(f"{path}: Open3D could not write the point cloud")
    return len(cloud.points)


def _ply(tmp: Path, job: _Job) -> int:
    _fuse(tmp / "points.ply", job)
    return sum(1 for _ in job.frames())


_WRITERS: dict[str, Callable[[Path, _Job], int]] = {
    "colmap": _colmap, "nerfstudio": _nerfstudio, "open3d": _open3d, "ply": _ply}


def _check_out(out: Path) -> None:
    """A StageError unless ``out`` is new, empty or an earlier export (which is replaced)."""
    if out.exists() and not out.is_dir():
        raise StageError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / RECORD).is_file():
        raise StageError(f"{out}: not empty and not an earlier export (no {RECORD}); give a new "
                         "folder")


def export(ws: Workspace, fmt: str, out: Path | None = None,
           opts: ExportOptions = ExportOptions(), log: Callable[[str], None] = print
           ) -> ExportResult:
    """Write workspace ``ws``'s final trajectory and scan as ``fmt`` (:data:`FORMATS`) into
    ``out`` (default ``WS/export/<fmt>/``), atomically."""
    if fmt not in _WRITERS:
        raise StageError(f"unknown export format '{fmt}' (one of {', '.join(FORMATS)})")
    if opts.every < 1 or not opts.voxel > 0 or not opts.max_depth > 0:
        raise StageError("export: every >= 1, voxel > 0 and max depth > 0 are required")
    ws.require_existing()
    with ws.lock():
        src = estimate_source(ws)
        ws.require_done("ingest")
        traj, scan = ws.artifact(src, "trajectory"), ws.artifact("ingest", "scan")
        reader = ScanReader(scan)
        _, poses = read_tum(traj)
        if len(poses) != len(reader):
            raise StageError(f"{traj}: {len(poses)} poses for {len(reader)} frames in {scan}")
        out = Path(out) if out is not None else ws.export_dir(fmt)
        _check_out(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".tmp-{out.name}-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        try:
            n = _WRITERS[fmt](tmp, _Job(reader, poses, opts))
            record = {"format": fmt, "source": src, "trajectory": str(traj),
                      "trajectory_sha256": sha256_file(traj), "scan_sha256": sha256_file(scan),
                      "frames": n, "options": asdict(opts),
                      "world": "the estimated world of trajectory.txt (OpenCV cameras), metres"}
            (tmp / RECORD).write_text(json.dumps(record, indent=2) + "\n")
            replace_dir(tmp, out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        log(f"export: {n} frames of the {src} trajectory as {fmt} in {out}")  # logs: locked too
    return ExportResult(out, fmt, src, n)
