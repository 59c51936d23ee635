"""The aerial cross-view world (``topocli simulate --world aerial``): procedurally generated town
and country land — a road grid, town blocks of buildings of several heights, parks with trees,
crop fields, water, parking lots with cars — rendered with pybullet's TinyRenderer.

The topological map is a grid of square reference **tiles** seen straight from above (the "satellite
map" of the CSMG paper, "A Scene Graph Encoding and Matching Network for UAV Visual Localization":
one macro node per tile, 4-neighbour edges, one micro node per tile or one per heading). The
top-down views come from a camera 4 km up with a field of view that just covers the tile —
TinyRenderer does not render orthographic projections, and at that distance a 30 m building's
parallax is under a pixel. Drone **queries** are oblique views (pitch 30–60° below the horizon,
altitudes 40–90 m, any heading) along spiral flights around a point (University-1652's drone views)
and straight passes (ALTO's), each labelled with the tile under the camera's view centre (the
optical axis meets the ground there); a view centre outside the map is unlabelled.

Sets: ``train`` (flights over the training worlds), ``tr-t`` (new flights over them), ``test``
(flights over unseen worlds), ``test-shift`` (the same unseen worlds flown in autumn under a
low, warm sun, against a map of summer at noon — the seasonal and lighting change between
reference and query of every real cross-view benchmark).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from topocli.core.images import write_rgb
from topocli.core.storage import write_json_atomic
from topocli.data.native import DatasetWriter, frame_row
from topocli.graph.io import save_graph
from topocli.graph.model import Edge, MacroNode, MicroNode, TopoGraph
from topocli.graph.views import heading_bin
from topocli.sim.pool import map_tasks, register_results
from topocli.sim.scene import Part, Quad, SceneSpec

SATELLITE_ALTITUDE_M = 4000.0  # the near-orthographic reference camera
DRONE_FOV_DEG = 60.0


@dataclass(frozen=True)
class AerialPreset:
    image_size: int = 128
    train_worlds: int = 3
    test_worlds: int = 1
    world_m: float = 400.0  # side of a square world
    tile_m: float = 50.0  # side of a reference tile (a macro node)
    gsd_m: float = 0.3125  # ground texture metres per pixel (160 px a 50 m tile)
    headings: int = 1  # micro nodes per tile: the tile seen with north up, or rotated in steps
    train_frames: int = 360  # per training world
    eval_frames: int = 120  # per world and set (tr-t, test, test-shift)
    altitude_m: tuple[float, float] = (40.0, 90.0)
    pitch_deg: tuple[float, float] = (30.0, 60.0)


AERIAL_PRESETS = {
    "demo": AerialPreset(test_worlds=2),
    "default": AerialPreset(train_worlds=16, test_worlds=4, train_frames=600, eval_frames=300),
}

# Seasons and light: the map is always summer at noon; test-shift flies in autumn, low sun.
SEASONS = {
    "summer": {
        "grass": (88, 132, 62),
        "fields": ((118, 158, 64), (168, 166, 82), (98, 126, 52), (186, 168, 104), (140, 150, 70)),
        "trees": ((48, 104, 42), (66, 122, 50), (40, 88, 36)),
        "water": (44, 88, 132),
        "light": {"direction": (0.25, 0.15, 1.0), "colour": (1.0, 1.0, 1.0), "ambient": 0.6},
    },
    "autumn": {
        "grass": (146, 136, 74),
        "fields": ((156, 118, 72), (132, 98, 62), (186, 156, 92), (118, 90, 60), (170, 140, 80)),
        "trees": ((186, 108, 44), (164, 70, 40), (146, 128, 52)),
        "water": (58, 84, 104),
        "light": {"direction": (-0.7, 0.5, 0.45), "colour": (1.0, 0.84, 0.68), "ambient": 0.42},
    },
}
LAND_USES = ("town", "park", "field", "parking", "water")
LAND_ODDS = (0.48, 0.16, 0.18, 0.1, 0.08)
ROOF_TONES = ((120, 120, 118), (150, 72, 58), (70, 70, 76), (176, 170, 160), (92, 110, 84))
FACADE_TONES = ((196, 186, 170), (168, 152, 132), (210, 208, 200), (150, 120, 100), (120, 130, 140))


@dataclass
class TownLayout:
    """Geometry and land use of one world, independent of season (the paint changes)."""

    size_m: float
    roads: list[tuple[float, float, float, float]] = field(default_factory=list)  # rectangles
    blocks: list[dict] = field(default_factory=list)  # {"use", "rect", ...}
    buildings: list[dict] = field(default_factory=list)  # {"rect", "height", "roof", "facade"}
    trees: list[tuple[float, float, float, float, int]] = field(default_factory=list)
    cars: list[tuple[float, float, float, int]] = field(default_factory=list)  # x, y, yaw, tone
    river: list[tuple[float, float]] = field(default_factory=list)  # centreline
    river_width: float = 0.0
    seed: int = 0


def _cuts(rng: np.random.Generator, size: float, gap: tuple[float, float]) -> list[float]:
    out, x = [], float(rng.uniform(0.2, 0.7) * gap[0])
    while x < size - 0.3 * gap[0]:
        out.append(x)
        x += float(rng.uniform(*gap))
    return out


def _split_lots(rng, rect, min_side: float) -> list[tuple[float, float, float, float]]:
    """Recursive split of a block into building lots no narrower than ``min_side``."""
    x0, y0, x1, y1 = rect
    w, h = x1 - x0, y1 - y0
    if max(w, h) < 2 * min_side or rng.random() < 0.12:
        return [rect]
    if w >= h:
        c = float(rng.uniform(x0 + min_side, x1 - min_side))
        return _split_lots(rng, (x0, y0, c, y1), min_side) + _split_lots(
            rng, (c, y0, x1, y1), min_side
        )
    c = float(rng.uniform(y0 + min_side, y1 - min_side))
    return _split_lots(rng, (x0, y0, x1, c), min_side) + _split_lots(rng, (x0, c, x1, y1), min_side)


def generate_town(rng: np.random.Generator, size_m: float) -> TownLayout:
    """Roads every 45–85 m in both directions, each block a land use, its contents placed."""
    lay = TownLayout(size_m=size_m, seed=int(rng.integers(2**31)))
    xs, ys = _cuts(rng, size_m, (45.0, 85.0)), _cuts(rng, size_m, (45.0, 85.0))
    wx = [float(rng.uniform(7.0, 12.0)) for _ in xs]
    wy = [float(rng.uniform(7.0, 12.0)) for _ in ys]
    for x, w in zip(xs, wx, strict=True):
        lay.roads.append((x - w / 2, 0.0, x + w / 2, size_m))
    for y, w in zip(ys, wy, strict=True):
        lay.roads.append((0.0, y - w / 2, size_m, y + w / 2))
    ex = [0.0] + [x + w / 2 for x, w in zip(xs, wx, strict=True)]
    bx = [x - w / 2 for x, w in zip(xs, wx, strict=True)] + [size_m]
    ey = [0.0] + [y + w / 2 for y, w in zip(ys, wy, strict=True)]
    by = [y - w / 2 for y, w in zip(ys, wy, strict=True)] + [size_m]
    centre = np.array([size_m / 2, size_m / 2])
    if rng.random() < 0.5:  # a river across the world, roads bridge it
        a = float(rng.uniform(0, math.pi))
        d = np.array([math.cos(a), math.sin(a)])
        n = np.array([-d[1], d[0]])
        off = float(rng.uniform(-0.25, 0.25)) * size_m
        phase, amp = float(rng.uniform(0, 2 * math.pi)), float(rng.uniform(10, 30))
        ts = np.linspace(-0.75 * size_m, 0.75 * size_m, 60)
        pts = centre + off * n + ts[:, None] * d + (amp * np.sin(ts / 60.0 + phase))[:, None] * n
        lay.river = [tuple(map(float, p)) for p in pts]
        lay.river_width = float(rng.uniform(12, 24))
    for x0, x1 in zip(ex, bx, strict=True):
        for y0, y1 in zip(ey, by, strict=True):
            if x1 - x0 < 8 or y1 - y0 < 8:
                continue
            # downtown (tall, dense) near the centre, country at the edges
            r = np.linalg.norm(np.array([(x0 + x1) / 2, (y0 + y1) / 2]) - centre) / size_m
            odds = np.array(LAND_ODDS) * np.array([1.6 - 1.4 * r, 1, 0.4 + 2.5 * r, 1, 1])
            use = str(rng.choice(LAND_USES, p=odds / odds.sum()))
            block = {"use": use, "rect": (x0, y0, x1, y1)}
            inner = (x0 + 2.5, y0 + 2.5, x1 - 2.5, y1 - 2.5)  # sidewalks
            if use == "town":
                tall = max(0.0, 1.0 - 2.5 * r)
                for lot in _split_lots(rng, inner, float(rng.uniform(10, 18))):
                    lx0, ly0, lx1, ly1 = lot
                    s = float(rng.uniform(1.0, 3.0))
                    if lx1 - lx0 < 2 * s + 4 or ly1 - ly0 < 2 * s + 4:
                        continue
                    if rng.random() < 0.1:  # a courtyard tree instead of a building
                        lay.trees.append(_tree(rng, ((lx0 + lx1) / 2, (ly0 + ly1) / 2)))
                        continue
                    h = float(np.clip(rng.lognormal(math.log(6 + 22 * tall), 0.45), 3.5, 60.0))
                    lay.buildings.append(
                        {
                            "rect": (lx0 + s, ly0 + s, lx1 - s, ly1 - s),
                            "height": h,
                            "roof": int(rng.integers(len(ROOF_TONES))),
                            "facade": int(rng.integers(len(FACADE_TONES))),
                        }
                    )
            elif use == "park":
                area = (inner[2] - inner[0]) * (inner[3] - inner[1])
                for _ in range(int(area / float(rng.uniform(60, 160)))):
                    lay.trees.append(
                        _tree(
                            rng,
                            (rng.uniform(inner[0], inner[2]), rng.uniform(inner[1], inner[3])),
                        )
                    )
                block["path_angle"] = float(rng.uniform(0, math.pi))
            elif use == "field":
                block["angle"] = float(rng.uniform(0, math.pi))
                block["period_m"] = float(rng.uniform(2.0, 6.0))
                block["tone"] = int(rng.integers(len(SEASONS["summer"]["fields"])))
                block["tone2"] = int(rng.integers(len(SEASONS["summer"]["fields"])))
            elif use == "parking":
                block["rows_along_x"] = bool(rng.random() < 0.5)
                _park_cars(rng, lay, inner, block["rows_along_x"])
            lay.blocks.append(block)
        # street trees along some road sides
    for x0, y0, x1, y1 in lay.roads:
        if rng.random() < 0.35:
            horizontal = (x1 - x0) > (y1 - y0)
            step = float(rng.uniform(9, 15))
            for t in np.arange(step / 2, size_m, step):
                side = y1 + 1.5 if horizontal else x1 + 1.5
                xy = (t, side) if horizontal else (side, t)
                if not _on_road(lay, xy):
                    lay.trees.append(_tree(rng, xy, small=True))
    lay.buildings = [b for b in lay.buildings if not _in_river(lay, b["rect"])]
    lay.trees = [t for t in lay.trees if not _in_river(lay, (t[0], t[1], t[0], t[1]))]
    return lay


def _tree(rng, xy, small: bool = False) -> tuple[float, float, float, float, int]:
    r = float(rng.uniform(1.5, 2.6) if small else rng.uniform(2.0, 4.5))
    return (float(xy[0]), float(xy[1]), r, float(rng.uniform(1.5, 4.0)), int(rng.integers(3)))


def _park_cars(rng, lay: TownLayout, inner, along_x: bool) -> None:
    x0, y0, x1, y1 = inner
    a0, a1, b0, b1 = (x0, x1, y0, y1) if along_x else (y0, y1, x0, x1)
    for row in np.arange(b0 + 3.0, b1 - 2.5, 7.0):
        for slot in np.arange(a0 + 1.5, a1 - 1.5, 2.7):
            if rng.random() < 0.65:
                x, y = (slot, row) if along_x else (row, slot)
                yaw = math.pi / 2 if along_x else 0.0
                lay.cars.append((float(x), float(y), yaw, int(rng.integers(6))))


def _on_road(lay: TownLayout, xy) -> bool:
    return any(
        x0 - 0.5 <= xy[0] <= x1 + 0.5 and y0 - 0.5 <= xy[1] <= y1 + 0.5
        for x0, y0, x1, y1 in lay.roads
    )


def _river_distance(lay: TownLayout, pts: np.ndarray) -> np.ndarray:
    """Distance of points (N × 2) to the river's centreline (inf without a river)."""
    if not lay.river:
        return np.full(len(pts), np.inf)
    line = np.asarray(lay.river)
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(
        np.einsum("nsk,sk->ns", pts[:, None] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-9),
        0,
        1,
    )
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(pts[:, None] - closest, axis=2).min(axis=1)


