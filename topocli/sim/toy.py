"""The toy world: a procedurally generated corridor maze rendered by 2.5D ray casting.

A maze of corridors on a lattice of places (spacing ``spacing`` m) is carved as an occupancy
grid (a random spanning tree plus a fraction of extra loop edges). Walls carry a procedural
texture (per-wall-segment colour, stripes and "pictures"), floor and ceiling are shaded by
distance. A pinhole camera at height z renders RGB, depth (metres along the ray) and semantic
classes (wall, floor, ceiling, picture) column by column, vectorised with numpy.

It is small and fast on purpose: it drives tests, latency benchmarks on graphs of any size and
the toy demo. Its graphs (docs/graph-format.md) have one macro node per lattice place, four
micro views at yaw 0°, 90°, 180°, 270°, and ``free-line`` edges along corridors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from topocli.graph.model import Edge, MacroNode, MicroNode
from topocli.sim.camera import Camera
from topocli.sim.maze import spanning_tree_with_loops

SEM_WALL, SEM_FLOOR, SEM_CEILING, SEM_PICTURE = 1, 2, 3, 11
RES = 0.1  # occupancy resolution in metres


@dataclass
class ToyStyle:
    """Appearance parameters of a family of toy worlds (the styles of the evaluation sets)."""

    name: str = "A"
    hue_range: tuple[float, float] = (0.0, 1.0)  # wall hue family (0..1)
    saturation: tuple[float, float] = (0.35, 0.8)
    value_range: tuple[float, float] = (0.2, 1.0)  # wall brightness (HSV value) per segment
    stripe_freq: tuple[float, float] = (0.5, 2.0)  # stripes per metre along the wall
    picture_prob: float = 0.35
    light: tuple[float, float, float] = (1.0, 1.0, 1.0)  # RGB light colour multiplier
    ambient: float = 1.0  # overall brightness multiplier
    floor_rgb: tuple[int, int, int] = (110, 100, 90)
    ceiling_rgb: tuple[int, int, int] = (200, 200, 205)
    noise_std: float = 3.0  # sensor noise (intensity levels)


STYLES = {
    "A": ToyStyle(),
    "B": ToyStyle(
        name="B",
        hue_range=(0.45, 0.85),
        saturation=(0.2, 0.55),
        stripe_freq=(1.5, 3.5),
        picture_prob=0.6,
        floor_rgb=(70, 80, 95),
        ceiling_rgb=(225, 215, 190),
    ),
    "C": ToyStyle(
        name="C",
        hue_range=(0.0, 1.0),
        saturation=(0.5, 0.95),
        stripe_freq=(0.5, 3.0),
        picture_prob=0.45,
        light=(1.0, 0.75, 0.55),
        ambient=0.55,
        floor_rgb=(90, 60, 50),
        ceiling_rgb=(150, 140, 120),
        noise_std=6.0,
    ),
}


@dataclass
class ToyWorld:
    """A maze: lattice places, corridor edges, an occupancy grid and wall textures."""

    places: list[tuple[int, int]]
    edges: list[tuple[int, int]]
    spacing: float
    free: np.ndarray  # bool (ny, nx) at RES, True = free
    wall_colour: np.ndarray  # (ny, nx, 3) float colour of each occupied cell
    wall_stripe: np.ndarray  # (ny, nx) stripe frequency
    picture: np.ndarray  # (ny, nx) bool: this wall cell carries a picture
    style: ToyStyle = field(default_factory=ToyStyle)
    ceiling_h: float = 2.6

    def position(self, p: int, z: float = 1.2) -> tuple[float, float, float]:
        i, j = self.places[p]
        return ((i + 0.5) * self.spacing, (j + 0.5) * self.spacing, z)

    def is_free(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        ix = np.floor(np.asarray(x) / RES).astype(np.int64)
        iy = np.floor(np.asarray(y) / RES).astype(np.int64)
        ny, nx = self.free.shape
        inside = (ix >= 0) & (iy >= 0) & (ix < nx) & (iy < ny)
        out = np.zeros(np.shape(ix), dtype=bool)
        out[inside] = self.free[iy[inside], ix[inside]]
        return out

    def line_of_sight(self, a: np.ndarray, b: np.ndarray) -> bool:
        n = max(2, int(np.linalg.norm(b[:2] - a[:2]) / (RES / 2)))
        t = np.linspace(0.0, 1.0, n)
        return bool(self.is_free(a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])).all())

    def graph_parts(self, views: int = 4, z: float = 1.2):
        """Macro nodes (with micro views, no image paths yet) and edges for a TopoGraph."""
        deg = np.zeros(len(self.places), dtype=int)
        nbrs: dict[int, list[int]] = {p: [] for p in range(len(self.places))}
        for a, b in self.edges:
            deg[a] += 1
            deg[b] += 1
            nbrs[a].append(b)
            nbrs[b].append(a)
        macros = []
        for p in range(len(self.places)):
            if deg[p] <= 1:
                kind = "end"
            elif deg[p] >= 3:
                kind = "branch"
            else:
                (ia, ja), (ib, jb) = (self.places[q] for q in nbrs[p])
                kind = "keyframe" if (ia == ib or ja == jb) else "corner"
            vs = [
                MicroNode(id=p * views + k, macro=p, yaw=2 * math.pi * k / views)
                for k in range(views)
            ]
            macros.append(MacroNode(id=p, position=self.position(p, z), kind=kind, views=vs))
        edges = [Edge(a, b, self.spacing, "free-line") for a, b in self.edges]
        return macros, edges


def _hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]
    out = np.zeros(h.shape + (3,))
    for k, (r, g, b) in enumerate(table):
        m = i == k
        out[m] = np.stack([r[m], g[m], b[m]], axis=-1)
    return out


def lattice_places(n_places: int, width: int | None = None) -> list[tuple[int, int]]:
    """The first ``n_places`` cells of a ``width``-wide lattice in row-major order (connected)."""
    width = width or max(2, math.ceil(math.sqrt(n_places)))
    return [(k % width, k // width) for k in range(n_places)]


def make_world(
    rng: np.random.Generator,
    n_places: int = 16,
    spacing: float = 2.0,
    loop_fraction: float = 0.25,
    style: ToyStyle | None = None,
    corridor_half_width: float = 0.9,
) -> ToyWorld:
    """A random maze over ``n_places`` lattice places (spanning tree + extra loop edges)."""
    style = style or STYLES["A"]
    places = lattice_places(n_places)
    index = {c: k for k, c in enumerate(places)}
    cand = []
    for k, (i, j) in enumerate(places):
        for di, dj in ((1, 0), (0, 1)):
            q = index.get((i + di, j + dj))
            if q is not None:
                cand.append((k, q))
    edges = spanning_tree_with_loops(range(n_places), cand, rng, loop_fraction)

    gx = max(i for i, _ in places) + 1
    gy = max(j for _, j in places) + 1
    nx, ny = int(round(gx * spacing / RES)), int(round(gy * spacing / RES))
    free = np.zeros((ny, nx), dtype=bool)
    hw = int(round(corridor_half_width / RES))

    def cell(p: int) -> tuple[int, int]:
        i, j = places[p]
        return int(round((i + 0.5) * spacing / RES)), int(round((j + 0.5) * spacing / RES))

    for p in range(n_places):
        cx, cy = cell(p)
        free[cy - hw : cy + hw, cx - hw : cx + hw] = True
    for a, b in edges:
        (ax, ay), (bx, by) = cell(a), cell(b)
        free[min(ay, by) - hw : max(ay, by) + hw, min(ax, bx) - hw : max(ax, bx) + hw] = True
    # Wall textures vary per 1 m wall segment so that places look different from each other.
    seg = int(round(1.0 / RES))
    sy, sx = -(-ny // seg), -(-nx // seg)
    h = rng.uniform(*style.hue_range, size=(sy, sx))
    s = rng.uniform(*style.saturation, size=(sy, sx))
    v = rng.uniform(*style.value_range, size=(sy, sx))
    colour = _hsv_to_rgb(h, s, v) * 255.0
    stripes = rng.uniform(*style.stripe_freq, size=(sy, sx))
    pictures = rng.random((sy, sx)) < style.picture_prob
    up = np.ones((seg, seg))
    return ToyWorld(
        places=places,
        edges=edges,
        spacing=spacing,
        free=free,
        wall_colour=np.kron(colour.transpose(2, 0, 1), up).transpose(1, 2, 0)[:ny, :nx],
        wall_stripe=np.kron(stripes, up)[:ny, :nx],
        picture=np.kron(pictures, up)[:ny, :nx].astype(bool),
        style=style,
    )


def render(
    world: ToyWorld,
    pose: tuple[float, float, float, float],
    cam: Camera,
    rng: np.random.Generator | None = None,
):
    """Render (rgb uint8 H×W×3, depth float32 metres H×W, semantics int32 H×W) at ``pose``."""
    x, y, z, yaw = pose
    W, H, f = cam.width, cam.h, cam.focal
    cols = (np.arange(W) + 0.5 - W / 2) / f
    ang = yaw - np.arctan(cols)  # image x grows to the right = clockwise from the heading
    dx, dy = np.cos(ang), np.sin(ang)
    # Ray marching through the occupancy grid at half-voxel steps.
    steps = np.arange(1, int(cam.max_range / (RES / 2)) + 1) * (RES / 2)
    px = x + dx[None, :] * steps[:, None]
    py = y + dy[None, :] * steps[:, None]
    hit = ~world.is_free(px, py)
    first = np.where(hit.any(axis=0), hit.argmax(axis=0), len(steps) - 1)
    dist = steps[first]
    hx, hy = px[first, np.arange(W)], py[first, np.arange(W)]
    ix = np.clip(np.floor(hx / RES).astype(int), 0, world.free.shape[1] - 1)
    iy = np.clip(np.floor(hy / RES).astype(int), 0, world.free.shape[0] - 1)
    perp = dist * np.cos(ang - yaw)  # distance along the optical axis (no fish-eye)
    rows = (np.arange(H) + 0.5 - H / 2) / f  # positive = below the horizon
    # Height of each pixel's ray where it meets the wall plane at distance perp.
    zh = z - rows[:, None] * perp[None, :]
    on_wall = (zh >= 0) & (zh <= world.ceiling_h)
    st = world.style
    colour = world.wall_colour[iy, ix]  # W × 3
    u = (hx + hy) * world.wall_stripe[iy, ix]
    stripe = 0.8 + 0.2 * np.sign(np.sin(2 * np.pi * u))
    wall = colour[None, :, :] * stripe[None, :, None] * np.ones((H, 1, 1))
    pic = (
        world.picture[iy, ix][None, :]
        & (zh > 1.0)
        & (zh < 1.7)
        & (np.sin(2 * np.pi * (hx + hy))[None, :] > -0.2)
    )
    pic_col = (255 - colour)[None, :, :] * np.ones((H, 1, 1))
    wall = np.where(pic[:, :, None], pic_col, wall)
    # Floor and ceiling: distance to the plane along each ray, shaded by distance.
    with np.errstate(divide="ignore"):
        d_floor = np.where(rows > 0, z / rows, np.inf)[:, None] * np.ones((1, W))
        d_ceil = np.where(rows < 0, (world.ceiling_h - z) / -rows, np.inf)[:, None] * np.ones(
            (1, W)
        )
    below = (~on_wall) & (zh < 0)
    rgb = np.where(on_wall[:, :, None], wall, 0.0)
    shade_f = 1.0 / (1.0 + 0.15 * np.where(below, d_floor, 0.0))
    shade_c = 1.0 / (1.0 + 0.10 * np.where(~on_wall & ~below, d_ceil, 0.0))
    rgb = np.where(below[:, :, None], np.array(st.floor_rgb) * shade_f[:, :, None], rgb)
    rgb = np.where(
        (~on_wall & ~below)[:, :, None], np.array(st.ceiling_rgb) * shade_c[:, :, None], rgb
    )
    wall_shade = 1.0 / (1.0 + 0.08 * perp)[None, :, None]
    rgb = np.where(on_wall[:, :, None], rgb * wall_shade, rgb)
    rgb = rgb * np.array(st.light)[None, None, :] * st.ambient
    if rng is not None and st.noise_std > 0:
        rgb = rgb + rng.normal(0.0, st.noise_std, rgb.shape)
    rgb8 = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
    # Depth in metres along the optical axis (as depth cameras and the pybullet renderer report).
    depth_axis = np.where(on_wall, perp[None, :], np.where(below, d_floor, d_ceil))
    depth = np.minimum(depth_axis, cam.max_range).astype(np.float32)
    sem = np.where(
        on_wall, np.where(pic, SEM_PICTURE, SEM_WALL), np.where(below, SEM_FLOOR, SEM_CEILING)
    )
    return rgb8, depth, sem.astype(np.int32)


def random_flight(
    world: ToyWorld,
    rng: np.random.Generator,
    n_frames: int,
    step_m: float = 0.25,
    yaw_noise_deg: float = 12.0,
    lateral_noise_m: float = 0.15,
    z_band: tuple[float, float] = (0.9, 1.6),
) -> list[tuple[float, float, float, float]]:
    """A random walk along corridors: poses (x, y, z, yaw) every ``step_m`` metres.

    At each place the walk takes a random corridor, avoiding going straight back unless it is a
    dead end; yaw follows the motion with noise, height drifts smoothly inside ``z_band``.
    """
    nbrs: dict[int, list[int]] = {p: [] for p in range(len(world.places))}
    for a, b in world.edges:
        nbrs[a].append(b)
        nbrs[b].append(a)
    cur = int(rng.integers(len(world.places)))
    prev = -1
    poses: list[tuple[float, float, float, float]] = []
    z = float(rng.uniform(*z_band))
    while len(poses) < n_frames:
        options = [q for q in nbrs[cur] if q != prev] or nbrs[cur]
        if not options:  # an isolated place: hover and turn
            a = np.array(world.position(cur))
            for _ in range(n_frames - len(poses)):
                poses.append((float(a[0]), float(a[1]), z, float(rng.uniform(-math.pi, math.pi))))
            break
        nxt = int(options[rng.integers(len(options))])
        a, b = np.array(world.position(cur)[:2]), np.array(world.position(nxt)[:2])
        heading = math.atan2(b[1] - a[1], b[0] - a[0])
        n = max(1, int(round(np.linalg.norm(b - a) / step_m)))
        normal = np.array([-math.sin(heading), math.cos(heading)])
        for k in range(n):
            if len(poses) >= n_frames:
                break
            p = a + (b - a) * (k / n) + normal * rng.uniform(-lateral_noise_m, lateral_noise_m)
            if not world.is_free(np.array([p[0]]), np.array([p[1]]))[0]:
                p = a + (b - a) * (k / n)
            z = float(np.clip(z + rng.normal(0.0, 0.05), *z_band))
            yaw = heading + math.radians(rng.normal(0.0, yaw_noise_deg))
            poses.append(
                (float(p[0]), float(p[1]), z, float(math.atan2(math.sin(yaw), math.cos(yaw))))
            )
        prev, cur = cur, nxt
    return poses


def label_frame(
    world: ToyWorld,
    positions: np.ndarray,
    micro_yaw: np.ndarray,
    views: int,
    pose: tuple[float, float, float, float],
) -> tuple[int, int]:
    """(gt_micro, gt_macro): the nearest macro node in line of sight, then the closest heading."""
    p = np.array(pose[:3])
    order = np.argsort(np.linalg.norm(positions[:, :2] - p[None, :2], axis=1), kind="stable")
    macro = int(order[0])
    for m in order[:8]:
        if world.line_of_sight(p, positions[m]):
            macro = int(m)
            break
    yaws = micro_yaw[macro * views : (macro + 1) * views]
    diff = np.abs(np.angle(np.exp(1j * (yaws - pose[3]))))
    return macro * views + int(np.argmin(diff)), macro
