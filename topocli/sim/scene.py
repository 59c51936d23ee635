"""Procedural indoor scenes for the pybullet simulator (Felicioni et al., "Vision-based Topological
Localization for MAVs" §III-C1).

A scene is generated as plain data first (:class:`SceneSpec`: rooms, doors, furniture parts,
pictures, markers, textures, light), from which both the occupancy voxels and the pybullet bodies
are made, so the two always agree.

Layout: a rectangular footprint cut into a grid of rooms with random column widths and row
depths, optionally with a corridor row spanning the building; doors (with open door leaves) on a
random spanning tree of room adjacencies plus some loops; one ceiling height per scene.
Furniture is built from primitives — tables, chairs, shelves, cabinets, plants, lamps — and small
objects from ``pybullet_data`` stand on tables. Pictures (and, optionally, the thesis's ID markers)
hang on walls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from topocli.data.occupancy import Occupancy
from topocli.sim.maze import spanning_tree_with_loops

# Semantic classes; 0 = nothing (beyond the far plane).
CLASSES = {
    "none": 0,
    "wall": 1,
    "floor": 2,
    "ceiling": 3,
    "door": 4,
    "table": 5,
    "chair": 6,
    "shelf": 7,
    "cabinet": 8,
    "plant": 9,
    "lamp": 10,
    "picture": 11,
    "other": 12,
}
WALL_T = 0.12  # wall thickness, metres
SMALL_OBJECTS = [
    "tray/tray.urdf",
    "duck_vhacd.urdf",
    "teddy_vhacd.urdf",
    "sphere_small.urdf",
    "cube_small.urdf",
]


@dataclass(frozen=True)
class SceneStyle:
    """Layout, appearance, furniture and light parameters of a family of scenes."""

    name: str
    footprint_m: tuple[float, float] = (8.0, 14.0)  # side range of the building
    room_min_m: float = 2.8
    corridor_prob: float = 0.5
    corridor_width_m: tuple[float, float] = (1.8, 2.4)
    ceiling_m: tuple[float, float] = (2.5, 3.1)
    loop_fraction: float = 0.3
    wall_families: tuple[str, ...] = ("plain", "stripes", "brick", "wallpaper", "photo-brick")
    floor_families: tuple[str, ...] = ("wood", "tiles", "photo-gravel")
    ceiling_families: tuple[str, ...] = ("plain",)
    picture_families: tuple[str, ...] = ("marble", "stripes", "checker", "dots", "photo-picture")
    accent_wall_prob: float = (
        0.35  # each wall side of a room: its own texture instead of the room's
    )
    texture_m: tuple[float, float] = (0.7, 1.6)  # metres of surface one texture repeat covers
    hue: tuple[float, float] = (0.0, 1.0)
    saturation: tuple[float, float] = (0.15, 0.55)
    value: tuple[float, float] = (0.55, 0.95)
    furniture: tuple[str, ...] = (
        "table",
        "chair",
        "shelf",
        "cabinet",
        "plant",
        "lamp",
        "sofa",
        "crates",
    )
    furniture_per_room: tuple[int, int] = (2, 5)
    picture_prob: float = 0.5
    light_colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.6
    diffuse: float = 0.5
    scale: float = 1.0  # footprint multiplier (the test-shift scene is larger)
    randomised: bool = False  # every scene draws its own style from these pools (draw_style)


# Footprints are sized so that the skeleton graphs (GRAPH_PARAMS of topocli.sim.indoor) have
# about the 70 ± 10 micro nodes per scene of the MAV paper, §IV-A (measured in
# docs/benchmark.md); the test-ph style P is one small scene (the paper's Test-Ph: 48).
STYLES = {
    "A": SceneStyle(name="A", footprint_m=(10.0, 12.5)),
    "B": SceneStyle(
        name="B",
        footprint_m=(8.5, 10.5),
        room_min_m=3.2,
        corridor_prob=0.7,
        corridor_width_m=(1.8, 2.2),
        ceiling_m=(2.7, 3.4),
        wall_families=("checker", "tiles", "marble", "photo-gravel"),
        floor_families=("marble", "checker", "photo-brick"),
        ceiling_families=("plain", "tiles"),
        picture_families=("marble", "checker", "photo-picture"),
        hue=(0.4, 0.9),
        saturation=(0.1, 0.45),
        furniture=("table", "shelf", "cabinet", "plant", "sofa", "crates"),
        furniture_per_room=(1, 4),
        picture_prob=0.7,
    ),
    "C": SceneStyle(
        name="C",
        footprint_m=(14.0, 18.0),
        corridor_prob=1.0,
        ceiling_m=(2.6, 3.0),
        wall_families=("diagonal", "dots", "noise"),
        floor_families=("noise", "dots"),
        ceiling_families=("noise",),
        hue=(0.0, 0.15),
        saturation=(0.3, 0.8),
        value=(0.35, 0.8),
        furniture=("table", "chair", "cabinet", "lamp", "plant"),
        picture_prob=0.4,
        light_colour=(1.0, 0.72, 0.5),
        ambient=0.35,
        diffuse=0.35,
        scale=1.0,
    ),
    # Test-Ph-like: one small office with the most different appearance — every surface a real
    # photograph (grass as carpet), cold light from a low angle, more pictures.
    "P": SceneStyle(
        name="P",
        footprint_m=(7.5, 9.0),
        room_min_m=3.0,
        corridor_prob=0.5,
        corridor_width_m=(1.6, 1.9),
        ceiling_m=(2.6, 2.9),
        wall_families=("photo-brick", "photo-gravel"),
        floor_families=("photo-grass", "photo-gravel"),
        ceiling_families=("photo-gravel",),
        picture_families=("photo-picture",),
        accent_wall_prob=0.6,
        hue=(0.5, 0.7),
        saturation=(0.05, 0.35),
        value=(0.45, 0.9),
        furniture=("table", "chair", "cabinet", "sofa", "crates", "lamp"),
        furniture_per_room=(2, 4),
        picture_prob=0.9,
        light_colour=(0.75, 0.85, 1.0),
        ambient=0.45,
        diffuse=0.55,
    ),
}

STYLES["R"] = SceneStyle(
    # Domain-randomised training style (the MAV paper's "scenes with randomized
    # characteristics", §IV-A): every scene draws its own appearance and light (draw_style) from
    # pools that keep out the families that only style B (Test), C (Test-Shift) and P
    # (Test-Ph) use, so the test sets stay unseen in texture.
    name="R",
    footprint_m=(10.0, 12.5),
    wall_families=("plain", "stripes", "brick", "wallpaper", "photo-brick", "wood"),
    floor_families=("wood", "tiles", "photo-gravel", "plain", "stripes"),
    randomised=True,
)


def draw_style(style: SceneStyle, rng: np.random.Generator) -> SceneStyle:
    """``style`` itself, or for a randomised style one scene's draw from its pools: a subset of
    the wall, floor and furniture families, colour ranges, texture scale, furniture density,
    room size, corridor and picture odds, and the light's colour and strength."""
    if not style.randomised:
        return style
    from dataclasses import replace as _replace

    def subset(pool: tuple[str, ...], least: int) -> tuple[str, ...]:
        k = int(rng.integers(min(least, len(pool)), len(pool) + 1))
        return tuple(str(f) for f in rng.choice(pool, size=k, replace=False))

    def span(lo: float, hi: float, least: float, most: float) -> tuple[float, float]:
        w = float(rng.uniform(least, most))
        a = float(rng.uniform(lo, max(lo, hi - w)))
        return (a, min(hi, a + w))

    tint = rng.uniform(0.7, 1.0, 3)
    lo_furn = int(rng.integers(1, 4))
    lo_tex = float(rng.uniform(0.5, 1.0))
    lo_ceil = float(rng.uniform(2.4, 2.9))
    return _replace(
        style,
        randomised=False,
        room_min_m=float(rng.uniform(2.6, 3.2)),
        corridor_prob=float(rng.uniform(0.2, 0.8)),
        ceiling_m=(lo_ceil, lo_ceil + float(rng.uniform(0.3, 0.6))),
        wall_families=subset(style.wall_families, 2),
        floor_families=subset(style.floor_families, 1),
        furniture=subset(style.furniture, 3),
        furniture_per_room=(lo_furn, lo_furn + int(rng.integers(2, 5))),
        accent_wall_prob=float(rng.uniform(0.1, 0.6)),
        picture_prob=float(rng.uniform(0.2, 0.9)),
        texture_m=(lo_tex, lo_tex + float(rng.uniform(0.4, 1.0))),
        hue=span(0.0, 1.0, 0.2, 1.0),
        saturation=span(0.05, 0.8, 0.2, 0.5),
        value=span(0.4, 1.0, 0.25, 0.45),
        light_colour=tuple(float(c) for c in tint / tint.max()),
        ambient=float(rng.uniform(0.35, 0.7)),
        diffuse=float(rng.uniform(0.3, 0.6)),
    )


