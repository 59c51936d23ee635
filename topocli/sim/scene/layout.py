"""Procedural indoor scenes for the pybullet simulator (Felicioni et al., "Vision-based Topological
Localization for MAVs" §III-C1): the layout, walls, doors and pictures of one scene.

Layout: a rectangular footprint cut into a grid of rooms with random column widths and row
depths, optionally with a corridor row spanning the building; doors (with open door leaves) on a
random spanning tree of room adjacencies plus some loops; one ceiling height per scene.
Furniture comes from :mod:`topocli.sim.scene.furniture`; pictures (and, optionally, the
thesis's ID markers) hang on walls.
"""

from __future__ import annotations

import math

import numpy as np

from topocli.sim.maze import spanning_tree_with_loops
from topocli.sim.scene.furniture import furnish
from topocli.sim.scene.spec import WALL_T, Part, Quad, SceneSpec
from topocli.sim.scene.styles import SceneStyle, draw_style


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
        furnish(rng, spec, style, k)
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
