"""The procedural indoor scene behind the synthetic RGB-D generator (:mod:`pipeline.synth.synth`).

World frame: metres, z up, floor at z = 0. The default room (:func:`build_scene`) spans x in
[-2.5, 2.5], y in [-2, 2] and z in [0, 2.7]; a :class:`Room` gives other extents (the wide family,
:mod:`pipeline.synth.synth_wide`). Its six surfaces face inwards, furniture faces outwards. The
camera moves in the free middle of the room, so furniture stands along the walls, in the corners
and (low) in the centre.

Every surface point's colour is a procedural function of the 3D point, the object it belongs to and
the surface normal (:func:`surface_colour`): a soft checkerboard, stripes or a second noise layer,
mixed between two colours and modulated by smooth multi-octave value noise, so that colour has
gradients everywhere. The function is view-independent, so images rendered from different poses and
the vertex colours of the ground-truth mesh agree.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import map_coordinates

from pipeline.synth.synth_mesh import (
    box,
    box_faces,
    cylinder_mesh,
    merge,
    sphere_mesh,
    vertex_normals,
)

ROOM_HALF_X, ROOM_HALF_Y, ROOM_HEIGHT = 2.5, 2.0, 2.7
WALL_GAP = 0.02
"""Gap (m) between furniture and the wall behind it (no coincident faces)."""
NOISE_GRID = 32
_LIGHT = tuple(float(c) for c in np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0]))
_OCTAVES = ((1.0, 0.55), (2.07, 0.3), (4.31, 0.15))


@dataclass(frozen=True, eq=False)
class Texture:
    """A procedural surface texture. Colours are RGB in [0, 1]; directions are unit 3-vectors."""

    kind: str  # "checker", "stripes" or "noise"
    base: np.ndarray
    accent: np.ndarray
    dir_a: np.ndarray
    dir_b: np.ndarray
    period: float  # metres per pattern cycle
    noise_freq: float  # cycles per metre of the lowest noise octave
    noise_offset: np.ndarray  # (3,) shift into the noise lattice, decorrelates objects
    shade: float = 0.5  # amplitude of the brightness noise around 0.7 (small: near-uniform)


@dataclass(frozen=True, eq=False)
class SceneObject:
    """One textured triangle mesh: ``vertices`` (V, 3) float64 world metres, ``triangles`` (T, 3)
    int32, counter-clockwise seen from outside (room surfaces: from inside the room)."""

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    texture: Texture


@dataclass(frozen=True)
class Room:
    """The room's extent (m): x in [-half_x, half_x], y in [-half_y, half_y], z in [0, height]."""

    half_x: float = ROOM_HALF_X
    half_y: float = ROOM_HALF_Y
    height: float = ROOM_HEIGHT

    @property
    def walls(self) -> tuple:
        """Each wall (order -y, +x, +y, -x): (origin on the floor at the wall's middle, along-wall
        axis, inward normal, length)."""
        hx, hy = self.half_x, self.half_y
        return (
            ((0.0, -hy), (1.0, 0.0), (0.0, 1.0), 2 * hx),
            ((hx, 0.0), (0.0, 1.0), (-1.0, 0.0), 2 * hy),
            ((0.0, hy), (-1.0, 0.0), (0.0, -1.0), 2 * hx),
            ((-hx, 0.0), (0.0, -1.0), (1.0, 0.0), 2 * hy),
        )


@dataclass(frozen=True, eq=False)
class Scene:
    """The whole room. ``noise_grid`` is the (G, G, G) periodic value-noise lattice in [0, 1].
    Surfaces are lit by one directional light (unit ``light``, world frame) with a Lambert term:
    brightness ``ambient + diffuse * cos``. ``free`` (x0, x1, y0, y1) is the floor area that no
    wall piece stands on (None: not recorded), ``flat`` the indices of near-uniform objects and
    ``info`` what a scene family drew, for the metadata."""

    objects: tuple[SceneObject, ...]
    noise_grid: np.ndarray
    room: Room = Room()
    light: tuple[float, ...] = _LIGHT
    ambient: float = 0.85
    diffuse: float = 0.15
    free: tuple[float, float, float, float] | None = None
    flat: frozenset[int] = frozenset()
    info: dict = field(default_factory=dict)


