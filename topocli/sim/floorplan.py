"""Procedural multi-room, multi-storey occupancy maps (for build-graph tests and benchmarks).

Each storey is a grid of rooms separated by walls with one door per shared wall of a random
spanning tree of rooms (plus a few extra doors for loops); storeys are separated by floor slabs
and joined by a vertical shaft. Occupancy is (z, y, x), ``True`` = occupied.
"""

from __future__ import annotations

import numpy as np

from topocli.core.occupancy import Occupancy
from topocli.sim.maze import spanning_tree_with_loops


def multi_room_map(
    shape_zyx: tuple[int, int, int] = (64, 256, 256),
    voxel_size: float = 0.1,
    rooms: tuple[int, int] = (4, 4),
    storeys: int = 2,
    wall_m: float = 0.2,
    door_m: float = 1.0,
    door_height_m: float = 2.1,
    extra_doors: float = 0.3,
    seed: int = 0,
) -> Occupancy:
    rng = np.random.default_rng(seed)
    nz, ny, nx = shape_zyx
    occ = np.ones(shape_zyx, dtype=bool)
    w = max(1, int(round(wall_m / voxel_size)))
    door = max(2, int(round(door_m / voxel_size)))
    storey_h = nz // storeys
    rx, ry = rooms
    xs = np.linspace(0, nx, rx + 1).astype(int)
    ys = np.linspace(0, ny, ry + 1).astype(int)
    for s in range(storeys):
        z0, z1 = s * storey_h + w, (s + 1) * storey_h - w
        dz = min(z1, z0 + int(round(door_height_m / voxel_size)))
        for i in range(rx):
            for j in range(ry):
                occ[z0:z1, ys[j] + w : ys[j + 1] - w, xs[i] + w : xs[i + 1] - w] = False
        # Doors: a random spanning tree over the room grid plus some extra doors (loops).
        walls = [((i, j), (i + 1, j)) for i in range(rx - 1) for j in range(ry)]
        walls += [((i, j), (i, j + 1)) for i in range(rx) for j in range(ry - 1)]
        room_ids = [(i, j) for i in range(rx) for j in range(ry)]
        for a, b in spanning_tree_with_loops(room_ids, walls, rng, extra_doors):
            if a[0] != b[0]:  # wall at x = xs[b[0]]
                yc = rng.integers(ys[a[1]] + w + door, ys[a[1] + 1] - w - door)
                occ[z0:dz, yc - door // 2 : yc + door // 2, xs[b[0]] - w : xs[b[0]] + w] = False
            else:
                xc = rng.integers(xs[a[0]] + w + door, xs[a[0] + 1] - w - door)
                occ[z0:dz, ys[b[1]] - w : ys[b[1]] + w, xc - door // 2 : xc + door // 2] = False
    # A vertical shaft through every slab in the corner room.
    sx = slice(xs[0] + w + 2, xs[0] + w + 2 + 2 * door)
    sy = slice(ys[0] + w + 2, ys[0] + w + 2 + 2 * door)
    occ[w : nz - w, sy, sx] = False
    return Occupancy(occ, voxel_size, np.zeros(3))
