"""Scene families of the generator: the default family unchanged, the wide family varied within its
stated ranges (rooms, furniture, textures, light, exposure, path kinds and speeds), valid depth on
the benchmark's report scenes."""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.synth import synth, synth_path, synth_wide
from pipeline.synth.synth import SynthOptions, generate
from pipeline.synth.synth_raycast import Open3dCaster
from pipeline.synth.synth_wide import build_wide_scene
from tests.helpers import run_cli

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

from benchlib import SPLITS

TINY = dict(frames=6, width=64, height=48)
REPORT = [scene for scene, _ in SPLITS["report"].runs]
SEEDS = [0, 1, 2, 3, 4, 5, *REPORT]

# Written by the generator before scene families existed (commit db0ade9), 64x48, clean: the
# ground-truth lines of frames 0 and 5, and the sums of frame 0's depth PNG and colour PNG.
PINNED = {
    0: ("1000.000000 -0.627834936 -0.223349724 1.345306276 -0.353126711 0.766068422 "
        "-0.486585135 0.227322692",
        "1000.166667 -0.589935530 -0.244285341 1.342978317 -0.382856752 0.741162139 "
        "-0.490199848 0.252593548", 33109332, 684288),
    1: ("1000.000000 0.370205516 -0.341292620 1.220004542 -0.768350972 0.246162127 "
        "-0.174846463 0.564331202",
        "1000.166667 0.413727531 -0.319052655 1.216668357 -0.784056675 0.198008056 "
        "-0.141094892 0.571086833", 33405177, 637348),
}


