"""Open3D's own RGB-D trackers, run as the peer of the pipeline (``bench/bench_peers.py``).

Every mode turns a stream of frames into a camera-to-world trajectory, on the CPU:

- ``legacy-color`` / ``legacy-hybrid``: frame-to-frame odometry,
  ``open3d.pipelines.odometry.compute_rgbd_odometry`` with ``RGBDOdometryJacobianFromColorTerm``
  or ``RGBDOdometryJacobianFromHybridTerm`` and Open3D's default ``OdometryOption`` (pyramid
  iterations 20, 10, 5; depth_diff_max 0.03 m) but for ``depth_max``;
- ``t-point2plane`` / ``t-intensity`` / ``t-hybrid``: frame-to-frame odometry with the tensor API,
  ``open3d.t.pipelines.odometry.rgbd_odometry_multi_scale`` and its default criteria (10, 5, 3
  iterations) and loss parameters;
- ``t-dense-slam``: frame-to-model tracking into a TSDF ``VoxelBlockGrid``
  (``open3d.t.pipelines.slam.Model``), as Open3D's
  ``examples/python/t_reconstruction_system/dense_slam.py`` does it, with that example's
  defaults (``default_config.yml``): voxel 0.0058 m, 16^3 voxel blocks, 40 000 blocks
  pre-allocated, truncation 8 voxels, depth_min 0.1 m, tracking distance threshold 0.07 m,
  point-to-plane tracking (``track_frame_to_model``'s default).

Frame-to-frame modes chain relative motions: the odometry of source = frame i onto target =
frame i-1 maps camera i's coordinates into camera i-1's, so ``pose_i = pose_{i-1} @ T``. Its
initial guess is the identity (``init="identity"``, as Open3D's reconstruction system does for
adjacent frames) or the previous frame's motion (``init="velocity"``, constant velocity; the
dense SLAM mode always starts from the previous pose, as Open3D's example does). A failed frame
(legacy: ``success`` false; tensor API: an exception; any mode: a non-finite result) keeps
identity motion and counts as a failure.

Images: depth goes in as float32 metres (0 = invalid), the scan's depth already divided by its
depth scale, so every Open3D call gets ``depth_scale = 1.0``; depth beyond ``depth_max`` is
dropped by Open3D itself. Colour goes in as uint8 RGB, except for the TSDF model, whose
``VoxelBlockGrid`` accepts (uint16 depth, uint8 colour) or (float depth, float colour): there
colour is float32 in [0, 1].

Poses are camera-to-world 4x4 in the OpenCV camera frame (x right, y down, z forward), which is
Open3D's camera frame too, so no conversion is needed; the first frame is the identity.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np
import open3d as o3d
import open3d.core as o3c

INITS = ("identity", "velocity")
MODES = ("legacy-color", "legacy-hybrid", "t-point2plane", "t-intensity", "t-hybrid",
         "t-dense-slam")

DENSE_SLAM = {"voxel_size": 0.0058, "block_resolution": 16, "block_count": 40000,
              "trunc_voxel_multiplier": 8.0, "depth_min": 0.1, "depth_diff": 0.07,
              "tracking": "point-to-plane"}
"""The dense SLAM example's settings (Open3D's t_reconstruction_system/default_config.yml)."""


@dataclass(frozen=True)
class Camera:
    """The scan's pinhole camera ((3, 3) ``K`` in pixels, image size) and how the peer runs on
    it: the depth cut (metres) and the frame-to-frame modes' initial guess."""

    K: np.ndarray
    width: int
    height: int
    depth_max: float = 4.0
    init: str = "identity"
    """The frame-to-frame modes' initial guess: one of :data:`INITS`."""


@dataclass
class PeerRun:
    """One mode's trajectory over the frames and what it cost."""

    mode: str
    indices: list[int] = field(default_factory=list)  # the frames' indices in the scan
    stamps: list[float] = field(default_factory=list)  # their timestamps, seconds
    poses: list[np.ndarray] = field(default_factory=list)  # (4, 4) camera-to-world each
    failures: int = 0
    seconds: float = 0.0
    """Time spent in the mode's own work (image conversion, tracking, integration), reading the
    scan left out."""


def _finite(T: np.ndarray) -> bool:
    return T.shape == (4, 4) and bool(np.isfinite(T).all())


class LegacyOdometry:
    """Frame-to-frame ``compute_rgbd_odometry`` with a colour or hybrid Jacobian."""

    def __init__(self, cam: Camera, hybrid: bool):
        K = cam.K
        self.intrinsic = o3d.camera.PinholeCameraIntrinsic(cam.width, cam.height, K[0, 0],
                                                           K[1, 1], K[0, 2], K[1, 2])
        odo = o3d.pipelines.odometry
        self.jacobian = (odo.RGBDOdometryJacobianFromHybridTerm() if hybrid
                         else odo.RGBDOdometryJacobianFromColorTerm())
        self.option = odo.OdometryOption(depth_max=cam.depth_max)
        self.depth_max = cam.depth_max

    def image(self, rgb: np.ndarray, depth: np.ndarray):
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb)),
            o3d.geometry.Image(np.ascontiguousarray(depth, dtype=np.float32)),
            depth_scale=1.0, depth_trunc=self.depth_max, convert_rgb_to_intensity=True)

    def relative(self, source, target, init: np.ndarray) -> np.ndarray | None:
        ok, T, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
            source, target, self.intrinsic, init, self.jacobian, self.option)
        return np.asarray(T) if ok else None