# ---------------------------------------------------------------- placed primitives


def _cylinder(base_xy, z0: float, radius: float, height: float):
    """Upright closed cylinder standing at height ``z0`` on the point ``base_xy``."""
    split = max(1, int(round(height / 0.1)))
    verts, tris = cylinder_mesh(radius, height, 48, split)
    return verts + np.array([base_xy[0], base_xy[1], z0 + height / 2]), tris


def _sphere(centre, radius: float):
    verts, tris = sphere_mesh(radius, 24)
    return verts + np.asarray(centre, dtype=np.float64), tris


# ---------------------------------------------------------------- textures


def _unit_dirs(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Two pattern directions, far from every axis and from each other, so that the pattern shows
    (as a 2D checker or stripes) on every axis-aligned plane."""
    while True:
        a, b = (x / np.linalg.norm(x) for x in rng.normal(size=(2, 3)))
        if (
            np.all(np.abs(a) < 0.85)
            and np.all(np.abs(b) < 0.85)
            and np.all(np.abs(np.cross(a, b)) > 0.25)
        ):
            return a, b


def _colour(rng: np.random.Generator, sat=(0.3, 0.75), val=(0.45, 0.9)) -> np.ndarray:
    """A random RGB colour from a hue, saturation and value range."""
    h, s, v = rng.random(), rng.uniform(*sat), rng.uniform(*val)
    k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    return v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def _texture(
    rng: np.random.Generator, kind: str | None = None, base=None, accent=None, period=None
) -> Texture:
    """A random texture; any argument given fixes that aspect."""
    kind = kind or ("checker", "stripes", "noise")[rng.integers(3)]
    base = _colour(rng) if base is None else np.asarray(base, dtype=np.float64)
    accent = _colour(rng) if accent is None else np.asarray(accent, dtype=np.float64)
    a, b = _unit_dirs(rng)
    period = float(rng.uniform(0.12, 0.45)) if period is None else float(period)
    return Texture(
        kind,
        base,
        accent,
        a,
        b,
        period,
        float(rng.uniform(2.0, 4.5)),
        rng.uniform(0.0, NOISE_GRID, size=3),
    )


def fbm(grid: np.ndarray, pts: np.ndarray, freq: float, offset: np.ndarray) -> np.ndarray:
    """Smooth value noise of the (N, 3) points, three octaves, returned (N,) in [0, 1].
    Lattice values are interpolated with a smoothstep fade, so the noise is C1 everywhere."""
    total = np.zeros(len(pts))
    for k, (mult, weight) in enumerate(_OCTAVES):
        c = pts * (freq * mult) + offset + 7.31 * k
        fl = np.floor(c)
        fr = c - fl
        coords = (fl + fr * fr * (3.0 - 2.0 * fr)).T
        total += weight * map_coordinates(grid, coords, order=1, mode="grid-wrap", prefilter=False)
    return np.clip(0.5 + 2.0 * (total - 0.5), 0.0, 1.0)


def surface_colour(scene: Scene, obj: int, pts: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """RGB in [0, 1], (N, 3), of the (N, 3) world points on object ``obj`` with unit normals
    (N, 3)."""
    tex = scene.objects[obj].texture
    if tex.kind == "noise":
        pat = fbm(scene.noise_grid, pts, 1.0 / tex.period, tex.noise_offset + 11.0)
    else:
        sa = np.sin(2.0 * np.pi / tex.period * np.einsum("nc,c->n", pts, tex.dir_a))
        if tex.kind == "checker":
            sa = sa * np.sin(2.0 * np.pi / tex.period * np.einsum("nc,c->n", pts, tex.dir_b))
        pat = 0.5 + 0.5 * np.tanh(1.8 * sa)
    col = tex.base * (1.0 - pat[:, None]) + tex.accent * pat[:, None]
    bright = 0.7 + tex.shade * (fbm(scene.noise_grid, pts, tex.noise_freq, tex.noise_offset) - 0.5)
    cos = np.clip(np.einsum("nc,c->n", normals, np.asarray(scene.light)), -1.0, 1.0)
    light = scene.ambient + scene.diffuse * cos
    return np.clip(col * (bright * light)[:, None], 0.0, 1.0)


# ---------------------------------------------------------------- layout


@dataclass(frozen=True)
class Spot:
    """Where a wall piece stands: the wall (an index into :attr:`Room.walls`), the along-wall span
    (metres from the wall's middle) it may use, and a factor on its depth and height. ``span``
    None: anywhere at least 0.75 m from the corners (the default layout's rule); otherwise the
    piece's length is first scaled too, then capped to the span."""

    wall: int
    span: tuple[float, float] | None = None
    scale: float = 1.0


PIECE_DEPTH = {"sofa": 0.85, "shelf": 0.35, "table": 0.8, "cabinet": 0.45}
"""How far (m) each wall piece reaches into the room at scale 1, beyond the wall gap."""


def _wall_box(room: Room, wall: int, a0, a1, d0, d1, z0, z1) -> tuple[np.ndarray, np.ndarray]:
    """World box of the wall-local block: along-wall [a0, a1], distance from the wall [d0, d1]
    (plus the gap), height [z0, z1]. Returns (lo, hi)."""
    corners = [_wall_point(room, wall, a, d) for a in (a0, a1) for d in (d0, d1)]
    lo2, hi2 = np.min(corners, axis=0), np.max(corners, axis=0)
    return np.array([lo2[0], lo2[1], z0]), np.array([hi2[0], hi2[1], z1])


def _wall_point(room: Room, wall: int, a: float, d: float) -> np.ndarray:
    o, t, n, _ = room.walls[wall]
    return np.asarray(o) + a * np.asarray(t) + (d + WALL_GAP) * np.asarray(n)


def _place(rng, room: Room, spot: Spot, length: float) -> tuple[float, float]:
    """The piece's (length, centre along the wall) for its drawn ``length``."""
    if spot.span is None:
        half = room.walls[spot.wall][3] / 2
        return length, rng.uniform(-1, 1) * max(0.0, half - 0.75 - length / 2)
    lo, hi = spot.span
    length = min(length * spot.scale, hi - lo)
    return length, lo + length / 2 + rng.uniform(0.0, max(0.0, hi - lo - length))


def room_surfaces(rng: np.random.Generator, room: Room) -> list[SceneObject]:
    """Floor (planks), four walls (wallpaper) and ceiling, each its own object, facing inwards."""
    lo, hi = (-room.half_x, -room.half_y, 0.0), (room.half_x, room.half_y, room.height)
    names = ("wall_-x", "wall_+x", "wall_-y", "wall_+y", "floor", "ceiling")
    out = []
    for name, (v, t) in zip(names, box_faces(lo, hi, inward=True), strict=True):
        if name == "floor":
            wood = _colour(rng, (0.4, 0.6), (0.45, 0.65))
            tex = _texture(rng, "stripes", wood, wood * 0.6, 0.18)  # planks
        elif name == "ceiling":
            tex = _texture(rng, "noise", _colour(rng, (0.05, 0.2), (0.75, 0.9)), None, 0.5)
        else:
            kind = ("checker", "stripes")[rng.integers(2)]
            tex = _texture(
                rng, kind, _colour(rng, (0.15, 0.45), (0.6, 0.9)), None, rng.uniform(0.25, 0.5)
            )
        out.append(SceneObject(name, v, t, tex))
    return out


def _obj(rng, name, mesh, **tex) -> SceneObject:
    return SceneObject(name, mesh[0], mesh[1], _texture(rng, **tex))


def _sofa(rng, room: Room, spot: Spot):
    w, s = spot.wall, spot.scale
    length, a = _place(rng, room, spot, rng.uniform(1.8, 2.2))
    h, d = length / 2, PIECE_DEPTH["sofa"] * s
    parts = [
        box(*_wall_box(room, w, a - h, a + h, 0.0, d, 0.0, 0.42 * s)),
        box(*_wall_box(room, w, a - h, a + h, 0.0, 0.22 * s, 0.42 * s, 0.85 * s)),
        box(*_wall_box(room, w, a - h, a - h + 0.18, 0.22 * s, d, 0.42 * s, 0.62 * s)),
        box(*_wall_box(room, w, a + h - 0.18, a + h, 0.22 * s, d, 0.42 * s, 0.62 * s)),
    ]
    cushion = _sphere((*_wall_point(room, w, a + 0.3 * h, 0.4 * s), 0.58 * s), 0.14 * s)
    painting = box(*_wall_box(room, w, a - 0.5, a + 0.5, -WALL_GAP, 0.0, 1.3, 1.95))
    return [
        _obj(rng, "sofa", merge(parts)),
        _obj(rng, "cushion", cushion),
        _obj(rng, "painting", painting, kind="checker"),
    ]


def _shelf(rng, room: Room, spot: Spot):
    w, s = spot.wall, spot.scale
    width, height = rng.uniform(0.9, 1.3), rng.uniform(1.6, 2.0)
    width, a = _place(rng, room, spot, width)
    height, depth = min(height * s, room.height - 0.3), PIECE_DEPTH["shelf"] * s
    a0, a1 = a - width / 2, a + width / 2
    levels = np.linspace(0.0, height - 0.03, 5)
    parts = [
        box(*_wall_box(room, w, a0, a0 + 0.03, 0.0, depth, 0.0, height)),
        box(*_wall_box(room, w, a1 - 0.03, a1, 0.0, depth, 0.0, height)),
        box(*_wall_box(room, w, a0, a1, 0.0, 0.02, 0.0, height)),
    ]
    parts += [
        box(*_wall_box(room, w, a0 + 0.03, a1 - 0.03, 0.02, depth, z, z + 0.03)) for z in levels
    ]
    out = [_obj(rng, "shelf", merge(parts))]
    for level, z in enumerate(levels[:-1]):
        x = a0 + 0.05 + rng.uniform(0.0, 0.1)
        while x < a1 - 0.2:
            bw, bh, bd = rng.uniform(0.04, 0.12), rng.uniform(0.15, 0.3), rng.uniform(0.18, 0.28)
            bh, bd = bh * s, bd * s
            book = box(*_wall_box(room, w, x, x + bw, 0.03, 0.03 + bd, z + 0.03, z + 0.03 + bh))
            out.append(_obj(rng, f"book_{level}", book, kind="stripes"))
            x += bw + rng.uniform(0.0, 0.15)
    return out


def _table(rng, room: Room, spot: Spot):
    w, s = spot.wall, spot.scale
    length, a = _place(rng, room, spot, rng.uniform(1.2, 1.6))
    depth = PIECE_DEPTH["table"] * s
    a0, a1 = a - length / 2, a + length / 2
    parts = [box(*_wall_box(room, w, a0, a1, 0.0, depth, 0.72, 0.76), skip_bottom=False)]
    for la in (a0 + 0.05, a1 - 0.1):
        for ld in (0.05, depth - 0.1):
            parts.append(box(*_wall_box(room, w, la, la + 0.05, ld, ld + 0.05, 0.0, 0.72)))
    vase_xy = _wall_point(room, w, a + rng.uniform(-0.3, 0.3) * length, 0.3 * s)
    ball_xy = _wall_point(room, w, a - 0.3 * length, 0.45 * s)
    return [
        _obj(rng, "table", merge(parts)),
        _obj(rng, "vase", _cylinder(vase_xy, 0.76, 0.07, 0.25)),
        _obj(rng, "table_ball", _sphere((*ball_xy, 0.76 + 0.1), 0.1)),
    ]


def _cabinet(rng, room: Room, spot: Spot):
    w, s = spot.wall, spot.scale
    length, height = rng.uniform(0.9, 1.2), rng.uniform(0.8, 1.0)
    length, a = _place(rng, room, spot, length)
    height, depth = height * s, PIECE_DEPTH["cabinet"] * s
    body = box(*_wall_box(room, w, a - length / 2, a + length / 2, 0.0, depth, 0.0, height))
    painting = box(
        *_wall_box(room, w, a - 0.35, a + 0.35, -WALL_GAP, 0.0, height + 0.4, height + 1.0)
    )
    jar_xy = _wall_point(room, w, a + 0.25 * length, 0.2 * s)
    globe_xy = _wall_point(room, w, a - 0.25 * length, 0.2 * s)
    return [
        _obj(rng, "cabinet", body),
        _obj(rng, "painting", painting, kind="stripes"),
        _obj(rng, "jar", _cylinder(jar_xy, height, 0.09, 0.3)),
        _obj(rng, "globe", _sphere((*globe_xy, height + 0.12), 0.12)),
    ]


WALL_PIECES = {"sofa": _sofa, "shelf": _shelf, "table": _table, "cabinet": _cabinet}
"""The pieces that stand against a wall: ``make(rng, room, spot)`` -> objects."""


def _lamp(rng, c):
    return [
        _obj(rng, "lamp_base", _cylinder(c, 0.0, 0.18, 0.04)),
        _obj(rng, "lamp_pole", _cylinder(c, 0.04, 0.02, 1.45)),
        _obj(rng, "lamp_shade", _cylinder(c, 1.45, 0.2, 0.3), kind="stripes"),
    ]


def _plant(rng, c):
    return [
        _obj(rng, "pot", _cylinder(c, 0.0, 0.16, 0.4)),
        _obj(rng, "plant", _sphere(c + np.array([0.0, 0.0, 0.7]), 0.3), kind="noise"),
    ]


def _bin(rng, c):
    return [_obj(rng, "bin", _cylinder(c, 0.0, 0.15, 0.38), kind="stripes")]


def _crates(rng, c):
    return [
        _obj(rng, "crate", box(c + np.array([-0.25, -0.2, 0.0]), c + np.array([0.25, 0.2, 0.45]))),
        _obj(
            rng,
            "crate",
            box(c + np.array([-0.18, -0.15, 0.45]), c + np.array([0.18, 0.15, 0.75])),
        ),
    ]


CORNER_ITEMS = ("lamp", "plant", "bin", "crates")


def corner_items(rng, room: Room, keep=(True,) * 4) -> list[SceneObject]:
    """A floor lamp, a plant, a bin and stacked boxes (those ``keep`` marks, in the order of
    :data:`CORNER_ITEMS`) in the four corners, in a seeded order."""
    corners = [
        np.array([sx * (room.half_x - 0.35), sy * (room.half_y - 0.35), 0.0])
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    c = [corners[i] for i in rng.permutation(4)]
    out = []
    for make, corner, on in zip((_lamp, _plant, _bin, _crates), c, keep, strict=True):
        if on:
            out += make(rng, corner)
    return out


def centre_items(rng, room: Room, coffee_table: bool = True, area=None) -> list[SceneObject]:
    """A low coffee table near the middle (the camera passes above it) and a ball on the floor.
    ``area`` (x0, x1, y0, y1): the floor clear of wall pieces, whose middle they stand around
    (None: the room's middle, spread as in the default room)."""
    fx, fy = room.half_x / ROOM_HALF_X, room.half_y / ROOM_HALF_Y
    cx, cy = rng.uniform(-0.2, 0.2), rng.uniform(-0.15, 0.15)
    if area is not None:  # the ball at most 0.75 / 0.7 of the way to the area's edges
        x0, x1, y0, y1 = area
        fx, fy = (x1 - x0) / 2 / 1.6, (y1 - y0) / 2
        cx, cy = cx + (x0 + x1) / 2, cy + (y0 + y1) / 2
    lo, hi = np.array([cx - 0.45, cy - 0.28]), np.array([cx + 0.45, cy + 0.28])
    parts = [box((lo[0], lo[1], 0.38), (hi[0], hi[1], 0.42), skip_bottom=False)]
    for x in (lo[0] + 0.03, hi[0] - 0.07):
        for y in (lo[1] + 0.03, hi[1] - 0.07):
            parts.append(box((x, y, 0.0), (x + 0.04, y + 0.04, 0.38)))
    ball_xy = (
        rng.choice([-1, 1]) * rng.uniform(0.9, 1.2) * fx,
        rng.choice([-1, 1]) * rng.uniform(0.55, 0.7) * fy,
    )
    if area is not None:
        ball_xy = (ball_xy[0] + (x0 + x1) / 2, ball_xy[1] + (y0 + y1) / 2)
    table = [_obj(rng, "coffee_table", merge(parts))] if coffee_table else []
    return table + [
        _obj(rng, "ball", _sphere((*ball_xy, 0.15), 0.15), kind="checker", period=0.15)
    ]


def build_scene(seed: int) -> Scene:
    """The seeded room of the default family: surfaces, a sofa, a shelf with books, a table, a
    cabinet (each against a seeded wall), corner items and a coffee table. Same seed, same scene,
    bit for bit."""
    rng = np.random.default_rng([seed, 0])
    grid = rng.random((NOISE_GRID,) * 3)
    room = Room()
    objects = room_surfaces(rng, room)
    for item, wall in zip(WALL_PIECES.values(), rng.permutation(4), strict=True):
        objects += item(rng, room, Spot(int(wall)))
    objects += corner_items(rng, room) + centre_items(rng, room)
    return Scene(tuple(objects), grid)


def scene_mesh(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The whole scene as one mesh in world coordinates: vertices (V, 3), triangles (T, 3) int32,
    unit vertex normals (V, 3) and vertex colours (V, 3) in [0, 1] computed by
    :func:`surface_colour` (the same function the renderer uses)."""
    normals = [vertex_normals(o.vertices, o.triangles) for o in scene.objects]
    colours = [
        surface_colour(scene, k, o.vertices, n)
        for k, (o, n) in enumerate(zip(scene.objects, normals, strict=True))
    ]
    verts, tris = merge([(o.vertices, o.triangles) for o in scene.objects])
    return verts, tris, np.concatenate(normals), np.concatenate(colours)


def write_ply(
    path, vertices: np.ndarray, triangles: np.ndarray, normals: np.ndarray, colours: np.ndarray
) -> None:
    """Binary little-endian PLY: double x y z nx ny nz, uchar red green blue (colours in [0, 1]
    rounded), int vertex_indices. Readable by open3d, trimesh and meshlab."""
    vert = np.empty(len(vertices), dtype=[("p", "<f8", 3), ("n", "<f8", 3), ("c", "u1", 3)])
    vert["p"], vert["n"] = vertices, normals
    vert["c"] = np.round(np.clip(colours, 0.0, 1.0) * 255.0).astype(np.uint8)
    face = np.empty(len(triangles), dtype=[("k", "u1"), ("i", "<i4", 3)])
    face["k"], face["i"] = 3, triangles
    head = ["ply", "format binary_little_endian 1.0", f"element vertex {len(vertices)}"]
    head += [f"property double {a}" for a in ("x", "y", "z", "nx", "ny", "nz")]
    head += [f"property uchar {c}" for c in ("red", "green", "blue")]
    head += [
        f"element face {len(triangles)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    with open(path, "wb") as f:
        f.write(("\n".join(head) + "\n").encode("ascii"))
        f.write(vert.tobytes())
        f.write(face.tobytes())