# Condition changes: the map's views are rendered in the scene as generated, flights of a
# condition set in the scene changed as below (condition_variant).
CONDITIONS = ("night", "season")


@dataclass
class Part:
    """A primitive: ``shape`` box (half extents), cylinder (radius, half height) or sphere."""

    shape: str
    centre: tuple[float, float, float]
    size: tuple[float, ...]
    rgb: tuple[float, float, float]
    cls: str
    yaw: float = 0.0


@dataclass
class Quad:
    """A textured rectangle (a wall face, a floor, a picture) with world-scaled UVs."""

    corners: np.ndarray  # (4, 3) counter-clockwise seen from the front
    texture: int  # index into SceneSpec.textures
    cls: str
    uv_scale: tuple[float, float] = (1.0, 1.0)  # metres per texture repeat (u, v)


@dataclass
class SceneSpec:
    style: str
    rooms: list[tuple[float, float, float, float]]  # x0, y0, x1, y1 (inner faces of walls)
    doors: list[dict]
    ceiling: float
    size: tuple[float, float]
    quads: list[Quad] = field(default_factory=list)
    parts: list[Part] = field(default_factory=list)
    small_objects: list[dict] = field(default_factory=list)
    textures: list[np.ndarray] = field(default_factory=list)
    markers: list[dict] = field(default_factory=list)
    light_direction: tuple[float, float, float] = (0.4, 0.3, 1.0)
    light_colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.6
    diffuse: float = 0.5
    texture_m: list[float] = field(default_factory=list)  # metres per repeat, per texture

    def uv(self, tex: int) -> tuple[float, float]:
        """Metres of surface one repeat of texture ``tex`` covers (u, v)."""
        m = self.texture_m[tex] if tex < len(self.texture_m) else 1.0
        return (m, m)


