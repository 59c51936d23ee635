"""The occupancy voxels of a scene: solid outside the rooms, walls, slabs and furniture."""

from __future__ import annotations

import math

import numpy as np

from topocli.core.occupancy import Occupancy
from topocli.sim.scene.spec import WALL_T, Part, SceneSpec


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