def _in_river(lay: TownLayout, rect) -> bool:
    x0, y0, x1, y1 = rect
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [(x0 + x1) / 2, (y0 + y1) / 2]])
    return bool((_river_distance(lay, corners) < lay.river_width / 2 + 2.0).any())


# -- painting ---------------------------------------------------------------------------------
def _noise(rng: np.random.Generator, shape: tuple[int, int], cells: int) -> np.ndarray:
    """Smooth value noise in [-1, 1] of ``shape`` from a ``cells`` × ``cells`` lattice."""
    import cv2

    lat = rng.uniform(-1, 1, (cells + 1, cells + 1)).astype(np.float32)
    return cv2.resize(lat, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def paint_ground(lay: TownLayout, season: str, gsd_m: float) -> np.ndarray:
    """The ground's colour raster (the satellite map without buildings, trees and cars), row 0
    at y = 0; the same noise for every season (only the colours change)."""
    import cv2

    pal = SEASONS[season]
    n = int(round(lay.size_m / gsd_m))
    rng = np.random.default_rng(lay.seed)
    img = np.empty((n, n, 3), np.float32)
    img[:] = pal["grass"]

    def px(v: float) -> int:
        return int(round(v / gsd_m))

    def fill(rect, colour) -> None:
        x0, y0, x1, y1 = (px(v) for v in rect)
        img[max(y0, 0) : max(y1, 0), max(x0, 0) : max(x1, 0)] = colour

    for b in lay.blocks:
        x0, y0, x1, y1 = b["rect"]
        fill(b["rect"], (150, 148, 142))  # sidewalk
        inner = (x0 + 2.5, y0 + 2.5, x1 - 2.5, y1 - 2.5)
        use = b["use"]
        if use == "town":
            fill(inner, (128, 124, 116))
        elif use == "park":
            fill(inner, pal["grass"])
            c = np.array([(inner[0] + inner[2]) / 2, (inner[1] + inner[3]) / 2])
            d = np.array([math.cos(b["path_angle"]), math.sin(b["path_angle"])]) * 200
            sub = img[px(inner[1]) : px(inner[3]), px(inner[0]) : px(inner[2])]
            p0 = ((c - d - inner[:2]) / gsd_m).astype(int)
            p1 = ((c + d - inner[:2]) / gsd_m).astype(int)
            cv2.line(sub, tuple(map(int, p0)), tuple(map(int, p1)), (176, 160, 128), px(2.0))
        elif use == "field":
            ys, xs = np.mgrid[px(inner[1]) : px(inner[3]), px(inner[0]) : px(inner[2])] * gsd_m
            u = xs * math.cos(b["angle"]) + ys * math.sin(b["angle"])
            stripe = (np.sin(2 * math.pi * u / b["period_m"]) > 0)[..., None]
            a = np.array(pal["fields"][b["tone"]], np.float32)
            c2 = np.array(pal["fields"][b["tone2"]], np.float32) * 0.85 + a * 0.15
            img[px(inner[1]) : px(inner[3]), px(inner[0]) : px(inner[2])] = np.where(stripe, a, c2)
        elif use == "parking":
            fill(inner, (84, 84, 86))
            ix0, iy0, ix1, iy1 = inner
            along = b["rows_along_x"]
            a0, a1, b0, b1 = (ix0, ix1, iy0, iy1) if along else (iy0, iy1, ix0, ix1)
            for row in np.arange(b0 + 3.0, b1 - 2.5, 7.0):
                for slot in np.arange(a0 + 0.15, a1 - 1.5, 2.7):
                    r = (slot, row - 2.4, slot + 0.15, row + 2.4)
                    fill(r if along else (r[1], r[0], r[3], r[2]), (224, 224, 216))
        elif use == "water":
            fill(inner, pal["water"])
    if lay.river:
        pts = (np.asarray(lay.river) / gsd_m).astype(np.int32)
        cv2.polylines(img, [pts], False, (196, 184, 150), px(lay.river_width + 4))  # banks
        cv2.polylines(img, [pts], False, pal["water"], px(lay.river_width))
    for x0, y0, x1, y1 in lay.roads:
        fill((x0, y0, x1, y1), (62, 62, 66))
        horizontal = (x1 - x0) > (y1 - y0)
        mid = (y0 + y1) / 2 if horizontal else (x0 + x1) / 2
        for t in np.arange(0, lay.size_m, 6.0):  # centre dashes
            r = (
                (t, mid - 0.1, t + 3.0, mid + 0.1)
                if horizontal
                else (mid - 0.1, t, mid + 0.1, t + 3.0)
            )
            fill(r, (232, 228, 210))
    for x, y, yaw, _ in lay.cars:  # a darker shadow under each car
        w, h = (4.6, 2.0) if abs(math.cos(yaw)) > 0.5 else (2.0, 4.6)
        fill((x - w / 2, y - h / 2, x + w / 2, y + h / 2), (40, 40, 42))
    grain = _noise(rng, (n, n), max(4, n // 6)) * 10 + _noise(rng, (n, n), max(4, n // 40)) * 14
    img += grain[..., None] + rng.normal(0, 5, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def _window_texture(tone, season: str, rng: np.random.Generator, px: int = 64) -> np.ndarray:
    """A facade: one floor of 3 m and one window bay of 3 m per texture repeat."""
    img = np.empty((px, px, 3), np.float32)
    img[:] = tone
    glass = (70, 92, 118) if season == "summer" else (96, 96, 104)
    a, b = int(px * 0.22), int(px * 0.78)
    img[int(px * 0.3) : int(px * 0.8), a:b] = glass
    img += rng.normal(0, 4, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def _roof_texture(tone, rng: np.random.Generator, px: int = 64) -> np.ndarray:
    img = np.empty((px, px, 3), np.float32)
    img[:] = tone
    img += _noise(rng, (px, px), 6)[..., None] * 12 + rng.normal(0, 6, (px, px, 3))
    if rng.random() < 0.5:  # roof units
        s = int(rng.integers(px // 8, px // 4))
        o = int(rng.integers(0, px - s))
        img[o : o + s, o : o + s] = np.array(tone) * 0.7 + 60
    return np.clip(img, 0, 255).astype(np.uint8)


def scene_spec(lay: TownLayout, season: str, gsd_m: float, tile_m: float) -> SceneSpec:
    """The world as a :class:`SceneSpec` for :class:`topocli.sim.render.PybulletScene`: ground
    quads (one per tile, textured with the painted raster), buildings as textured facade and
    roof quads, trees and cars as primitives."""
    pal = SEASONS[season]
    light = pal["light"]
    spec = SceneSpec(
        style=f"aerial-{season}",
        rooms=[],
        doors=[],
        ceiling=0.0,
        size=(lay.size_m, lay.size_m),
        light_direction=tuple(light["direction"]),
        light_colour=tuple(light["colour"]),
        ambient=light["ambient"],
        diffuse=0.5,
    )
    ground = paint_ground(lay, season, gsd_m)
    n_tiles = int(round(lay.size_m / tile_m))
    tpx = int(round(tile_m / gsd_m))
    for j in range(n_tiles):
        for i in range(n_tiles):
            crop = ground[j * tpx : (j + 1) * tpx, i * tpx : (i + 1) * tpx]
            # TinyRenderer puts a texture's row 0 at the quad's far v edge (here: north, y0 +
            # tile_m); the raster's row 0 is y = 0, so the crop goes in upside down
            spec.textures.append(np.ascontiguousarray(crop[::-1]))
            spec.texture_m.append(tile_m)
            x0, y0 = i * tile_m, j * tile_m
            c = np.array(
                [
                    [x0, y0, 0],
                    [x0 + tile_m, y0, 0],
                    [x0 + tile_m, y0 + tile_m, 0],
                    [x0, y0 + tile_m, 0],
                ],
                float,
            )
            spec.quads.append(Quad(c, len(spec.textures) - 1, "floor", (tile_m, tile_m)))
    rng = np.random.default_rng(lay.seed + 1)
    roof_tex, facade_tex = [], []
    for tone in ROOF_TONES:
        spec.textures.append(_roof_texture(tone, rng))
        spec.texture_m.append(8.0)
        roof_tex.append(len(spec.textures) - 1)
    for tone in FACADE_TONES:
        spec.textures.append(_window_texture(tone, season, rng))
        spec.texture_m.append(3.0)
        facade_tex.append(len(spec.textures) - 1)
    for b in lay.buildings:
        x0, y0, x1, y1 = b["rect"]
        h = b["height"]
        spec.quads.append(
            Quad(
                np.array([[x0, y0, h], [x1, y0, h], [x1, y1, h], [x0, y1, h]], float),
                roof_tex[b["roof"]],
                "ceiling",
                (8.0, 8.0),
            )
        )
        corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
        for (ax, ay), (bx, by) in zip(corners, corners[1:] + corners[:1], strict=True):
            wall = np.array([[ax, ay, 0], [bx, by, 0], [bx, by, h], [ax, ay, h]], float)
            spec.quads.append(Quad(wall, facade_tex[b["facade"]], "wall", (3.0, 3.0)))
    for x, y, r, trunk, tone in lay.trees:
        spec.parts.append(
            Part("cylinder", (x, y, trunk / 2), (0.25, trunk / 2), (0.33, 0.24, 0.16), "plant")
        )
        rgb = tuple(c / 255 for c in pal["trees"][tone])
        spec.parts.append(Part("sphere", (x, y, trunk + r * 0.8), (r,), rgb, "plant"))
    car_rgb = (
        (0.8, 0.1, 0.1),
        (0.9, 0.9, 0.9),
        (0.1, 0.1, 0.12),
        (0.2, 0.3, 0.7),
        (0.6, 0.6, 0.6),
        (0.8, 0.7, 0.2),
    )
    for x, y, yaw, tone in lay.cars:
        half = (2.2, 0.9, 0.7) if abs(math.cos(yaw)) > 0.5 else (0.9, 2.2, 0.7)
        spec.parts.append(Part("box", (x, y, 0.7), half, car_rgb[tone], "other"))
    return spec


# -- cameras, flights, labels -----------------------------------------------------------------
def view_centre(pose: tuple[float, float, float, float, float]) -> tuple[float, float]:
    """Where the optical axis of a camera at (x, y, altitude, yaw, pitch) meets the ground."""
    x, y, z, yaw, pitch = pose
    d = z / math.tan(pitch)
    return x + d * math.cos(yaw), y + d * math.sin(yaw)


def tile_of(xy: tuple[float, float], size_m: float, tile_m: float) -> int:
    """The macro node (tile index, row-major from the origin) under ``xy``; -1 off the map."""
    n = int(round(size_m / tile_m))
    i, j = math.floor(xy[0] / tile_m), math.floor(xy[1] / tile_m)
    return j * n + i if 0 <= i < n and 0 <= j < n else -1


def spiral_flight(rng, p: AerialPreset, n: int) -> list[tuple[float, float, float, float, float]]:
    """A descending spiral around a point, the camera aimed at it (University-1652's flights)."""
    c = rng.uniform(0.15, 0.85, 2) * p.world_m
    turns = float(rng.uniform(1.0, 2.0))
    a0 = float(rng.uniform(0, 2 * math.pi))
    z0, z1 = p.altitude_m[1], p.altitude_m[0]
    out = []
    for k in range(n):
        t = k / max(n - 1, 1)
        z = z0 + (z1 - z0) * t
        pitch = math.radians(p.pitch_deg[0] + (p.pitch_deg[1] - p.pitch_deg[0]) * (1 - t))
        r = z / math.tan(pitch)
        a = a0 + 2 * math.pi * turns * t
        x, y = c[0] + r * math.cos(a), c[1] + r * math.sin(a)
        out.append((float(x), float(y), float(z), float(a + math.pi), float(pitch)))
    return out


def straight_flight(rng, p: AerialPreset, n: int) -> list[tuple[float, float, float, float, float]]:
    """A straight pass at one altitude and pitch, the camera looking along the track (ALTO)."""
    yaw = float(rng.uniform(0, 2 * math.pi))
    z = float(rng.uniform(*p.altitude_m))
    pitch = math.radians(float(rng.uniform(*p.pitch_deg)))
    ahead = z / math.tan(pitch)
    d = np.array([math.cos(yaw), math.sin(yaw)])
    length = 0.7 * p.world_m
    mid = rng.uniform(0.3, 0.7, 2) * p.world_m - d * ahead
    return [
        (*map(float, mid + d * length * (k / max(n - 1, 1) - 0.5)), z, yaw, pitch) for k in range(n)
    ]


def flights_for(rng, p: AerialPreset, frames: int) -> list[list[tuple]]:
    """Flights of at most 60 frames, spirals and straight passes alternating, ``frames`` in all."""
    out, k = [], 0
    while frames > 0:
        n = min(60, frames)
        out.append((spiral_flight if k % 2 == 0 else straight_flight)(rng, p, n))
        frames -= n
        k += 1
    return out


def render_tile(scene, i: int, j: int, p: AerialPreset, heading: float = 0.0) -> np.ndarray:
    """The top-down view of tile (i, j), image up = north rotated by ``heading`` (radians)."""
    cx, cy = (i + 0.5) * p.tile_m, (j + 0.5) * p.tile_m
    fov = 2 * math.degrees(math.atan(p.tile_m / 2 / SATELLITE_ALTITUDE_M))
    up = (-math.sin(heading), math.cos(heading), 0.0)
    rgb, _, _ = scene.render_look(
        (cx, cy, SATELLITE_ALTITUDE_M),
        (cx, cy, 0.0),
        up,
        p.image_size,
        fov,
        SATELLITE_ALTITUDE_M - 200.0,
        SATELLITE_ALTITUDE_M + 50.0,
    )
    return rgb


def render_drone(scene, pose, size: int) -> np.ndarray:
    x, y, z, yaw, pitch = pose
    d = (math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch))
    rgb, _, _ = scene.render_look(
        (x, y, z), (x + d[0], y + d[1], z + d[2]), (0, 0, 1), size, DRONE_FOV_DEG, 1.0, 3000.0
    )
    return rgb


def tile_graph(
    p: AerialPreset, env: str, files: dict[tuple[int, int], str], root: Path
) -> TopoGraph:
    """One macro node per tile (kind ``cell`` at the tile centre, on the ground), 4-neighbour
    ``adjacent`` edges, ``headings`` micro nodes each (yaw = the image's up direction), the
    view files ``files[(macro, heading)]`` relative to the graph directory ``root``."""
    n = int(round(p.world_m / p.tile_m))
    macros, micro = [], 0
    for j in range(n):
        for i in range(n):
            m = j * n + i
            views = []
            for h in range(p.headings):
                yaw = math.pi / 2 + 2 * math.pi * h / p.headings
                views.append(
                    MicroNode(micro, m, (yaw + math.pi) % (2 * math.pi) - math.pi, files[(m, h)])
                )
                micro += 1
            macros.append(
                MacroNode(m, ((i + 0.5) * p.tile_m, (j + 0.5) * p.tile_m, 0.0), "cell", views)
            )
    edges = [
        Edge(j * n + i, j * n + i + 1, p.tile_m, "adjacent") for j in range(n) for i in range(n - 1)
    ]
    edges += [
        Edge(j * n + i, (j + 1) * n + i, p.tile_m, "adjacent")
        for j in range(n - 1)
        for i in range(n)
    ]
    meta = {
        "source": "aerial",
        "environment": env,
        "tile_m": p.tile_m,
        "camera": {"kind": "top-down", "altitude_m": SATELLITE_ALTITUDE_M, "tile_m": p.tile_m},
    }
    return TopoGraph(macros, edges, meta=meta, root=root, source=str(root / "graph.json"))


def label(pose, p: AerialPreset) -> tuple[int, int]:
    """(gt_micro, gt_macro) of a drone pose: the tile under the view centre and, with several
    headings, the view whose up direction is closest to the drone's heading."""
    m = tile_of(view_centre(pose), p.world_m, p.tile_m)
    if m < 0:
        return -1, -1
    # micro view h has its image up at yaw π/2 + h · 2π / headings
    return m * p.headings + heading_bin(pose[3] - math.pi / 2, p.headings), m


def plan_worlds(p: AerialPreset, seed: int) -> list[dict]:
    seeds = np.random.SeedSequence(seed).spawn(p.train_worlds + p.test_worlds)
    tasks = []
    for k in range(p.train_worlds + p.test_worlds):
        train = k < p.train_worlds
        sets = (
            [("train", p.train_frames, "summer"), ("tr-t", p.eval_frames, "summer")]
            if train
            else [
                ("test", p.eval_frames, "summer"),
                ("test-shift", p.eval_frames, "autumn"),
            ]
        )
        env = f"train-{k:03d}" if train else f"test-{k - p.train_worlds:03d}"
        tasks.append({"env": env, "seed": seeds[k], "sets": sets})
    return tasks


def simulate_world(task: dict) -> dict:
    """Generate, render and write one world under ``task['root']``; return its record."""
    from topocli.sim.render import PybulletScene

    p: AerialPreset = task["preset"]
    rng = np.random.default_rng(task["seed"])
    lay = generate_town(rng, p.world_m)
    env_dir = Path(task["root"]) / "envs" / task["env"]
    gdir = env_dir / "graph"
    (gdir / "images").mkdir(parents=True, exist_ok=True)
    n = int(round(p.world_m / p.tile_m))
    sequences = []
    with contextlib.ExitStack() as stack:
        scenes = {
            "summer": stack.enter_context(
                PybulletScene(scene_spec(lay, "summer", p.gsd_m, p.tile_m))
            )
        }
        files = {}
        for j in range(n):
            for i in range(n):
                for h in range(p.headings):
                    rel = f"images/{j * n + i:03d}_{h}.png"
                    write_rgb(
                        gdir / rel,
                        render_tile(scenes["summer"], i, j, p, 2 * math.pi * h / p.headings),
                    )
                    files[(j * n + i, h)] = rel
        graph = tile_graph(p, task["env"], files, gdir)
        save_graph(graph, gdir)
        f = 0
        for split, frames, season in task["sets"]:
            if season not in scenes:
                scenes[season] = stack.enter_context(
                    PybulletScene(scene_spec(lay, season, p.gsd_m, p.tile_m))
                )
            for poses in flights_for(rng, p, frames):
                seq_id = f"seq-{f:03d}"
                f += 1
                sdir = env_dir / "sequences" / seq_id
                (sdir / "images").mkdir(parents=True, exist_ok=True)
                rows = []
                for k, pose in enumerate(poses):
                    rel = f"images/{k:05d}.png"
                    write_rgb(sdir / rel, render_drone(scenes[season], pose, p.image_size))
                    gt_micro, gt_macro = label(pose, p)
                    rows.append(frame_row(k, pose[:4], {"rgb": rel}, gt_micro, gt_macro, dt=0.5))
                sequences.append((seq_id, split, rows))
    write_json_atomic(
        env_dir / "scene.json",
        {
            "world": "aerial",
            "size_m": p.world_m,
            "tile_m": p.tile_m,
            "buildings": len(lay.buildings),
            "trees": len(lay.trees),
            "cars": len(lay.cars),
            "land_use": {u: sum(b["use"] == u for b in lay.blocks) for u in LAND_USES},
            "river": bool(lay.river),
            "seasons": {"map": "summer", **{s: season for s, _, season in task["sets"]}},
        },
    )
    return {
        "env": task["env"],
        "sequences": sequences,
        "macro_nodes": graph.n_macro,
        "micro_nodes": graph.n_micro,
    }


def generate_aerial_dataset(
    out: Path,
    preset: str | AerialPreset = "demo",
    seed: int = 0,
    image_size: int | None = None,
    workers: int | None = None,
    progress=None,
    name: str | None = None,
) -> Path:
    """Write a complete aerial dataset into ``out`` (``name``: the preset's, for a preset
    given as an :class:`AerialPreset`)."""
    p = AERIAL_PRESETS[preset] if isinstance(preset, str) else preset
    if image_size:
        p = replace(p, image_size=image_size)
    tasks = plan_worlds(p, seed)
    for t in tasks:
        t.update(root=str(out), preset=p)
    results = map_tasks(simulate_world, tasks, workers, progress)
    name = name or (preset if isinstance(preset, str) else "custom")
    writer = DatasetWriter(
        out,
        name=f"aerial-{name}",
        # Recall@N@ρ compares a node's position with the camera's, which is 25-160 m from the
        # ground point it looks at: ρ = two tiles
        recall_radius_m=2 * p.tile_m,
        source="pybullet-aerial",
        world="aerial",
        preset=name,
        seed=seed,
        image_size=p.image_size,
        tile_m=p.tile_m,
        world_m=p.world_m,
        drone_camera={
            "fov_deg": DRONE_FOV_DEG,
            "altitude_m": list(p.altitude_m),
            "pitch_deg": list(p.pitch_deg),
        },
    )
    writer.doc["ground_truth"] = {"policy": "tile-under-view-centre", "unmatched": "excluded"}
    register_results(writer, results)
    return out