def _facing(wall: np.ndarray) -> tuple[int, int]:
    """The horizontal direction a wall quad faces, rounded to an axis: which side of a room."""
    n = np.cross(wall[1] - wall[0], wall[3] - wall[0])
    return (int(np.sign(round(n[0], 6))), int(np.sign(round(n[1], 6))))


def _splits(
    rng: np.random.Generator, length: float, min_part: float, max_parts: int
) -> list[float]:
    most = max(1, min(max_parts, int(length // min_part)))
    n = int(rng.integers(min(most, max(1, math.ceil(length / (2.0 * min_part)))), most + 1))
    w = rng.uniform(0.7, 1.3, n)
    cuts = np.concatenate([[0.0], np.cumsum(w / w.sum() * length)])
    return cuts.tolist()


def generate_scene(
    rng: np.random.Generator, style: SceneStyle, markers: bool = False, marker_base: int = 0
) -> SceneSpec:
    """Draw a complete scene description from ``style`` (a randomised style first draws this
    scene's own style, :func:`draw_style`)."""
    style = draw_style(style, rng)
    from topocli.sim.textures import tile

    W = float(rng.uniform(*style.footprint_m)) * style.scale
    D = float(rng.uniform(*style.footprint_m)) * style.scale
    xs = _splits(rng, W, style.room_min_m, 4)
    rows: list[tuple[float, float]] = []
    corridor_row = -1
    if rng.random() < style.corridor_prob and 2 * style.room_min_m + style.corridor_width_m[0] < D:
        cw = float(
            rng.uniform(
                style.corridor_width_m[0], min(style.corridor_width_m[1], D - 2 * style.room_min_m)
            )
        )
        y_c = float(rng.uniform(style.room_min_m, D - style.room_min_m - cw))
        below = _splits(rng, y_c, style.room_min_m, 2)
        above = [y_c + cw + v for v in _splits(rng, D - y_c - cw, style.room_min_m, 2)]
        rows = (
            list(zip(below[:-1], below[1:], strict=True))
            + [(y_c, y_c + cw)]
            + list(zip(above[:-1], above[1:], strict=True))
        )
        corridor_row = len(below) - 1
    else:
        ys = _splits(rng, D, style.room_min_m, 3)
        rows = list(zip(ys[:-1], ys[1:], strict=True))
    rooms: list[tuple[float, float, float, float]] = []
    for r, (y0, y1) in enumerate(rows):
        if r == corridor_row:
            rooms.append((0.0, y0, W, y1))
        else:
            rooms.extend((x0, y0, x1, y1) for x0, x1 in zip(xs[:-1], xs[1:], strict=True))
    h = float(rng.uniform(*style.ceiling_m))
    spec = SceneSpec(
        style=style.name,
        rooms=[],
        doors=[],
        ceiling=h,
        size=(W, D),
        light_colour=style.light_colour,
        ambient=style.ambient,
        diffuse=style.diffuse,
    )
    az, el = rng.uniform(0, 2 * math.pi), rng.uniform(0.6, 1.3)
    spec.light_direction = (math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el))
    # Doors: shared wall segments between rooms, on a spanning tree plus loops.
    cand, shared = [], {}
    for a in range(len(rooms)):
        for b in range(a + 1, len(rooms)):
            seg = _shared_wall(rooms[a], rooms[b])
            if seg is not None and seg[2] - seg[1] >= 1.4:
                cand.append((a, b))
                shared[(a, b)] = seg
    for a, b in spanning_tree_with_loops(range(len(rooms)), cand, rng, style.loop_fraction):
        axis, lo, hi, at = shared[(a, b)]
        width = float(rng.uniform(0.9, 1.2))
        centre = float(rng.uniform(lo + 0.2 + width / 2, hi - 0.2 - width / 2))
        spec.doors.append(
            {
                "rooms": [a, b],
                "axis": axis,
                "at": at,
                "centre": centre,
                "width": width,
                "height": float(min(h - 0.2, rng.uniform(2.0, 2.2))),
            }
        )
    # Rooms shrink by half a wall on every side: their inner faces.
    spec.rooms = [
        (x0 + WALL_T / 2, y0 + WALL_T / 2, x1 - WALL_T / 2, y1 - WALL_T / 2)
        for x0, y0, x1, y1 in rooms
    ]

    def texture(families, sat=None, val=None) -> int:
        spec.texture_m.append(float(rng.uniform(*style.texture_m)))
        spec.textures.append(
            tile(
                str(rng.choice(families)),
                rng,
                style.hue,
                sat or style.saturation,
                val or style.value,
            )
        )
        return len(spec.textures) - 1

    for k, (x0, y0, x1, y1) in enumerate(spec.rooms):
        wall_tex, floor_tex, ceil_tex = (
            texture(style.wall_families),
            texture(style.floor_families),
            texture(style.ceiling_families, (0.0, 0.15), (0.8, 0.95)),
        )
        spec.quads.append(
            Quad(
                np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float),
                floor_tex,
                "floor",
                spec.uv(floor_tex),
            )
        )
        spec.quads.append(
            Quad(
                np.array([[x0, y0, h], [x0, y1, h], [x1, y1, h], [x1, y0, h]], float),
                ceil_tex,
                "ceiling",
                spec.uv(ceil_tex),
            )
        )
        side_tex: dict[tuple[int, int], int] = {}
        for wall in _room_walls(k, spec.rooms[k], spec.doors, h):
            side = _facing(wall)
            if side not in side_tex:
                side_tex[side] = (
                    texture(style.wall_families)
                    if rng.random() < style.accent_wall_prob
                    else wall_tex
                )
            spec.quads.append(Quad(wall, side_tex[side], "wall", spec.uv(side_tex[side])))
        _furnish(rng, spec, style, k)
        if rng.random() < style.picture_prob:
            _hang(rng, spec, k, "picture", texture(style.picture_families, (0.4, 0.9), (0.3, 0.9)))
    for d in spec.doors:
        spec.parts.append(_door_leaf(d))
        a = d["rooms"][0]
        floor_tex = next(
            q.texture for q in spec.quads if q.cls == "floor" and _in_room(q, spec.rooms[a])
        )
        wall_tex = next(
            q.texture for q in spec.quads if q.cls == "wall" and _in_room(q, spec.rooms[a])
        )
        for quad, cls in _doorway_quads(d):
            tex = floor_tex if cls == "floor" else wall_tex
            spec.quads.append(Quad(quad, tex, cls, spec.uv(tex)))
    if markers:
        from topocli.markers import marker_image

        for k in range(len(spec.rooms)):
            mid = (marker_base + k) % 512
            # A wall quad's texture reads mirrored from inside the room (u runs to the viewer's
            # left, see _hang): store the marker mirrored so that the camera sees it as printed.
            spec.textures.append(np.ascontiguousarray(marker_image(mid)[:, ::-1]))
            spec.texture_m.append(1.0)
            pose = _hang(
                rng, spec, k, "picture", len(spec.textures) - 1, size=(0.4, 0.4), marker=True
            )
            spec.markers.append({"id": mid, "room": k, **pose})
    return spec


FURNITURE_CLASSES = ("table", "chair", "shelf", "cabinet", "plant", "lamp", "other")


def condition_variant(
    spec: SceneSpec, style: SceneStyle, rng: np.random.Generator, condition: str
) -> SceneSpec:
    """The same scene under another condition (the flights of a condition set; the map keeps
    ``spec``): ``night`` — dim, blue-grey light from a low angle, everything else equal;
    ``season`` — every texture repainted (hue turned, saturation and brightness changed) and the
    furniture of every room moved (furnished anew), layout, doors and pictures kept."""
    from dataclasses import replace as _replace

    if condition == "night":
        az = rng.uniform(0, 2 * math.pi)
        el = rng.uniform(0.25, 0.45)
        return _replace(
            spec,
            light_colour=(0.55, 0.62, 0.8),
            ambient=0.2,
            diffuse=0.3,
            light_direction=(
                math.cos(az) * math.cos(el),
                math.sin(az) * math.cos(el),
                math.sin(el),
            ),
        )
    if condition == "season":
        import cv2

        shift = float(rng.uniform(0.08, 0.18)) * float(rng.choice([-1.0, 1.0]))
        sat, val = float(rng.uniform(0.6, 1.4)), float(rng.uniform(0.8, 1.1))
        textures = []
        for t in spec.textures:
            hsv = cv2.cvtColor(t, cv2.COLOR_RGB2HSV_FULL).astype(np.float64)
            hsv[..., 0] = (hsv[..., 0] + 256.0 * shift) % 256.0
            hsv[..., 1] = np.clip(hsv[..., 1] * sat, 0, 255)
            hsv[..., 2] = np.clip(hsv[..., 2] * val, 0, 255)
            textures.append(cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB_FULL))
        out = _replace(
            spec,
            textures=textures,
            parts=[p for p in spec.parts if p.cls not in FURNITURE_CLASSES],
            small_objects=[],
        )
        for k in range(len(spec.rooms)):
            _furnish(rng, out, style, k)
        return out
    raise ValueError(f"unknown condition {condition!r} (known: {', '.join(CONDITIONS)})")


