"""The wide family of generated scenes (``synth --family wide``): rooms, furniture, textures,
lighting and exposure drawn from wider ranges than the default family's one room, so that settings
chosen on some scenes can be judged on others. The camera paths of the family are
:mod:`pipeline.synth.synth_path`'s.

What a seed draws (each range is stated by the constants below and recorded, per scene, in
``synth.json``):

- the room: 3-8 m by 3-7 m, 2.4-3.2 m high;
- the wall pieces (sofa, shelf, table, cabinet): 0-3 per wall, at least 2 in all, each kind drawn,
  its length, depth and height scaled by 0.75-1.2 (less where two opposite walls' pieces would
  leave the camera an aisle narrower than :data:`AISLE`); each corner item and the coffee table
  present or not;
- textures: every object's pattern period (0.05-1.5 m) and brightness-noise frequency (1-8
  cycles/m) redrawn, its contrast 0.35-1 (accent colour blended towards the base colour); some
  surfaces near-uniform (contrast and shade under 0.1): a wall with probability 0.3, the ceiling
  0.5, the floor 0.2 (at most two of the room's six surfaces; fewer where no camera path of the
  seed passes the view check with two, :func:`pipeline.synth.synth.generate`), a piece of
  furniture 0.15;
- the light: direction (elevation 25-85 degrees), diffuse strength 0.05-0.4 and ambient level
  0.6-1.0;
- exposure over time (clean and noisy modes): slow drift up to +-10 % per term and up to two
  auto-exposure steps of up to +-20 %.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from pipeline.synth.synth_scene import (
    NOISE_GRID,
    PIECE_DEPTH,
    WALL_GAP,
    WALL_PIECES,
    Room,
    Scene,
    SceneObject,
    Spot,
    centre_items,
    corner_items,
    room_surfaces,
)

HALF_X, HALF_Y, HEIGHT = (1.5, 4.0), (1.5, 3.5), (2.4, 3.2)
"""Ranges of the room's half extents and height (m)."""
CORNER_ZONE = 0.75
"""Metres at each end of a wall left to the corner items."""
AISLE = 1.5
"""Width (m) that the wall pieces of two opposite walls leave free between them."""
PIECE_SCALE = (0.75, 1.2)
FLAT_CHANCE = {"wall": 0.3, "ceiling": 0.5, "floor": 0.2, "object": 0.15}
"""Chance that a surface is near-uniform."""
MAX_FLAT_SURFACES = 2
"""At most this many of the room's walls, floor and ceiling are near-uniform."""
PERIOD, NOISE_FREQ, CONTRAST, SHADE, FLAT = (0.05, 1.5), (1.0, 8.0), (0.35, 1.0), (0.25, 0.8), 0.1
"""Texture ranges: pattern period (m), noise frequency (cycles/m), contrast, shade; FLAT the
upper bound of a near-uniform surface's contrast and shade."""
ELEVATION, DIFFUSE, AMBIENT = (25.0, 85.0), (0.05, 0.4), (0.6, 1.0)
EXPOSURE_DRIFT, EXPOSURE_STEP = 0.1, 0.2
"""Largest amplitude of each of the two slow exposure terms, and of an auto-exposure step."""


def build_wide_scene(seed: int, max_flat: int = MAX_FLAT_SURFACES) -> Scene:
    """The seeded room of the wide family (the ranges are the module's), with at most
    ``max_flat`` near-uniform room surfaces (a lower cap changes those surfaces' textures only).
    Same seed, same scene, bit for bit; ``Scene.info`` says what was drawn."""
    rng = np.random.default_rng([seed, 10])
    grid = rng.random((NOISE_GRID,) * 3)
    room = Room(*(float(rng.uniform(*r)) for r in (HALF_X, HALF_Y, HEIGHT)))
    objects = room_surfaces(rng, room)
    plan = _furniture_plan(rng, room)
    for kind, spot in plan:
        objects += WALL_PIECES[kind](rng, room, spot)
    corners = rng.random(4) < 0.75
    coffee = bool(rng.random() < 0.7)
    free = _free_area(room, plan)
    objects += corner_items(rng, room, tuple(corners)) + centre_items(rng, room, coffee, free)
    styled, flat, textures = _restyle(np.random.default_rng([seed, 13]), objects, max_flat)
    light, ambient, diffuse = _light(np.random.default_rng([seed, 14]))
    info = {
        "room_m": [round(2 * room.half_x, 3), round(2 * room.half_y, 3), round(room.height, 3)],
        "wall_pieces": [
            {"kind": k, "wall": s.wall, "span_m": [round(v, 3) for v in s.span or ()],
             "scale": round(s.scale, 3)}
            for k, s in plan
        ],
        "corner_items": [n for n, on in zip(("lamp", "plant", "bin", "crates"), corners,
                                            strict=True) if on],
        "coffee_table": coffee,
        "objects": len(styled),
        "near_uniform": sorted({styled[k].name for k in flat}),
        "max_flat_surfaces": max_flat,
        "textures": textures,
        "light": {"direction": [round(c, 4) for c in light], "ambient": round(ambient, 3),
                  "diffuse": round(diffuse, 3)},
        "free_area_m": [round(v, 3) for v in free],
    }
    return Scene(tuple(styled), grid, room, light, ambient, diffuse, free, frozenset(flat), info)