def _digest(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _frames(root: Path, kind: str) -> list[np.ndarray]:
    names = [ln.split()[1] for ln in (root / f"{kind}.txt").read_text().splitlines()[3:]]
    out = []
    for name in names:
        img = cv2.imread(str(root / name), cv2.IMREAD_UNCHANGED)
        assert img is not None, name
        out.append(img)
    return out


@pytest.fixture(scope="module")
def paths():
    """The wide family's scene, caster and path of every seed in SEEDS."""
    return {seed: synth.scene_and_path(SynthOptions(seed=seed, family="wide"), "open3d")
            for seed in SEEDS}


def test_default_family_is_unchanged(tmp_path):
    for seed, (first, sixth, depth_sum, rgb_sum) in PINNED.items():
        root = generate(tmp_path / f"s{seed}", SynthOptions(**TINY, seed=seed)).root
        lines = (root / "groundtruth.txt").read_text().splitlines()[3:]
        for got, want in ((lines[0], first), (lines[5], sixth)):
            np.testing.assert_allclose([float(v) for v in got.split()],
                                       [float(v) for v in want.split()], rtol=0, atol=2e-9)
        assert int(_frames(root, "depth")[0].astype(np.int64).sum()) == pytest.approx(
            depth_sum, rel=1e-5)
        assert int(_frames(root, "rgb")[0].astype(np.int64).sum()) == pytest.approx(
            rgb_sum, rel=1e-4)
        meta = json.loads((root / "synth.json").read_text())
        assert "family" not in meta["options"]  # the metadata file as before families
        assert not {"scene", "path", "exposure"} & set(meta)
    named = generate(tmp_path / "named", SynthOptions(**TINY, family="default")).root
    assert _digest(named) == _digest(tmp_path / "s0")


def test_wide_rooms_and_furniture_vary_within_their_ranges():
    rooms, pieces = [], set()
    for seed in SEEDS:
        scene = build_wide_scene(seed)
        lo = np.min([o.vertices.min(axis=0) for o in scene.objects[:6]], axis=0)
        hi = np.max([o.vertices.max(axis=0) for o in scene.objects[:6]], axis=0)
        ext = hi - lo
        assert 3.0 <= ext[0] <= 8.0 and 3.0 <= ext[1] <= 7.0 and 2.4 <= ext[2] <= 3.2
        np.testing.assert_allclose(scene.info["room_m"], ext, atol=1e-3)
        for o in scene.objects:  # every piece inside the room
            assert (o.vertices >= lo - 1e-9).all() and (o.vertices <= hi + 1e-9).all(), o.name
        x0, x1, y0, y1 = scene.free
        assert x1 - x0 >= synth_wide.AISLE - 1e-9 and y1 - y0 >= synth_wide.AISLE - 1e-9
        for o in scene.objects:  # the centre items stand clear of the wall pieces
            if o.name in ("coffee_table", "ball"):
                lo2, hi2 = o.vertices[:, :2].min(axis=0), o.vertices[:, :2].max(axis=0)
                assert (lo2 >= [x0, y0]).all() and (hi2 <= [x1, y1]).all(), o.name
        assert len(scene.info["wall_pieces"]) >= 2
        rooms.append(ext)
        pieces.add(tuple((p["kind"], p["wall"]) for p in scene.info["wall_pieces"]))
    rooms_arr = np.array(rooms)
    assert (np.ptp(rooms_arr, axis=0) > [2.0, 1.5, 0.3]).all()  # the seeds span the ranges
    assert len(pieces) == len(SEEDS)  # no two seeds with the same furniture


def test_wide_textures_and_light_vary_within_their_ranges():
    flat_walls = 0
    for seed in SEEDS:
        scene = build_wide_scene(seed)
        assert np.linalg.norm(scene.light) == pytest.approx(1.0)
        elevation = np.degrees(np.arcsin(scene.light[2]))
        assert 25.0 <= elevation <= 85.0
        assert 0.6 <= scene.ambient <= 1.0 and 0.05 <= scene.diffuse <= 0.4
        for k, o in enumerate(scene.objects):
            tex = o.texture
            assert 0.05 <= tex.period <= 1.5 and 1.0 <= tex.noise_freq <= 8.0
            if k in scene.flat:  # near-uniform: little pattern contrast and shading
                assert np.abs(tex.accent - tex.base).max() <= synth_wide.FLAT
                assert tex.shade <= synth_wide.FLAT
            else:
                assert tex.shade >= synth_wide.SHADE[0]
        room_flat = [k for k in scene.flat if k < 6]
        assert len(room_flat) <= synth_wide.MAX_FLAT_SURFACES
        flat_walls += sum(scene.objects[k].name.startswith("wall") for k in room_flat)
    assert flat_walls >= 2  # near-uniform walls occur


def test_a_seed_without_a_valid_path_gets_fewer_near_uniform_surfaces():
    seed = 38  # every path of its scene sees mostly near-uniform walls: two of them
    scene, _, path = synth.scene_and_path(SynthOptions(seed=seed, family="wide"), "open3d")
    first = build_wide_scene(seed)
    assert len([k for k in first.flat if k < 6]) == 2
    assert scene.info["max_flat_surfaces"] < 2 and path.info["kind"] == "sweep"
    for a, b in zip(first.objects, scene.objects, strict=True):  # the same geometry
        assert np.array_equal(a.vertices, b.vertices)


def test_wide_scene_is_deterministic():
    a, b = build_wide_scene(7), build_wide_scene(7)
    assert a.info == b.info and len(a.objects) == len(b.objects)
    for x, y in zip(a.objects, b.objects, strict=True):
        assert np.array_equal(x.vertices, y.vertices)
        assert np.array_equal(x.texture.accent, y.texture.accent)


def test_wide_paths_vary_in_kind_speed_and_turn_rate(paths):
    rc0 = Open3dCaster(synth.build_scene(0))
    _, base_turn = synth.path_steps(synth.camera_poses(0, np.arange(361) / 30.0, rc0))
    steps, turns, peaks = {}, {}, {}
    for seed, (scene, rc, path) in paths.items():
        assert path.info["kind"] == synth_path.PATH_KINDS[seed % 3]
        poses = path.poses(np.arange(300) / 30.0)
        step, turn = synth.path_steps(poses)
        assert step.max() <= synth_path.WIDE_MAX_STEP + 1e-3
        assert turn.max() <= synth_path.WIDE_MAX_TURN + 0.1
        assert rc.distance(poses[:, :3, 3]).min() >= synth_path.MIN_CLEARANCE - 0.03
        room = scene.room
        assert (np.abs(poses[:, 0, 3]) < room.half_x).all()
        assert (np.abs(poses[:, 1, 3]) < room.half_y).all()
        assert ((poses[:, 2, 3] > 0.5) & (poses[:, 2, 3] < room.height - 0.5)).all()
        assert (poses[:, 2, 1] < -0.5).all()  # upright: the camera's down axis points down
        assert synth_path.SPEED[0] <= path.info["speed"] <= synth_path.SPEED[1]
        steps[seed], turns[seed], peaks[seed] = step.mean(), turn.mean(), turn.max()
    sweeps = [s for s in paths if paths[s][2].info["kind"] == "sweep"]
    others = [s for s in paths if paths[s][2].info["kind"] != "sweep"]
    # the sweeps are the fast-rotation kind: 1.5-3 times the default path's turn rate
    assert min(turns[s] for s in sweeps) > 1.5 * base_turn.mean()
    assert max(peaks[s] for s in sweeps) > 2.5 * base_turn.max()
    assert min(turns[s] for s in sweeps) > max(turns[s] for s in others)
    assert max(steps.values()) > 1.8 * min(steps.values())  # camera speeds differ


def test_return_path_comes_back_over_the_same_area(paths):
    returns = [p for _, _, p in paths.values() if p.info["kind"] == "return"]
    assert len(returns) >= 2
    for path in returns:
        period = path.params["period"]
        ends = path.poses(np.array([0.0, period]))
        np.testing.assert_allclose(ends[1], ends[0], atol=1e-9)  # closed: a loop back to start
        poses = path.poses(np.arange(300) / 30.0)  # 10 s: one period
        centres = poses[:, :3, 3]
        assert np.linalg.norm(centres[-1] - centres[0]) < 0.02  # 300 frames end near the start
        assert np.linalg.norm(centres - centres[0], axis=1).max() > 0.5
        t = np.linspace(0.0, period / 2, 31)
        out, back = path.poses(t), path.poses(period - t)  # the same place, going and coming
        gap = np.linalg.norm(out[:, :3, 3] - back[:, :3, 3], axis=1)
        assert gap.max() <= 2 * path.params["offset"] + 0.1
        view = np.degrees(np.arccos(np.clip(np.einsum("ni,ni->n", out[:, :3, 2],
                                                      back[:, :3, 2]), -1, 1)))
        assert np.median(view) < 30.0


@pytest.mark.parametrize("seed", REPORT)
def test_report_scenes_have_valid_depth_and_metadata(seed, tmp_path):
    for noise in (False, True):
        opts = SynthOptions(frames=16, width=80, height=60, seed=seed, family="wide", noise=noise)
        root = generate(tmp_path / f"n{noise}", opts).root
        for png in _frames(root, "depth"):
            z = png / 5000.0
            valid = (z >= 0.4) & (z <= 8.0)
            # noisy: the edge dropouts (at least a pixel wide) cost a larger share at 80x60
            # than at 640x480 (84-92 % valid at 160x120)
            assert valid.mean() >= (0.5 if noise else 0.95)
        meta = json.loads((root / "synth.json").read_text())
        assert meta["options"]["family"] == "wide" and meta["options"]["seed"] == seed
        assert meta["path"]["kind"] == synth_path.PATH_KINDS[seed % 3]
        assert {"room_m", "wall_pieces", "near_uniform", "light", "textures"} <= set(
            meta["scene"])
        assert {"drift", "steps"} <= set(meta["exposure"])


def test_wide_exposure_changes_the_clean_images(tmp_path):
    seed = REPORT[0]
    root = generate(tmp_path / "w", SynthOptions(**TINY, seed=seed, family="wide")).root
    gains = synth_wide.exposure_gain(synth_wide.exposure(seed), np.arange(6) / 30.0)
    assert ((gains >= 0.6) & (gains <= 1.4)).all() and np.ptp(gains) > 0
    scene = build_wide_scene(seed)
    pose = synth.parse_pose_line((root / "groundtruth.txt").read_text().splitlines()[-1])
    _, rgb, _ = synth.render(scene, Open3dCaster(scene), pose,
                             synth.pixel_rays(synth.intrinsics_for(64, 48)))
    want = np.round(np.clip(rgb * gains[5], 0.0, 1.0) * 255.0).astype(np.uint8)
    np.testing.assert_array_equal(_frames(root, "rgb")[5][..., ::-1], want)
    gain = synth_wide.exposure_gain({"drift": [], "steps": [[0.2, 5.0, 0.1]]}, np.array([0, 10.0]))
    np.testing.assert_allclose(gain, [1.0, 1.2], atol=1e-9)  # an auto-exposure step


def test_wide_generate_is_deterministic_and_the_cli_takes_the_family(tmp_path, capsys):
    a = generate(tmp_path / "a", SynthOptions(frames=3, width=48, height=36, seed=4,
                                              family="wide"))
    code, _, err = run_cli(capsys, "synth", tmp_path / "b", "--frames", "3", "--width", "48",
                           "--height", "36", "--seed", "4", "--family", "wide")
    assert code == 0, err
    assert _digest(a.root) == _digest(tmp_path / "b")
    with pytest.raises(ValueError):
        SynthOptions(family="nope")
