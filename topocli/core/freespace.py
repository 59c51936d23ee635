"""Free-space helpers on dense voxel masks: the 26-neighbour graph of a mask's voxels and the
line-of-sight test through an occupancy grid. Used by the voxel graph builder, the labelling
of recorded frames and the simulated flights."""

from __future__ import annotations

import math

import numpy as np
from scipy.sparse import coo_matrix

# the 13 offsets of a voxel's 26 neighbours that come after it (each undirected pair once)
NEIGHBOUR_OFFSETS = np.array(
    [
        (dz, dy, dx)
        for dz in (-1, 0, 1)
        for dy in (-1, 0, 1)
        for dx in (-1, 0, 1)
        if (dz, dy, dx) > (0, 0, 0)
    ]
)


def mask_graph(mask: np.ndarray, weight_of=None):
    """26-neighbour graph of the True voxels of a dense mask (node k = k-th voxel of argwhere).

    ``weight_of(i, j, step)`` maps node pairs and step lengths to edge costs (default: step).
    """
    idx = np.full(mask.shape, -1, dtype=np.int64)
    n = int(mask.sum())
    idx[mask] = np.arange(n)
    rows, cols, ws = [], [], []
    for off in NEIGHBOUR_OFFSETS:
        a = tuple(slice(max(0, -o), mask.shape[d] - max(0, o)) for d, o in enumerate(off))
        b = tuple(slice(max(0, o), mask.shape[d] - max(0, -o)) for d, o in enumerate(off))
        ia, ib = idx[a], idx[b]
        both = (ia >= 0) & (ib >= 0)
        i, j = ia[both], ib[both]
        step = float(np.linalg.norm(off))
        rows.append(i)
        cols.append(j)
        ws.append(weight_of(i, j, step) if weight_of else np.full(len(i), step))
    i, j, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(ws)
    return coo_matrix(
        (np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n)
    ).tocsr()


def segment_blocked(
    occ: np.ndarray, origin: np.ndarray, vs: float, a: np.ndarray, b: np.ndarray
) -> bool:
    """3D line traversal: sample the segment a→b (metres) at a quarter voxel; any occupied voxel blocks."""
    n = max(2, int(math.ceil(np.linalg.norm(b - a) / (vs / 4))) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    pts = a[None, :] + t * (b - a)[None, :]
    ijk = np.floor((pts - origin[None, :]) / vs).astype(np.int64)[:, ::-1]  # (z, y, x)
    shape = np.array(occ.shape)
    if np.any(ijk < 0) or np.any(ijk >= shape):
        return True
    return bool(occ[tuple(ijk.T)].any())