def _furniture_plan(rng: np.random.Generator, room: Room) -> list[tuple[str, Spot]]:
    """Which wall pieces stand where: (kind, spot) pairs. Each wall's usable length (clear of the
    corner zones) is split into equal spans, one per piece."""
    for _ in range(20):
        plan = []
        for wall, (_, _, _, length) in enumerate(room.walls):
            usable = length - 2 * CORNER_ZONE
            count = int(rng.integers(0, min(3, int(usable // 1.1)) + 1))
            edges = np.linspace(-usable / 2, usable / 2, count + 1)
            for lo, hi in zip(edges[:-1], edges[1:], strict=True):
                kind = str(rng.choice(list(WALL_PIECES)))
                span = (float(lo) + 0.05, float(hi) - 0.05)
                plan.append((kind, Spot(wall, span, float(rng.uniform(*PIECE_SCALE)))))
        if len(plan) >= 2:
            return _fit_aisle(room, plan)
    raise RuntimeError("no furniture plan found")  # a bug in the ranges


def _depths(plan: list[tuple[str, Spot]]) -> list[float]:
    """How far (m, with the wall gap) the deepest piece on each wall reaches into the room."""
    out = [0.0] * 4
    for kind, spot in plan:
        out[spot.wall] = max(out[spot.wall], PIECE_DEPTH[kind] * spot.scale + WALL_GAP)
    return out


def _fit_aisle(room: Room, plan: list[tuple[str, Spot]]) -> list[tuple[str, Spot]]:
    """The plan with the pieces of two opposite walls scaled down where they would leave less
    than :data:`AISLE` between them."""
    depth = _depths(plan)
    factor = [1.0] * 4
    for a, b, width in ((0, 2, 2 * room.half_y), (1, 3, 2 * room.half_x)):
        if depth[a] + depth[b] > width - AISLE:
            factor[a] = factor[b] = (width - AISLE) / (depth[a] + depth[b])
    return [(k, replace(s, scale=s.scale * factor[s.wall])) for k, s in plan]


def _free_area(room: Room, plan: list[tuple[str, Spot]]) -> tuple[float, float, float, float]:
    """(x0, x1, y0, y1): the floor area between the wall pieces (walls -y, +x, +y, -x)."""
    d = _depths(plan)
    return (-room.half_x + d[3], room.half_x - d[1], -room.half_y + d[0], room.half_y - d[2])


def _flat_chance(name: str) -> float:
    if name.startswith("wall"):
        return FLAT_CHANCE["wall"]
    return FLAT_CHANCE.get(name, FLAT_CHANCE["object"])


def _restyle(
    rng: np.random.Generator, objects: list[SceneObject], max_flat: int
) -> tuple[list[SceneObject], set[int], dict]:
    """Every object's texture redrawn within the family's ranges, at most ``max_flat`` room
    surfaces near-uniform: (objects, indices of the near-uniform ones, a summary of the room
    surfaces' textures and the ranges drawn)."""
    out, flat, surfaces = [], set(), {}
    room_flat = 0
    for k, obj in enumerate(objects):
        tex = obj.texture
        is_flat = rng.random() < _flat_chance(obj.name)
        if k < 6:  # the room's surfaces come first
            is_flat = is_flat and room_flat < max_flat
            room_flat += int(is_flat)
        top = FLAT if is_flat else None
        contrast = rng.uniform(0.0, top) if top else rng.uniform(*CONTRAST)
        shade = rng.uniform(0.02, top) if top else rng.uniform(*SHADE)
        period = float(np.clip(tex.period * 2.0 ** rng.uniform(-1.3, 1.3), *PERIOD))
        tex = replace(tex, accent=tex.base + contrast * (tex.accent - tex.base), period=period,
                      noise_freq=float(rng.uniform(*NOISE_FREQ)), shade=float(shade))
        out.append(replace(obj, texture=tex))
        if is_flat:
            flat.add(k)
        if k < 6:
            surfaces[obj.name] = {"kind": tex.kind, "period_m": round(period, 3),
                                  "contrast": round(float(contrast), 3),
                                  "shade": round(float(shade), 3)}
    periods = [o.texture.period for o in out]
    summary = {"room_surfaces": surfaces,
               "period_m": [round(min(periods), 3), round(max(periods), 3)]}
    return out, flat, summary


def _light(rng: np.random.Generator) -> tuple[tuple[float, float, float], float, float]:
    """(unit direction towards the light, ambient, diffuse)."""
    az, el = rng.uniform(0.0, 2 * np.pi), np.radians(rng.uniform(*ELEVATION))
    d = (float(np.cos(el) * np.cos(az)), float(np.cos(el) * np.sin(az)), float(np.sin(el)))
    return d, float(rng.uniform(*AMBIENT)), float(rng.uniform(*DIFFUSE))


# ---------------------------------------------------------------- exposure over time


def exposure(seed: int) -> dict:
    """The seeded exposure curve's parameters: two slow terms (amplitude, period s, phase) and
    0-2 auto-exposure steps (size, time s, width s)."""
    rng = np.random.default_rng([seed, 12])
    drift = [[float(rng.uniform(0.0, EXPOSURE_DRIFT)), float(rng.uniform(3.0, 12.0)),
              float(rng.uniform(0.0, 2 * np.pi))] for _ in range(2)]
    steps = [[float(rng.uniform(-EXPOSURE_STEP, EXPOSURE_STEP)), float(rng.uniform(1.0, 9.0)),
              float(rng.uniform(0.1, 0.5))] for _ in range(int(rng.integers(0, 3)))]
    return {"drift": drift, "steps": steps}


def exposure_gain(params: dict, times: np.ndarray) -> np.ndarray:
    """Gains (N,) around 1 at ``times`` (N,) seconds, from :func:`exposure`'s parameters; kept in
    [0.6, 1.4]."""
    t = np.asarray(times, dtype=np.float64)
    g = np.ones_like(t)
    for amp, period, phase in params["drift"]:
        g += amp * np.sin(2 * np.pi * t / period + phase)
    for size, at, width in params["steps"]:
        g += size / (1.0 + np.exp(-(t - at) / width))
    return np.clip(g, 0.6, 1.4)