def _shared_wall(a, b):
    """(axis, lo, hi, at) of the wall two room cells share: axis 'x' = the wall at x = at."""
    ax0, ay0, ax1, ay1 = a
    bx0, by0, bx1, by1 = b
    for at_a, at_b, axis in ((ax1, bx0, "x"), (bx1, ax0, "x"), (ay1, by0, "y"), (by1, ay0, "y")):
        if abs(at_a - at_b) < 1e-6:
            lo, hi = (
                (max(ay0, by0), min(ay1, by1)) if axis == "x" else (max(ax0, bx0), min(ax1, bx1))
            )
            return (axis, lo, hi, at_a)
    return None


def _room_walls(k: int, room, doors: list[dict], h: float) -> list[np.ndarray]:
    """Wall quads of one room (facing inwards), split around its doors (with lintels)."""
    x0, y0, x1, y1 = room
    sides = [  # (fixed axis, fixed value, along-lo, along-hi, inward normal sign)
        ("y", y0, x0, x1),
        ("x", x1, y0, y1),
        ("y", y1, x1, x0),
        ("x", x0, y1, y0),
    ]
    quads = []
    for axis, at, a0, a1 in sides:
        gaps = []
        for d in doors:
            if k in d["rooms"] and d["axis"] == axis and abs(d["at"] - at) <= WALL_T:
                gaps.append(
                    (d["centre"] - d["width"] / 2, d["centre"] + d["width"] / 2, d["height"])
                )
        lo, hi = min(a0, a1), max(a0, a1)
        cuts = [(lo, hi, 0.0)]
        for g0, g1, gh in sorted(gaps):
            last = cuts.pop()
            cuts += [(last[0], g0, 0.0), (g0, g1, gh), (g1, last[1], 0.0)]
        for s0, s1, z_from in cuts:
            if s1 - s0 < 1e-3:
                continue
            if a0 > a1:  # keep the winding facing into the room
                s0, s1 = s1, s0
            if axis == "y":
                c = [[s0, at, z_from], [s1, at, z_from], [s1, at, h], [s0, at, h]]
            else:
                c = [[at, s0, z_from], [at, s1, z_from], [at, s1, h], [at, s0, h]]
            quads.append(np.array(c, float))
    return quads


