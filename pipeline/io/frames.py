"""World frames: the estimated world against the ground-truth world, the gravity-aligned +Y-up
frame of the exported meshes, and the trajectory MCAP (``poses.mcap``) that places both in
Foxglove.

The estimated world is the frame of ``trajectory.txt`` (the first camera's OpenCV frame after the
SLAM pass). Every function here takes and returns camera-to-world 4x4 poses in the OpenCV camera
frame (x right, y down, z forward) and 4x4 rigid transforms that map points of one world into
another.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.io.mcap_io import FRAME_CAMERA, FRAME_WORLD, POSES_METADATA_NAME, ScanWriter

GT_UP: dict[str, tuple[float, float, float]] = {"tum": (0.0, 0.0, 1.0)}
"""Scan formats whose ground-truth world is gravity aligned, and its up axis there: TUM's motion
capture frame is z up, and so is the generated scenes' world (``synth`` writes TUM layout)."""

Y_UP = np.array([0.0, 1.0, 0.0])


def _rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _project_so3(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def align_worlds(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """The rigid 4x4 ``A`` taking the estimated world into the ground-truth world, from matched
    camera-to-world poses est, gt (N, 4, 4), N >= 1: the rotation is the chordal mean of the
    per-frame ``R_gt R_est^T`` (defined from one frame on, whatever the path's shape), the
    translation the mean of ``p_gt - R p_est``. So ``A @ est[i]`` is close to ``gt[i]``."""
    est, gt = np.asarray(est, np.float64), np.asarray(gt, np.float64)
    if est.shape != gt.shape or est.ndim != 3 or est.shape[1:] != (4, 4) or len(est) == 0:
        raise ValueError(f"expected two (N, 4, 4) pose arrays, N >= 1, got {est.shape}, "
                         f"{gt.shape}")
    R = _project_so3(np.einsum("nij,nkj->ik", gt[:, :3, :3], est[:, :3, :3]))
    t = np.mean(gt[:, :3, 3] - est[:, :3, 3] @ R.T, axis=0)
    return _rigid(R, t)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3x3) taking unit direction ``a`` onto unit direction ``b``."""
    a = np.asarray(a, np.float64) / np.linalg.norm(a)
    b = np.asarray(b, np.float64) / np.linalg.norm(b)
    v, c = np.cross(a, b), float(np.dot(a, b))
    if c < -1.0 + 1e-12:  # opposite: half a turn about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    V = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + V + V @ V / (1.0 + c)


def cameras_up(poses: np.ndarray, level: float = 0.1) -> np.ndarray:
    """The world's up direction (unit) as the cameras (N, 4, 4 camera-to-world) show it.

    A hand-held camera keeps its x axis about level while it turns and tilts, so when the x axes
    lie near one plane (the smallest eigenvalue of their scatter under ``level`` times the
    middle one) up is that plane's normal, whatever the cameras' pitch; otherwise (cameras that
    roll, or never turn) it is the mean of the cameras' -y axes (OpenCV's y points down). Either
    way it points the side of the mean -y."""
    P = np.asarray(poses, np.float64)
    up = -P[:, :3, 1].mean(axis=0)
    x = P[:, :3, 0]
    w, V = np.linalg.eigh(x.T @ x / len(x))
    normal = V[:, 0]
    if w[0] < level * w[1] and abs(normal @ up) > 1e-9:
        up = normal * np.sign(normal @ up)
    n = np.linalg.norm(up)
    if not n > 1e-9:
        raise ValueError("the cameras' up directions cancel out")
    return up / n


def gltf_transform(est: np.ndarray, gt: dict[int, np.ndarray], fmt: str
                   ) -> tuple[np.ndarray, dict]:
    """The rigid 4x4 taking the estimated world (metres) into the exported meshes' frame:
    gravity aligned, +Y up, metres (glTF's convention, and Blender's default OBJ import), and
    a record of how it was found.

    With ground truth in a gravity-aligned world (:data:`GT_UP`), the estimated world is aligned
    to it (:func:`align_worlds`) and its up axis turned onto +Y, so the mesh lies in the
    ground-truth world's axes. Otherwise the cameras' up direction (:func:`cameras_up`) is
    turned onto +Y.

    Args:
        est: (N, 4, 4) estimated camera-to-world poses, one per frame.
        gt: frame index -> ground-truth pose, for the frames that have one.
        fmt: the scan's source format.
    """
    est = np.asarray(est, np.float64)
    idx = sorted(i for i in gt if 0 <= i < len(est))
    if idx and fmt in GT_UP:
        A = align_worlds(est[idx], np.stack([gt[i] for i in idx]))
        T = _rigid(rotation_between(np.asarray(GT_UP[fmt]), Y_UP), np.zeros(3)) @ A
        info = {"up_from": f"ground truth ({fmt}: world up {list(GT_UP[fmt])}, {len(idx)} poses)"}
    else:
        T = _rigid(rotation_between(cameras_up(est), Y_UP), np.zeros(3))
        info = {"up_from": f"the cameras' up direction ({len(est)} cameras)"}
    return T, info


def write_trajectory_mcap(path: Path, stage: str, stamps, poses: np.ndarray,
                          gt: dict[int, np.ndarray]) -> dict:
    """``poses.mcap``: a stage's trajectory as Foxglove PoseInFrame (``/<stage>/pose``, frame
    ``<stage>_world``) and /tf world -> ``<stage>_world`` -> ``camera_<stage>``.

    world -> ``<stage>_world`` is the alignment of the estimated world to the ground truth
    (:func:`align_worlds` over the frames with a ground-truth pose ``gt``), the identity without
    ground truth; then the scan's ``world`` and this file's are the same frame. A scan without
    ground truth publishes no camera pose, so here ``camera_<stage>`` -> camera (identity) places
    its images. Returns the ``spslam.poses`` metadata record written."""
    poses = np.asarray(poses, np.float64)
    world, camera = f"{stage}_world", f"camera_{stage}"
    idx = sorted(i for i in gt if 0 <= i < len(poses))
    A = align_worlds(poses[idx], np.stack([gt[i] for i in idx])) if idx else np.eye(4)
    meta = {"stage": stage, "aligned_to_ground_truth": bool(idx), "ground_truth_poses": len(idx),
            "world_from_estimate": A.tolist(), "estimate_frame": world, "camera_frame": camera}
    with ScanWriter(path) as mc:
        for i, (t, T) in enumerate(zip(stamps, poses, strict=True)):
            mc.write_transform(i, float(t), FRAME_WORLD, world, A)
            mc.write_pose(f"/{stage}/pose", i, float(t), T, world, camera)
            if not gt:
                mc.write_transform(i, float(t), camera, FRAME_CAMERA, np.eye(4))
        mc.add_metadata(meta, POSES_METADATA_NAME)
    return meta
