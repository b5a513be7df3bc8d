"""Camera paths of the synthetic generator (:mod:`pipeline.synth.synth`): seeded, periodic,
hand-held-like paths through the room, redrawn until they keep clear of every surface and move
smoothly enough between frames.

Poses are camera-to-world 4x4 in the OpenCV camera frame (x right, y down, z forward); the world is
z up, metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.synth.synth_scene import Scene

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


def _eval_waves(waves: tuple, t: np.ndarray, period: float = PATH_PERIOD) -> np.ndarray:
    """(N, dims) values at times t (N,) of a :func:`_waves` term; harmonic k has period
    ``period / k``."""
    k, amp, ph = waves
    return np.einsum("ck,nck->nc", amp, np.sin(2 * np.pi / period * k * t[:, None, None] + ph))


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
    at times t (N,) seconds, of any path kind (:func:`_loop_eval` or :func:`return_eval`)."""
    if p.get("kind") == "return":
        return return_eval(p, t)
    return _loop_eval(p, t)


def _loop_eval(p: dict, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The loop: the camera goes once per period (``PATH_PERIOD`` unless the parameters say)
    around the room's middle (or ``centre``); the target loops on a wider ellipse near the
    furniture, ahead of the camera; a ``sweep`` turns the view on top."""
    period = p.get("period", PATH_PERIOD)
    theta = p["dir"] * 2 * np.pi / period * t + p["phase"]
    pos = np.stack(
        [
            p["radius"][0] * np.cos(theta),
            p["radius"][1] * np.sin(theta),
            np.full_like(t, p["height"]),
        ],
        1,
    )
    pos += _eval_waves(p["drift"], t, period) + _eval_waves(p["shake"], t, period)
    ang = theta + p["dir"] * (p["lead"] + _eval_waves(p["lead_wave"], t, period)[:, 0])
    target_z = p["target_z"] + _eval_waves(p["target_wave"], t, period)[:, 0]
    target = np.stack([p["target_r"][0] * np.cos(ang), p["target_r"][1] * np.sin(ang), target_z], 1)
    if "centre" in p:
        pos[:, :2] += p["centre"]
        target[:, :2] += p["centre"]
    if "sweep" in p:
        target = swept(p["sweep"], pos, target, t, period)
    return pos, target, _eval_waves(p["jitter"], t, period)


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


@dataclass(frozen=True, eq=False)
class CameraPath:
    """A seeded periodic camera path: :meth:`poses` at any times; ``info`` what was drawn and
    measured (written to the scene's metadata; empty for the default family)."""

    params: dict
    info: dict

    def poses(self, times: np.ndarray) -> np.ndarray:
        """Camera-to-world poses (N, 4, 4) at ``times`` (N,) seconds."""
        return _look_at(*_path_eval(self.params, np.asarray(times, dtype=np.float64)))


def camera_path(seed: int, caster, family: str = "default", scene: Scene | None = None):
    """The seed's camera path through the scene (``caster``: a
    :mod:`pipeline.synth.synth_raycast` caster of it). Default family: parameters are redrawn
    (deterministically) until the whole loop keeps ``MIN_CLEARANCE`` from every surface and,
    sampled at 30 Hz, moves less than ``MAX_STEP`` metres and ``MAX_TURN`` degrees per step. The
    wide family (``scene`` needed) draws its path kind, speed and shape and checks more
    (:func:`wide_path`)."""
    if family == "wide":
        if scene is None:
            raise ValueError("the wide family's path needs its scene")
        return wide_path(seed, caster, scene)
    rng = np.random.default_rng([seed, 1])
    loop = np.arange(int(PATH_PERIOD * 30) + 1) / 30.0
    for _ in range(50):
        path = CameraPath(_path_params(rng), {})
        poses = path.poses(loop)
        clearance = caster.distance(poses[:, :3, 3])
        step, turn = path_steps(poses)
        if clearance.min() >= MIN_CLEARANCE and step.max() <= MAX_STEP and turn.max() <= MAX_TURN:
            return path
    raise RuntimeError("no collision-free camera path found")  # a bug in the scene layout


def camera_poses(seed: int, times: np.ndarray, caster) -> np.ndarray:
    """Camera-to-world poses (N, 4, 4) at ``times`` (N,) seconds of the default family's path
    (:func:`camera_path`)."""
    return camera_path(seed, caster).poses(times)


def path_steps(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation angle (degrees) between consecutive poses (N, 4, 4): two
    (N-1,)."""
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    rel = np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])
    return step, np.degrees(Rotation.from_matrix(rel).magnitude())


# ---------------------------------------------------------------- the wide family's paths

PATH_KINDS = ("smooth", "return", "sweep")
"""The wide family's path kinds, in the order the seed cycles through them (``seed % 3``), so
any three consecutive seeds cover every kind."""
SPEED, BASE_SPEED, LOOP_PERIOD = (0.5, 2.0), 0.32, (6.0, 24.0)
"""Range of the camera speed as a factor on the default family's mean speed (BASE_SPEED, m/s), and
of a loop's period (s): a loop's period is its length over its speed, within that range (so a
loop turns at 0.5-2 times the default's rate)."""
RETURN_PERIOD, RETURN_LENGTH = 10.0, 1.6
"""A return path's period (s: out and back within the first 300 frames at 30 fps) and its
one-way length (m) at speed 1, before the room caps it."""
SWEEP_YAW, SWEEP_RATE, SWEEP_PITCH = (30.0, 70.0), (75.0, 125.0), (8.0, 20.0)
"""A sweep's yaw amplitude (degrees), its peak yaw rate (degrees/s) and its pitch amplitude."""
WIDE_MAX_STEP, WIDE_MAX_TURN = 0.04, 3 * MAX_TURN
"""The wide family's limits per frame at 30 fps: 0.04 m (2.2 times the default's) and three times
its degrees (the default path moves about 1.1 cm and turns about 1.0 degree per frame on average,
1.8 cm and 1.6 degrees at most)."""
MIN_DEPTH, MAX_DEPTH, MIN_VALID, MAX_FLAT = 0.4, 8.0, 0.95, 0.85
"""The view check: at every sampled pose at least MIN_VALID of the rays of a coarse 640x480-like
grid have a z-depth in [MIN_DEPTH, MAX_DEPTH] m, and at most MAX_FLAT hit near-uniform
surfaces."""
_U, _V = np.meshgrid(np.linspace(-320 / 525, 320 / 525, 16), np.linspace(-240 / 525, 240 / 525, 12))
_VIEW_RAYS = np.stack([_U, _V, np.ones_like(_U)], axis=2).reshape(-1, 3)


def wide_path(seed: int, caster, scene: Scene) -> CameraPath:
    """The wide family's path: kind ``PATH_KINDS[seed % 3]``, speed and shape drawn, redrawn until
    it keeps ``MIN_CLEARANCE``, moves within ``WIDE_MAX_STEP`` / ``WIDE_MAX_TURN`` per frame and
    passes the view check. ``info`` records the draws and the measured motion."""
    kind = PATH_KINDS[seed % len(PATH_KINDS)]
    rng = np.random.default_rng([seed, 11])
    for tries in range(1, 101):
        speed = float(rng.uniform(*SPEED))
        params = (return_params if kind == "return" else loop_params)(rng, scene, speed, kind)
        path = CameraPath(params, {})
        loop = np.arange(int(params["period"] * 30) + 1) / 30.0
        poses = path.poses(loop)
        clearance = caster.distance(poses[:, :3, 3])
        step, turn = path_steps(poses)
        if (clearance.min() >= MIN_CLEARANCE and step.max() <= WIDE_MAX_STEP
                and turn.max() <= WIDE_MAX_TURN and _views_ok(poses[::3], caster, scene)):
            info = {"kind": kind, "speed": round(speed, 3), "period_s": round(params["period"], 3),
                    "tries": tries, "min_clearance_m": round(float(clearance.min()), 3),
                    "step_m": [round(float(step.mean()), 4), round(float(step.max()), 4)],
                    "turn_deg": [round(float(turn.mean()), 3), round(float(turn.max()), 3)],
                    **params.get("info", {})}
            return CameraPath(params, info)
    raise RuntimeError(f"no valid camera path for wide seed {seed}")


def _views_ok(poses: np.ndarray, caster, scene: Scene) -> bool:
    """Whether every pose (M, 4, 4) sees valid depth (and not mostly near-uniform surfaces) over
    the coarse ray grid."""
    dirs = np.einsum("kc,mrc->mkr", _VIEW_RAYS, poses[:, :3, :3]).reshape(-1, 3)
    origins = np.repeat(poses[:, :3, 3], len(_VIEW_RAYS), axis=0)
    t, gid, _ = caster.cast(origins, dirs)
    valid = (np.isfinite(t) & (t >= MIN_DEPTH) & (t <= MAX_DEPTH)).reshape(len(poses), -1)
    flat = np.isin(gid, list(scene.flat)).reshape(len(poses), -1)
    return bool((valid.mean(axis=1) >= MIN_VALID).all() and (flat.mean(axis=1) <= MAX_FLAT).all())


def _room_to_move(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """The free area's centre (2,) and how far (m, per axis) the camera may go from it."""
    room = scene.room
    x0, x1, y0, y1 = scene.free or (-room.half_x, room.half_x, -room.half_y, room.half_y)
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    reach = np.maximum(np.array([x1 - x0, y1 - y0]) / 2 - MIN_CLEARANCE - 0.1, 0.05)
    return centre, reach


def _height(rng: np.random.Generator, scene: Scene) -> float:
    return float(rng.uniform(1.1, min(1.7, scene.room.height - 0.8)))


def loop_params(rng: np.random.Generator, scene: Scene, speed: float, kind: str) -> dict:
    """A loop (kind smooth) or a loop with yaw / pitch sweeps (kind sweep) in the scene's free
    area, at ``speed`` times the default loop's pace."""
    centre, reach = _room_to_move(scene)
    p = _path_params(rng)
    k, amp, ph = p["drift"]
    room = scene.room
    radius = rng.uniform(0.4, 0.9, 2) * reach
    a, b = radius
    length = np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))  # Ramanujan's ellipse
    p.update(
        kind=kind, period=float(np.clip(length / (speed * BASE_SPEED), *LOOP_PERIOD)),
        centre=centre, radius=radius, height=_height(rng, scene),
        drift=(k, amp * min(1.0, reach.min() / 0.5), ph),
        target_r=rng.uniform(0.6, 0.85, 2) * np.array([room.half_x, room.half_y]),
        target_z=rng.uniform(0.5, 1.0),
    )
    if kind == "sweep":
        yaw, pitch = np.radians(rng.uniform(*SWEEP_YAW)), np.radians(rng.uniform(*SWEEP_PITCH))
        rate = np.radians(rng.uniform(*SWEEP_RATE))
        k_yaw = max(1, round(rate * p["period"] / (2 * np.pi * yaw)))
        k_pitch = max(1, round(k_yaw * rng.uniform(0.5, 1.5)))
        p["sweep"] = (yaw, k_yaw, rng.uniform(0, 2 * np.pi), pitch, k_pitch,
                      rng.uniform(0, 2 * np.pi))
        p["info"] = {"sweep_yaw_deg": round(float(np.degrees(yaw)), 1),
                     "sweep_pitch_deg": round(float(np.degrees(pitch)), 1),
                     "sweep_yaw_peak_deg_per_s": round(
                         float(np.degrees(yaw * 2 * np.pi * k_yaw / p["period"])), 1)}
    return p


def swept(sweep: tuple, pos: np.ndarray, target: np.ndarray, t: np.ndarray,
          period: float) -> np.ndarray:
    """Targets (N, 3) turned about the world z axis by the sweep's yaw and tilted by its pitch
    (the view stays level; pitch kept within -55..35 degrees)."""
    yaw, k_yaw, ph_yaw, pitch, k_pitch, ph_pitch = sweep
    f = target - pos
    w = 2 * np.pi / period * t
    heading = np.arctan2(f[:, 1], f[:, 0]) + yaw * np.sin(k_yaw * w + ph_yaw)
    tilt = np.arctan2(f[:, 2], np.hypot(f[:, 0], f[:, 1])) + pitch * np.sin(k_pitch * w + ph_pitch)
    tilt = np.clip(tilt, np.radians(-55.0), np.radians(35.0))
    return pos + np.stack([np.cos(tilt) * np.cos(heading), np.cos(tilt) * np.sin(heading),
                           np.sin(tilt)], axis=1)


def return_params(rng: np.random.Generator, scene: Scene, speed: float, kind: str) -> dict:
    """Out along the free area's longer axis and back over the same stretch, looking at one side;
    the way back runs beside the way out (a thin loop), so each frame of the return sees what the
    way out saw."""
    centre, reach = _room_to_move(scene)
    axis = 0 if reach[0] >= reach[1] else 1
    length = min(speed * RETURN_LENGTH, 2 * reach[axis])
    across = scene.room.half_y if axis == 0 else scene.room.half_x
    p = {
        "kind": kind, "period": RETURN_PERIOD, "centre": centre, "axis": axis,
        "sign": float(rng.choice([-1.0, 1.0])), "length": length,
        "offset": min(rng.uniform(0.1, 0.25), 0.8 * reach[1 - axis]),
        "height": _height(rng, scene),
        "drift": _waves(rng, [2, 3], (0.01, 0.04)),
        "shake": _waves(rng, rng.choice(np.arange(7, 16), 3, replace=False), (0.002, 0.005)),
        "side": float(rng.choice([-1.0, 1.0])),
        "look_dist": rng.uniform(0.7, 0.95) * across,
        "follow": rng.uniform(0.7, 1.1),
        "look_wave": _waves(rng, [2, 3], (0.1, 0.35), dims=1),
        "target_z": rng.uniform(0.5, 1.1),
        "target_wave": _waves(rng, [3], (0.1, 0.2), dims=1),
        "jitter": _waves(
            rng, rng.choice(np.arange(4, 12), 3, replace=False), tuple(np.radians([0.3, 0.7]))
        ),
    }
    p["info"] = {"return_length_m": round(float(length), 3), "return_axis": "xy"[axis],
                 "return_offset_m": round(float(p["offset"]), 3)}
    return p


def return_eval(p: dict, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The return path's centres, targets and jitter (as :func:`_path_eval`): at time 0 and at
    every multiple of the period the camera is back at its start."""
    period = p["period"]
    w = 2 * np.pi / period * t
    along = -0.5 * p["sign"] * p["length"] * np.cos(w)  # one end, the other at half the period
    ax, across = np.eye(2)[p["axis"]], np.eye(2)[1 - p["axis"]]
    pos = np.zeros((len(t), 3))
    pos[:, :2] = p["centre"] + along[:, None] * ax + (p["offset"] * np.sin(w))[:, None] * across
    pos[:, 2] = p["height"]
    pos += _eval_waves(p["drift"], t, period) + _eval_waves(p["shake"], t, period)
    ahead = p["follow"] * along + _eval_waves(p["look_wave"], t, period)[:, 0]
    target = np.zeros((len(t), 3))
    target[:, :2] = p["centre"] + ahead[:, None] * ax + p["side"] * p["look_dist"] * across
    target[:, 2] = p["target_z"] + _eval_waves(p["target_wave"], t, period)[:, 0]
    return pos, target, _eval_waves(p["jitter"], t, period)