def _in_room(q: Quad, room) -> bool:
    x0, y0, x1, y1 = room
    c = q.corners.mean(axis=0)
    return x0 - 1e-6 <= c[0] <= x1 + 1e-6 and y0 - 1e-6 <= c[1] <= y1 + 1e-6


def _doorway_quads(d: dict) -> list[tuple[np.ndarray, str]]:
    """Floor, lintel underside and the two jambs of a door opening through the wall."""
    t, w, h = WALL_T / 2, d["width"] / 2, d["height"]
    c, at = d["centre"], d["at"]

    def pt(along: float, across: float, z: float) -> list[float]:
        return [at + across, along, z] if d["axis"] == "x" else [along, at + across, z]

    floor = np.array([pt(c - w, -t, 0), pt(c + w, -t, 0), pt(c + w, t, 0), pt(c - w, t, 0)], float)
    lintel = np.array([pt(c - w, -t, h), pt(c - w, t, h), pt(c + w, t, h), pt(c + w, -t, h)], float)
    jambs = [
        np.array([pt(s, -t, 0), pt(s, t, 0), pt(s, t, h), pt(s, -t, h)], float)
        for s in (c - w, c + w)
    ]
    return [(floor, "floor"), (lintel, "wall")] + [(j, "wall") for j in jambs]


def _door_leaf(d: dict) -> Part:
    """An open door leaf standing perpendicular to the wall beside the opening."""
    t = 0.04
    half_w = d["width"] / 2
    if d["axis"] == "x":
        centre = (d["at"] + half_w + WALL_T / 2, d["centre"] + half_w + t, d["height"] / 2)
        size = (half_w, t / 2, d["height"] / 2)
    else:
        centre = (d["centre"] + half_w + t, d["at"] + half_w + WALL_T / 2, d["height"] / 2)
        size = (t / 2, half_w, d["height"] / 2)
    return Part("box", centre, size, (0.45, 0.3, 0.2), "door")


def _door_zones(spec: SceneSpec, k: int) -> list[tuple[float, float, float, float]]:
    zones = []
    for d in spec.doors:
        if k not in d["rooms"]:
            continue
        c, w = d["centre"], d["width"] / 2 + 0.4
        zones.append(
            (d["at"] - 1.3, c - w, d["at"] + 1.3, c + w + 1.2)
            if d["axis"] == "x"
            else (c - w, d["at"] - 1.3, c + w + 1.2, d["at"] + 1.3)
        )
    return zones


def _overlaps(r, others) -> bool:
    return any(r[0] < o[2] and o[0] < r[2] and r[1] < o[3] and o[1] < r[3] for o in others)


def _furnish(rng: np.random.Generator, spec: SceneSpec, style: SceneStyle, k: int) -> None:
    x0, y0, x1, y1 = spec.rooms[k]
    taken = _door_zones(spec, k)
    n = int(rng.integers(style.furniture_per_room[0], style.furniture_per_room[1] + 1))
    for _ in range(n):
        kind = str(rng.choice(style.furniture))
        for _try in range(20):
            item = _make_item(rng, kind, (x0, y0, x1, y1), spec.ceiling)
            if item is None:
                break
            fp, parts, extra = item
            if fp[0] < x0 or fp[1] < y0 or fp[2] > x1 or fp[3] > y1 or _overlaps(fp, taken):
                continue
            taken.append((fp[0] - 0.3, fp[1] - 0.3, fp[2] + 0.3, fp[3] + 0.3))
            spec.parts.extend(parts)
            spec.small_objects.extend(extra)
            break


