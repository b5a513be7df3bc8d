"""Camera paths of the synthetic generator (:mod:`pipeline.synth.synth`): seeded, periodic,
hand-held-like paths through the room, redrawn until they keep clear of every surface and move
smoothly enough between frames.

Poses are camera-to-world 4x4 in the OpenCV camera frame (x right, y down, z forward); the world is
z up, metres.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

PATH_PERIOD = 12.0
"""Seconds per loop of the (closed, periodic) camera path."""
MIN_CLEARANCE = 0.45
"""Metres between every camera centre on the path and the nearest surface."""
MAX_STEP, MAX_TURN = 0.018, 1.8
"""Largest camera motion between frames at 30 fps: metres, degrees."""


def _waves(rng: np.random.Generator, harmonics, amp: tuple[float, float], dims: int = 3) -> tuple:
    """Seeded sum-of-sinusoids term: (harmonics (K,), amplitudes (dims, K), phases (dims, K))."""
    k = np.asarray(harmonics, dtype=np.float64)
    return k, rng.uniform(*amp, (dims, len(k))), rng.uniform(0, 2 * np.pi, (dims, len(k)))


def _eval_waves(waves: tuple, t: np.ndarray) -> np.ndarray:
    """(N, dims) values at times t (N,) of a :func:`_waves` term; harmonic k has period
    PATH_PERIOD / k."""
    k, amp, ph = waves
    return np.einsum("ck,nck->nc", amp, np.sin(2 * np.pi / PATH_PERIOD * k * t[:, None, None] + ph))


def _path_params(rng: np.random.Generator) -> dict:
    """Seeded amplitudes and phases of the periodic path (positions in metres, angles in
    radians)."""
    return {
        "dir": float(rng.choice([-1.0, 1.0])),
        "phase": rng.uniform(0, 2 * np.pi),
        "radius": np.array([rng.uniform(0.55, 0.8), rng.uniform(0.35, 0.5)]),
        "height": rng.uniform(1.3, 1.5),
        "drift": _waves(rng, [2, 3], (0.03, 0.08)),  # slow wandering of the loop
        # hand tremor
        "shake": _waves(rng, rng.choice(np.arange(7, 16), 3, replace=False), (0.002, 0.005)),
        "lead": rng.uniform(1.3, 1.9),  # how far (radians) the target runs ahead of the camera
        "lead_wave": _waves(rng, [2], (0.05, 0.15), dims=1),
        "target_r": np.array([rng.uniform(1.6, 2.0), rng.uniform(1.3, 1.6)]),
        "target_z": rng.uniform(0.6, 0.9),
        "target_wave": _waves(rng, [3], (0.1, 0.2), dims=1),
        "jitter": _waves(
            rng, rng.choice(np.arange(4, 12), 3, replace=False), tuple(np.radians([0.3, 0.7]))
        ),
    }


def _path_eval(p: dict, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera centres (N, 3), look-at targets (N, 3) and (roll, pitch, yaw) jitter (N, 3) in radians
    at times t (N,) seconds. The camera loops once per PATH_PERIOD around the room's middle; the
    target loops on a wider ellipse near the furniture, ahead of the camera."""
    theta = p["dir"] * 2 * np.pi / PATH_PERIOD * t + p["phase"]
    pos = np.stack(
        [
            p["radius"][0] * np.cos(theta),
            p["radius"][1] * np.sin(theta),
            np.full_like(t, p["height"]),
        ],
        1,
    )
    pos += _eval_waves(p["drift"], t) + _eval_waves(p["shake"], t)
    ang = theta + p["dir"] * (p["lead"] + _eval_waves(p["lead_wave"], t)[:, 0])
    target_z = p["target_z"] + _eval_waves(p["target_wave"], t)[:, 0]
    target = np.stack([p["target_r"][0] * np.cos(ang), p["target_r"][1] * np.sin(ang), target_z], 1)
    return pos, target, _eval_waves(p["jitter"], t)


def _look_at(pos: np.ndarray, target: np.ndarray, jitter: np.ndarray) -> np.ndarray:
    """Camera-to-world poses (N, 4, 4), OpenCV frame, z towards the target, x level with the floor
    (world z up), then rotated in the camera frame by the small (roll, pitch, yaw) jitter (N, 3)."""
    f = target - pos
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    d = np.cross(f, r)
    # about camera z (roll), x (pitch), y (yaw)
    jit = Rotation.from_euler("zxy", jitter).as_matrix()
    poses = np.tile(np.eye(4), (len(pos), 1, 1))
    poses[:, :3, :3] = np.stack([r, d, f], axis=2) @ jit
    poses[:, :3, 3] = pos
    return poses


def camera_poses(seed: int, times: np.ndarray, caster) -> np.ndarray:
    """Camera-to-world poses (N, 4, 4) at ``times`` (N,) seconds. The path is periodic; parameters
    are redrawn (deterministically) until the whole loop keeps ``MIN_CLEARANCE`` from every surface
    and, sampled at 30 Hz, moves less than ``MAX_STEP`` metres and ``MAX_TURN`` degrees per step.
    ``caster`` is a :mod:`pipeline.synth.synth_raycast` caster of the scene."""
    rng = np.random.default_rng([seed, 1])
    loop = np.arange(int(PATH_PERIOD * 30) + 1) / 30.0
    for _ in range(50):
        params = _path_params(rng)
        poses = _look_at(*_path_eval(params, loop))
        clearance = caster.distance(poses[:, :3, 3])
        step, turn = path_steps(poses)
        if clearance.min() >= MIN_CLEARANCE and step.max() <= MAX_STEP and turn.max() <= MAX_TURN:
            return _look_at(*_path_eval(params, np.asarray(times, dtype=np.float64)))
    raise RuntimeError("no collision-free camera path found")  # a bug in the scene layout


def path_steps(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation angle (degrees) between consecutive poses (N, 4, 4): two
    (N-1,)."""
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    rel = np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])
    return step, np.degrees(Rotation.from_matrix(rel).magnitude())
