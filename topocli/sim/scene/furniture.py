"""Furniture of the procedural scenes, as a table of builders (one per kind: tables, chairs,
plants, lamps, sofas, crates, shelves and cabinets), each made of primitives; small objects
from ``pybullet_data`` stand on tables."""

from __future__ import annotations

import math

import numpy as np

from topocli.sim.scene.spec import Part, SceneSpec
from topocli.sim.scene.styles import SceneStyle

SMALL_OBJECTS = [
    "tray/tray.urdf",
    "duck_vhacd.urdf",
    "teddy_vhacd.urdf",
    "sphere_small.urdf",
    "cube_small.urdf",
]


FURNITURE_CLASSES = ("table", "chair", "shelf", "cabinet", "plant", "lamp", "other")


def door_zones(spec: SceneSpec, k: int) -> list[tuple[float, float, float, float]]:
    """Floor rectangles of room ``k`` kept free in front of and beside its doors."""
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


def overlaps(r, others) -> bool:
    """Whether rectangle ``r`` (x0, y0, x1, y1) overlaps any of ``others``."""
    return any(r[0] < o[2] and o[0] < r[2] and r[1] < o[3] and o[1] < r[3] for o in others)


def furnish(rng: np.random.Generator, spec: SceneSpec, style: SceneStyle, k: int) -> None:
    """Place room ``k``'s furniture: kinds drawn from the style, each tried at up to 20
    positions clear of the doors and of the items already placed."""
    x0, y0, x1, y1 = spec.rooms[k]
    taken = door_zones(spec, k)
    n = int(rng.integers(style.furniture_per_room[0], style.furniture_per_room[1] + 1))
    for _ in range(n):
        kind = str(rng.choice(style.furniture))
        for _try in range(20):
            item = make_item(rng, kind, (x0, y0, x1, y1), spec.ceiling)
            if item is None:
                break
            fp, parts, extra = item
            if fp[0] < x0 or fp[1] < y0 or fp[2] > x1 or fp[3] > y1 or overlaps(fp, taken):
                continue
            taken.append((fp[0] - 0.3, fp[1] - 0.3, fp[2] + 0.3, fp[3] + 0.3))
            spec.parts.extend(parts)
            spec.small_objects.extend(extra)
            break


def _table(rng, kind, room, ceiling, colour, wood):
    """A table on four legs, free-standing, sometimes with a small object on it."""
    x0, y0, x1, y1 = room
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


def _chair(rng, kind, room, ceiling, colour, wood):
    """A chair: seat, back and four legs."""
    x0, y0, x1, y1 = room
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


def _plant(rng, kind, room, ceiling, colour, wood):
    """A potted plant in a corner: a pot and a sphere of leaves."""
    x0, y0, x1, y1 = room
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


def _lamp(rng, kind, room, ceiling, colour, wood):
    """A floor lamp in a corner: base, pole and shade."""
    x0, y0, x1, y1 = room
    cx, cy = rng.choice([x0 + 0.3, x1 - 0.3]), rng.choice([y0 + 0.3, y1 - 0.3])
    hgt = min(ceiling - 0.4, rng.uniform(1.4, 1.8))
    parts = [
        Part("cylinder", (cx, cy, 0.02), (0.15, 0.02), (0.2, 0.2, 0.2), "lamp"),
        Part("cylinder", (cx, cy, hgt / 2), (0.015, hgt / 2), (0.3, 0.3, 0.3), "lamp"),
        Part("cylinder", (cx, cy, hgt + 0.1), (0.18, 0.12), (0.95, 0.92, 0.8), "lamp"),
    ]
    return (cx - 0.2, cy - 0.2, cx + 0.2, cy + 0.2), parts, []


def _sofa(rng, kind, room, ceiling, colour, wood):
    """A sofa: seat, back and two arms, free-standing, facing +y or -y."""
    x0, y0, x1, y1 = room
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
            Part("box", (cx + sx * (w / 2 - 0.09), cy, 0.5), (0.09, d / 2, 0.12), colour, "chair")
        )
    return (cx - w / 2, cy - d / 2, cx + w / 2, cy + d / 2), parts, []


def _crates(rng, kind, room, ceiling, colour, wood):
    """A stack of one to three boxes in a corner."""
    x0, y0, x1, y1 = room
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


def _against_wall(rng, kind, room, ceiling, colour, wood):
    """A shelf (sides, back, five boards) or a closed cabinet against a wall."""
    x0, y0, x1, y1 = room
    w, d = rng.uniform(0.8, 1.6), rng.uniform(0.35, 0.55)
    hgt = min(ceiling - 0.3, rng.uniform(1.6, 2.1) if kind == "shelf" else rng.uniform(0.8, 1.2))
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


# The furniture kinds a style may list, each built by one function from the room, the
# ceiling height and the item's two colours (drawn first, whatever the kind).
BUILDERS = {
    "table": _table,
    "chair": _chair,
    "plant": _plant,
    "lamp": _lamp,
    "sofa": _sofa,
    "crates": _crates,
    "shelf": _against_wall,
    "cabinet": _against_wall,
}


def make_item(rng, kind, room, ceiling):
    """(footprint x0, y0, x1, y1; parts; small objects) of one furniture item, or None where
    it does not fit the room (or the kind is unknown)."""
    colour = tuple(float(c) for c in rng.uniform(0.2, 0.8, 3))
    wood = (
        float(rng.uniform(0.45, 0.65)),
        float(rng.uniform(0.3, 0.45)),
        float(rng.uniform(0.15, 0.3)),
    )
    build = BUILDERS.get(kind)
    return None if build is None else build(rng, kind, room, ceiling, colour, wood)