def _make_item(rng, kind, room, ceiling):
    """(footprint x0, y0, x1, y1; parts; small objects) of one furniture item."""
    x0, y0, x1, y1 = room
    colour = tuple(float(c) for c in rng.uniform(0.2, 0.8, 3))
    wood = (
        float(rng.uniform(0.45, 0.65)),
        float(rng.uniform(0.3, 0.45)),
        float(rng.uniform(0.15, 0.3)),
    )
    against_wall = kind in ("shelf", "cabinet")
    if kind == "table":
        w, d, hgt = rng.uniform(0.8, 1.6), rng.uniform(0.6, 1.0), rng.uniform(0.7, 0.78)
        if x1 - x0 < w + 1 or y1 - y0 < d + 1:
            return None
        cx, cy = (
            rng.uniform(x0 + w / 2 + 0.5, x1 - w / 2 - 0.5),
            rng.uniform(y0 + d / 2 + 0.5, y1 - d / 2 - 0.5),
        )
        parts = [Part("box", (cx, cy, hgt - 0.02), (w / 2, d / 2, 0.02), wood, "table")]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(
                    Part(
                        "box",
                        (cx + sx * (w / 2 - 0.05), cy + sy * (d / 2 - 0.05), (hgt - 0.04) / 2),
                        (0.025, 0.025, (hgt - 0.04) / 2),
                        wood,
                        "table",
                    )
                )
        extra = []
        if rng.random() < 0.7:
            extra.append(
                {
                    "urdf": str(rng.choice(SMALL_OBJECTS)),
                    "position": (
                        float(cx + rng.uniform(-w / 4, w / 4)),
                        float(cy),
                        float(hgt + 0.02),
                    ),
                    "yaw": float(rng.uniform(0, 2 * math.pi)),
                }
            )
        return (cx - w / 2, cy - d / 2, cx + w / 2, cy + d / 2), parts, extra
    if kind == "chair":
        s = 0.22
        cx, cy = rng.uniform(x0 + 0.4, x1 - 0.4), rng.uniform(y0 + 0.4, y1 - 0.4)
        parts = [
            Part("box", (cx, cy, 0.45), (s, s, 0.025), colour, "chair"),
            Part("box", (cx, cy + s - 0.02, 0.72), (s, 0.02, 0.25), colour, "chair"),
        ]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(
                    Part(
                        "box",
                        (cx + sx * (s - 0.03), cy + sy * (s - 0.03), 0.21),
                        (0.02, 0.02, 0.21),
                        colour,
                        "chair",
                    )
                )
        return (cx - s, cy - s, cx + s, cy + s), parts, []
    if kind == "plant":
        cx, cy = rng.choice([x0 + 0.35, x1 - 0.35]), rng.choice([y0 + 0.35, y1 - 0.35])
        r, hgt = rng.uniform(0.15, 0.22), rng.uniform(0.8, 1.5)
        green = (
            float(rng.uniform(0.1, 0.3)),
            float(rng.uniform(0.45, 0.7)),
            float(rng.uniform(0.1, 0.3)),
        )
        parts = [
            Part("cylinder", (cx, cy, 0.2), (r, 0.2), (0.55, 0.3, 0.2), "plant"),
            Part("sphere", (cx, cy, 0.4 + hgt / 3), (hgt / 3,), green, "plant"),
        ]
        return (cx - hgt / 3, cy - hgt / 3, cx + hgt / 3, cy + hgt / 3), parts, []
    if kind == "lamp":
        cx, cy = rng.choice([x0 + 0.3, x1 - 0.3]), rng.choice([y0 + 0.3, y1 - 0.3])
        hgt = min(ceiling - 0.4, rng.uniform(1.4, 1.8))
        parts = [
            Part("cylinder", (cx, cy, 0.02), (0.15, 0.02), (0.2, 0.2, 0.2), "lamp"),
            Part("cylinder", (cx, cy, hgt / 2), (0.015, hgt / 2), (0.3, 0.3, 0.3), "lamp"),
            Part("cylinder", (cx, cy, hgt + 0.1), (0.18, 0.12), (0.95, 0.92, 0.8), "lamp"),
        ]
        return (cx - 0.2, cy - 0.2, cx + 0.2, cy + 0.2), parts, []
    if kind == "sofa":  # seat, back and two arms, free-standing, facing +y or -y
        w, d = rng.uniform(1.4, 2.1), rng.uniform(0.75, 0.95)
        if x1 - x0 < w + 1 or y1 - y0 < d + 1:
            return None
        cx, cy = (
            rng.uniform(x0 + w / 2 + 0.4, x1 - w / 2 - 0.4),
            rng.uniform(y0 + d / 2 + 0.4, y1 - d / 2 - 0.4),
        )
        back = float(rng.choice([-1.0, 1.0]))
        parts = [
            Part("box", (cx, cy, 0.22), (w / 2, d / 2, 0.2), colour, "chair"),
            Part("box", (cx, cy + back * (d / 2 - 0.1), 0.6), (w / 2, 0.1, 0.22), colour, "chair"),
        ]
        for sx in (-1, 1):
            parts.append(
                Part(
                    "box", (cx + sx * (w / 2 - 0.09), cy, 0.5), (0.09, d / 2, 0.12), colour, "chair"
                )
            )
        return (cx - w / 2, cy - d / 2, cx + w / 2, cy + d / 2), parts, []
    if kind == "crates":  # a stack of one to three boxes in a corner
        cx = rng.choice([x0 + 0.45, x1 - 0.45])
        cy = rng.choice([y0 + 0.45, y1 - 0.45])
        parts, z = [], 0.0
        for _ in range(int(rng.integers(1, 4))):
            hx, hy, hz = rng.uniform(0.2, 0.35), rng.uniform(0.2, 0.35), rng.uniform(0.15, 0.3)
            tint = tuple(float(c) for c in np.clip(np.array(wood) * rng.uniform(0.8, 1.3), 0, 1))
            parts.append(
                Part(
                    "box",
                    (cx, cy, z + hz),
                    (hx, hy, hz),
                    tint,
                    "other",
                    float(rng.uniform(-0.3, 0.3)),
                )
            )
            z += 2 * hz
        return (cx - 0.45, cy - 0.45, cx + 0.45, cy + 0.45), parts, []
    if against_wall:
        w, d = rng.uniform(0.8, 1.6), rng.uniform(0.35, 0.55)
        hgt = min(
            ceiling - 0.3, rng.uniform(1.6, 2.1) if kind == "shelf" else rng.uniform(0.8, 1.2)
        )
        side = int(rng.integers(4))
        if side in (0, 2):  # against a wall of constant y
            cx = rng.uniform(x0 + w / 2, x1 - w / 2) if x1 - x0 > w else None
            cy = y0 + d / 2 if side == 0 else y1 - d / 2
            hx, hy = w / 2, d / 2
        else:
            cy = rng.uniform(y0 + w / 2, y1 - w / 2) if y1 - y0 > w else None
            cx = x0 + d / 2 if side == 3 else x1 - d / 2
            hx, hy = d / 2, w / 2
        if cx is None or cy is None:
            return None
        if kind == "cabinet":
            parts = [Part("box", (cx, cy, hgt / 2), (hx, hy, hgt / 2), colour, "cabinet")]
        else:  # an open shelf: sides, back, boards
            parts = []
            thin = 0.02
            along_x = side in (0, 2)
            back_off = (-1 if side in (0, 3) else 1) * ((hy if along_x else hx) - thin)
            if along_x:
                parts.append(
                    Part("box", (cx, cy + back_off, hgt / 2), (hx, thin, hgt / 2), wood, "shelf")
                )
                for s in (-1, 1):
                    parts.append(
                        Part(
                            "box",
                            (cx + s * (hx - thin), cy, hgt / 2),
                            (thin, hy, hgt / 2),
                            wood,
                            "shelf",
                        )
                    )
            else:
                parts.append(
                    Part("box", (cx + back_off, cy, hgt / 2), (thin, hy, hgt / 2), wood, "shelf")
                )
                for s in (-1, 1):
                    parts.append(
                        Part(
                            "box",
                            (cx, cy + s * (hy - thin), hgt / 2),
                            (hx, thin, hgt / 2),
                            wood,
                            "shelf",
                        )
                    )
            for z in np.linspace(0.05, hgt - thin, 5):
                parts.append(Part("box", (cx, cy, float(z)), (hx, hy, thin), wood, "shelf"))
        return (cx - hx, cy - hy, cx + hx, cy + hy), parts, []
    return None