class TensorOdometry:
    """Frame-to-frame ``rgbd_odometry_multi_scale`` with one of the tensor API's methods."""

    def __init__(self, cam: Camera, method):
        self.K = o3c.Tensor(cam.K, o3c.float64)
        self.method = method
        self.depth_max = cam.depth_max

    def image(self, rgb: np.ndarray, depth: np.ndarray):
        return o3d.t.geometry.RGBDImage(
            o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb))),
            o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth[..., None],
                                                                 dtype=np.float32))))

    def relative(self, source, target, init: np.ndarray) -> np.ndarray | None:
        try:
            res = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                source, target, self.K, o3c.Tensor(init, o3c.float64), depth_scale=1.0,
                depth_max=self.depth_max, method=self.method)
        except RuntimeError:
            return None
        return res.transformation.numpy()


class FrameToFrame:
    """Chains an odometry's relative motions into camera-to-world poses."""

    def __init__(self, odometry, velocity: bool):
        self.odometry = odometry
        self.velocity = velocity
        self.prev: object | None = None  # the previous frame, as the odometry takes it
        self.pose = np.eye(4)
        self.motion = np.eye(4)  # the last accepted relative motion

    def track(self, rgb: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, bool]:
        cur = self.odometry.image(rgb, depth)
        failed = False
        if self.prev is not None:
            guess = self.motion if self.velocity else np.eye(4)
            T = self.odometry.relative(cur, self.prev, guess)  # camera i -> camera i-1
            failed = T is None or not _finite(T)
            if not failed:
                self.pose = self.pose @ T
                self.motion = T
        self.prev = cur
        return self.pose.copy(), failed


class DenseSlam:
    """Frame-to-model tracking and TSDF integration with ``open3d.t.pipelines.slam.Model``."""

    def __init__(self, cam: Camera):
        s = DENSE_SLAM
        dev = o3c.Device("CPU:0")
        K = o3c.Tensor(cam.K, o3c.float64)
        self.T = o3c.Tensor(np.eye(4), o3c.float64)
        self.model = o3d.t.pipelines.slam.Model(s["voxel_size"], s["block_resolution"],
                                                s["block_count"], self.T, dev)
        self.input = o3d.t.pipelines.slam.Frame(cam.height, cam.width, K, dev)
        self.raycast = o3d.t.pipelines.slam.Frame(cam.height, cam.width, K, dev)
        self.depth_max = cam.depth_max
        self.index = 0

    def track(self, rgb: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, bool]:
        s = DENSE_SLAM
        colour = np.ascontiguousarray(rgb, dtype=np.float32) / 255.0
        self.input.set_data_from_image("color", o3d.t.geometry.Image(o3c.Tensor(colour)))
        self.input.set_data_from_image("depth", o3d.t.geometry.Image(o3c.Tensor(
            np.ascontiguousarray(depth[..., None], dtype=np.float32))))
        failed = False
        if self.index > 0:
            try:
                delta = self.model.track_frame_to_model(
                    self.input, self.raycast, 1.0, self.depth_max, s["depth_diff"]).transformation
                failed = not _finite(delta.numpy())
            except RuntimeError:
                failed = True
            if not failed:
                self.T = self.T @ delta
        self.model.update_frame_pose(self.index, self.T)
        self.model.integrate(self.input, 1.0, self.depth_max, s["trunc_voxel_multiplier"])
        self.model.synthesize_model_frame(self.raycast, 1.0, s["depth_min"], self.depth_max,
                                          s["trunc_voxel_multiplier"], False)
        self.index += 1
        return self.T.numpy().copy(), failed


def tracker(mode: str, cam: Camera):
    """A fresh tracker of ``mode`` (one of :data:`MODES`): ``track(rgb, depth) -> (pose,
    failed)`` for each frame in order."""
    method = o3d.t.pipelines.odometry.Method
    odometries: dict[str, Callable] = {
        "legacy-color": lambda: LegacyOdometry(cam, hybrid=False),
        "legacy-hybrid": lambda: LegacyOdometry(cam, hybrid=True),
        "t-point2plane": lambda: TensorOdometry(cam, method.PointToPlane),
        "t-intensity": lambda: TensorOdometry(cam, method.Intensity),
        "t-hybrid": lambda: TensorOdometry(cam, method.Hybrid),
    }
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; the modes are {', '.join(MODES)}")
    if cam.init not in INITS:
        raise ValueError(f"unknown init {cam.init!r}; one of {', '.join(INITS)}")
    if mode == "t-dense-slam":
        return DenseSlam(cam)
    return FrameToFrame(odometries[mode](), velocity=cam.init == "velocity")


def run_mode(mode: str, cam: Camera, frames: Iterable, total: int, label: str = "",
             every: int = 100) -> PeerRun:
    """Track ``frames`` (objects with ``index``, ``timestamp``, ``rgb`` (H, W, 3) uint8 and
    ``depth`` (H, W) float32 metres) with ``mode``; a progress line on stderr every ``every``
    frames."""
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    run = PeerRun(mode)
    t0 = time.perf_counter()
    track = tracker(mode, cam)
    run.seconds += time.perf_counter() - t0
    for i, f in enumerate(frames):
        t0 = time.perf_counter()
        pose, failed = track.track(f.rgb, f.depth)
        run.seconds += time.perf_counter() - t0
        run.indices.append(f.index)
        run.stamps.append(f.timestamp)
        run.poses.append(pose)
        run.failures += failed
        if (i + 1) % every == 0 or i + 1 == total:
            fps = (i + 1) / run.seconds if run.seconds > 0 else math.inf
            eta = (total - i - 1) / fps if fps > 0 else math.inf
            print(f"peers: {label}{mode}: {i + 1}/{total} frames, {fps:.1f} fps, "
                  f"{run.failures} failed, ETA {eta:.0f} s", file=sys.stderr, flush=True)
    return run