def _clear_of_doors(rng, spec: SceneSpec, k: int, side: int, w: float) -> tuple[int, float]:
    """A wall of room k and a position along it where a ``w``-wide flat object spans no
    doorway (10 cm clear), starting from ``side``."""
    x0, y0, x1, y1 = spec.rooms[k]
    for attempt in range(200):
        if attempt:
            side = int(rng.integers(4))
        axis, at, lo, hi = (
            ("y", y0, x0, x1),
            ("x", x1, y0, y1),
            ("y", y1, x0, x1),
            ("x", x0, y0, y1),
        )[side]
        c = float(rng.uniform(lo + w / 2 + 0.1, hi - w / 2 - 0.1))
        if not any(
            k in d["rooms"]
            and d["axis"] == axis
            and abs(d["at"] - at) <= WALL_T
            and abs(d["centre"] - c) < (d["width"] + w) / 2 + 0.1
            for d in spec.doors
        ):
            return side, c
    return side, c  # a room whose walls are all doorways: as it comes


def _hang(
    rng, spec: SceneSpec, k: int, cls: str, tex: int, size=None, marker: bool = False
) -> dict:
    """A flat picture (or marker) on a random wall of room k, 2 cm in front of it."""
    x0, y0, x1, y1 = spec.rooms[k]
    w, hgt = size or (float(rng.uniform(0.5, 1.2)), float(rng.uniform(0.4, 0.8)))
    zc = float(rng.uniform(1.2, min(spec.ceiling - 0.3 - hgt / 2, 1.8)))
    side = int(rng.integers(4))
    off = 0.02
    if marker:  # a marker over a doorway would read mirrored from the next room: not there
        side, c = _clear_of_doors(rng, spec, k, side, w)
    elif side in (0, 2):
        c = float(rng.uniform(x0 + w / 2 + 0.1, x1 - w / 2 - 0.1))
    else:
        c = float(rng.uniform(y0 + w / 2 + 0.1, y1 - w / 2 - 0.1))
    if side in (0, 2):
        y = y0 + off if side == 0 else y1 - off
        a, b = (c - w / 2, c + w / 2) if side == 0 else (c + w / 2, c - w / 2)
        corners = [
            [a, y, zc - hgt / 2],
            [b, y, zc - hgt / 2],
            [b, y, zc + hgt / 2],
            [a, y, zc + hgt / 2],
        ]
        pose = {"position": [c, y, zc], "normal_yaw": math.pi / 2 if side == 0 else -math.pi / 2}
    else:
        x = x1 - off if side == 1 else x0 + off
        a, b = (c - w / 2, c + w / 2) if side == 1 else (c + w / 2, c - w / 2)
        corners = [
            [x, a, zc - hgt / 2],
            [x, b, zc - hgt / 2],
            [x, b, zc + hgt / 2],
            [x, a, zc + hgt / 2],
        ]
        pose = {"position": [x, c, zc], "normal_yaw": math.pi if side == 1 else 0.0}
    spec.quads.append(Quad(np.array(corners, float), tex, cls, (w, hgt)))
    pose["size_m"] = [w, hgt]
    return pose


def scene_occupancy(
    spec: SceneSpec, voxel_size: float = 0.1, conservative: bool = True
) -> Occupancy:
    """Voxels (z, y, x) of the scene: solid outside the rooms, walls, slabs and furniture parts.

    With ``conservative`` (the default, used for planning and graphs) a voxel is occupied when its
    cube touches a furniture part, so thin legs, boards and door leaves are never lost; otherwise
    when its centre lies inside one. Small pybullet_data objects are rasterised by their bounding
    boxes (they stand on tables).
    """
    grow = voxel_size / 2 if conservative else 0.0
    W, D = spec.size
    pad = 2 * voxel_size
    origin = np.array([-pad, -pad, -voxel_size])
    nx_, ny, nz = (
        int(math.ceil((W + 2 * pad) / voxel_size)),
        int(math.ceil((D + 2 * pad) / voxel_size)),
        int(math.ceil((spec.ceiling + 2 * voxel_size) / voxel_size)),
    )
    occ = np.ones((nz, ny, nx_), dtype=bool)
    zc = origin[2] + (np.arange(nz) + 0.5) * voxel_size
    yc = origin[1] + (np.arange(ny) + 0.5) * voxel_size
    xc = origin[0] + (np.arange(nx_) + 0.5) * voxel_size

    def box_mask(lo, hi):
        return (
            ((zc >= lo[2]) & (zc < hi[2]))[:, None, None]
            & ((yc >= lo[1]) & (yc < hi[1]))[None, :, None]
            & ((xc >= lo[0]) & (xc < hi[0]))[None, None, :]
        )

    for x0, y0, x1, y1 in spec.rooms:
        occ &= ~box_mask((x0, y0, 0.0), (x1, y1, spec.ceiling))
    for d in spec.doors:
        c, w = d["centre"], d["width"] / 2
        if d["axis"] == "x":
            occ &= ~box_mask((d["at"] - WALL_T, c - w, 0.0), (d["at"] + WALL_T, c + w, d["height"]))
        else:
            occ &= ~box_mask((c - w, d["at"] - WALL_T, 0.0), (c + w, d["at"] + WALL_T, d["height"]))
    for part in spec.parts:
        occ |= _part_mask(part, xc, yc, zc, grow)
    for obj in spec.small_objects:
        lo, hi = np.array(obj["aabb"][0]), np.array(obj["aabb"][1])
        occ |= box_mask(lo - grow, hi + grow)
    return Occupancy(occ, voxel_size, origin)


def _part_mask(part: Part, xc, yc, zc, g: float) -> np.ndarray:
    """Voxels whose centre lies within ``g`` metres (per axis) of the part."""
    cx, cy, cz = part.centre
    if part.shape == "box":
        hx, hy, hz = part.size
        return (
            (np.abs(zc - cz) <= hz + g)[:, None, None]
            & (np.abs(yc - cy) <= hy + g)[None, :, None]
            & (np.abs(xc - cx) <= hx + g)[None, None, :]
        )
    if part.shape == "cylinder":
        r, hz = part.size
        disc = ((yc - cy)[:, None] ** 2 + (xc - cx)[None, :] ** 2) <= (r + g * math.sqrt(2)) ** 2
        return (np.abs(zc - cz) <= hz + g)[:, None, None] & disc[None]
    (r,) = part.size
    return (
        (zc - cz)[:, None, None] ** 2
        + (yc - cy)[None, :, None] ** 2
        + (xc - cx)[None, None, :] ** 2
    ) <= (r + g * math.sqrt(3)) ** 2
