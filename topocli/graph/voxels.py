"""Topological graphs from 3D voxel maps, after §III-A of Felicioni et al., "Vision-based
Topological Localization for MAVs" (following Oleynikova et al., "Sparse 3D Topological Graphs for
Micro-Aerial Vehicle Planning", IROS 2018).

Pipeline (each stage timed in ``graph.build_timings``, seconds; kept out of ``meta`` so that the
same input always gives a byte-identical graph.json):

1. *free space*: voxels that are not occupied, inside the map (the map border counts as an
   obstacle), at least ``clearance`` metres from the nearest obstacle surface (Euclidean distance
   transform), optionally inside a height band; free pockets smaller than ``min_volume_m3`` are
   dropped;
2. *skeleton*: a one-voxel-thin curve skeleton by 3D thinning (scikit-image, Lee et al. 1994, the
   thinning the paper cites). scikit-image's thinning can erase straight prisms of some
   cross-sections completely (scikit-image issue #3757; measured here: 10 of 64 boxes of 2–9
   voxels a side vanish, whatever the axis order); each free component whose skeleton vanished,
   fell apart, or left voxels farther than ``coverage_radius`` from it is repaired with
   clearance-weighted geodesic paths (TEASAR-style), so the skeleton keeps the topology of the
   free space and reaches every part of it;
3. *classification*: skeleton voxels with one neighbour are ends, with three or more branches;
   a voxel with two neighbours is a corner when the skeleton turns there by more than
   ``corner_angle_deg`` (measured over ``corner_window_m`` either side, so that voxel
   staircases on diagonal corridors are not corners);
4. *merging*: candidates closer than ``merge_radius`` are merged into one macro node (kind by
   priority branch > end > corner), placed on the member voxel nearest the cluster centroid;
5. *edges*: two macro nodes are joined when their regions along the skeleton touch; the
   skeleton path between them is split (new ``corner`` nodes at its farthest point from the
   chord, Douglas–Peucker style) until every straight segment is obstacle-free, and paths longer
   than ``max_edge_length`` get evenly spaced ``waypoint`` nodes. Edge length = segment length.

Micro nodes: ``views`` headings per macro node, yaw 2πk/views.
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from topocli.core.errors import InputError
from topocli.core.freespace import NEIGHBOUR_OFFSETS, mask_graph, segment_blocked
from topocli.core.occupancy import Occupancy
from topocli.graph.model import Edge, MacroNode, MicroNode, TopoGraph

_S26 = np.ones((3, 3, 3), dtype=bool)
_PRIORITY = {"branch": 0, "end": 1, "corner": 2, "waypoint": 3}


@dataclass
class VoxelGraphParams:
    clearance: float = 0.3  # metres from the nearest obstacle surface
    height_band: tuple[float, float] | None = None  # (z_min, z_max) metres, e.g. for ground robots
    merge_radius: float = 1.0  # metres: node candidates closer than this merge
    max_edge_length: float = 4.0  # metres along the skeleton; 0 disables waypoint nodes
    corner_angle_deg: float = 40.0  # minimum turn of the skeleton at a corner
    corner_window_m: float = 0.6  # arm length either side for the turn angle
    coverage_radius: float = 2.0  # metres: every free voxel ends up this close to the skeleton
    min_volume_m3: float = 0.05  # free components smaller than this are ignored
    views: int = 4  # micro nodes (headings) per macro node

    def __post_init__(self) -> None:
        if self.clearance < 0 or self.merge_radius < 0 or self.max_edge_length < 0:
            raise InputError("clearance, merge radius and max edge length must be >= 0")
        if self.views < 1:
            raise InputError("--views must be at least 1")


def _neighbour_graph(coords: np.ndarray):
    """Sparse symmetric adjacency of 26-connected voxels (Euclidean step weights).

    Neighbours are found by index arithmetic on the sorted linear voxel indices (13 forward
    offsets, ``searchsorted`` membership), linear in the number of voxels up to a log factor.
    """
    n = len(coords)
    if n == 0:
        return coo_matrix((0, 0)).tocsr()
    lo = coords.min(axis=0) - 1
    c = coords - lo
    dims = c.max(axis=0) + 2
    lin = np.ravel_multi_index(c.T, dims)
    order = np.argsort(lin)
    slin = lin[order]
    rows, cols, ws = [], [], []
    for off in NEIGHBOUR_OFFSETS:
        nb = np.ravel_multi_index((c + off).T, dims)
        pos = np.searchsorted(slin, nb)
        pos = np.minimum(pos, n - 1)
        hit = slin[pos] == nb
        rows.append(np.flatnonzero(hit))
        cols.append(order[pos[hit]])
        ws.append(np.full(int(hit.sum()), float(np.linalg.norm(off))))
    i, j, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(ws)
    return coo_matrix(
        (np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n)
    ).tocsr()


def _clearance_graph(mask: np.ndarray, edt: np.ndarray):
    """(voxel coords, graph) with edge cost step / clearance², which keeps paths on the medial axis."""
    coords = np.argwhere(mask)
    clear = np.maximum(edt[tuple(coords.T)], 1e-3)
    return coords, mask_graph(mask, lambda i, j, step: step / (0.5 * (clear[i] + clear[j])) ** 2)


def _trace(out: np.ndarray, pred: np.ndarray, v: int) -> list[int]:
    """Mark the predecessor path from ``v`` back to an already marked voxel (or a source).

    Returns the path, ``v`` first, ending with the marked voxel it joined (if any).
    """
    path = []
    while v >= 0 and not out[v]:
        out[v] = True
        path.append(v)
        v = int(pred[v])
    if v >= 0:
        path.append(v)
    return path


def _join_pieces(component: np.ndarray, edt: np.ndarray, skeleton: np.ndarray) -> np.ndarray:
    """Skeleton of one free component whose thinning vanished or fell apart.

    The surviving pieces (or, if none survived, the voxel of maximum clearance) are joined by
    clearance-weighted shortest paths, nearest piece first.
    """
    coords, g = _clearance_graph(component, edt)
    out = skeleton[tuple(coords.T)].copy()
    if not out.any():
        out[int(np.argmax(edt[tuple(coords.T)]))] = True
    piece_of = np.full(len(coords), -1)
    n_pieces, labels = connected_components(g[out][:, out], directed=False)
    piece_of[out] = labels
    joined = {0}
    while len(joined) < n_pieces:
        src = np.flatnonzero(np.isin(piece_of, list(joined)))
        dist, pred, _ = dijkstra(g, indices=src, min_only=True, return_predecessors=True)
        cand = np.flatnonzero(
            (piece_of >= 0) & ~np.isin(piece_of, list(joined)) & np.isfinite(dist)
        )
        if len(cand) == 0:
            break
        target = int(cand[np.argmin(dist[cand])])
        joined.add(int(piece_of[target]))
        _trace(out, pred, int(pred[target]))
        piece_of[out & (piece_of < 0)] = 0
    result = np.zeros_like(component)
    result[tuple(coords[out].T)] = True
    return result


def _cover_paths(
    region: np.ndarray, edt: np.ndarray, skeleton: np.ndarray, reach_vox: float
) -> list[np.ndarray]:
    """TEASAR-style branches from ``skeleton`` until every voxel of ``region`` is within reach.

    Each round traces, for every cell of side 2·reach, the clearance-weighted shortest path from
    the geodesically farthest uncovered voxel back to the skeleton. Returns the paths as voxel
    coordinates (target first, joining skeleton voxel last).
    """
    coords, g = _clearance_graph(region, edt)
    out = skeleton[tuple(coords.T)].copy()
    if not out.any():
        return []
    dist, pred, _ = dijkstra(
        g, indices=np.flatnonzero(out), min_only=True, return_predecessors=True
    )
    paths = []
    for _ in range(16):
        mask = np.zeros(region.shape, dtype=bool)
        mask[tuple(coords[out].T)] = True
        d_cov = ndi.distance_transform_edt(~mask)[tuple(coords.T)]
        uncovered = np.flatnonzero((d_cov > reach_vox) & np.isfinite(dist))
        if len(uncovered) == 0:
            break
        cell = np.floor(coords[uncovered] / (2 * reach_vox)).astype(np.int64)
        order = np.lexsort((-dist[uncovered], *cell.T[::-1]))
        key = cell[order]
        first = np.ones(len(order), dtype=bool)
        first[1:] = np.any(key[1:] != key[:-1], axis=1)
        new = [_trace(out, pred, int(t)) for t in uncovered[order[first]]]
        new = [coords[q] for q in new if len(q) > 1]
        if not new:
            break
        paths += new
    return paths


def _raster_line(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    n = int(np.abs(b - a).max())
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    return np.round(a[None, :] + t * (b - a)[None, :]).astype(np.int64)


def _cover(
    region: np.ndarray,
    edt: np.ndarray,
    skeleton: np.ndarray,
    reach_vox: float,
    coarse_above: int = 150_000,
) -> np.ndarray:
    """Skeleton voxels to add so that ``region`` is covered (see :func:`_cover_paths`).

    Large windows are solved on a 2× coarser grid (block any / max clearance) and the paths
    mapped back through each block's voxel of maximum clearance, joined by 26-connected lines.
    """
    added = np.zeros_like(region)
    if int(region.sum()) <= coarse_above:
        for path in _cover_paths(region, edt, skeleton, reach_vox):
            added[tuple(path.T)] = True
        return added
    pad = [(0, d % 2) for d in region.shape]
    r, e, k = (np.pad(x, pad) for x in (region, np.where(region, edt, -1.0), skeleton))
    blocks = tuple(d // 2 for d in r.shape)

    def blockwise(x, fn):
        return fn(x.reshape(blocks[0], 2, blocks[1], 2, blocks[2], 2), axis=(1, 3, 5))

    cr, ce, ck = blockwise(r, np.any), blockwise(e, np.max), blockwise(k, np.any)
    # Fine voxel of maximum clearance in each coarse block (skeleton voxels first where present).
    score = (
        np.where(k, 1e9, e)
        .reshape(blocks[0], 2, blocks[1], 2, blocks[2], 2)
        .transpose(0, 2, 4, 1, 3, 5)
    )
    best = score.reshape(*blocks, 8).argmax(axis=-1)
    for path in _cover_paths(cr, ce, ck, reach_vox / 2):
        sub = np.stack(np.unravel_index(best[tuple(path.T)], (2, 2, 2)), axis=1)
        fine = path * 2 + sub
        for a, b in zip(fine[:-1], fine[1:], strict=True):
            line = _raster_line(a, b)
            line = line[np.all(line < np.array(region.shape), axis=1)]
            added[tuple(line.T)] = True
    return added & region


def free_space(occ: Occupancy, params: VoxelGraphParams) -> tuple[np.ndarray, np.ndarray]:
    """(safe mask, clearance in metres) for the occupancy grid."""
    vs = occ.voxel_size
    free = np.pad(~occ.occupied, 1, constant_values=False)  # the map border is an obstacle
    edt = ndi.distance_transform_edt(free)[1:-1, 1:-1, 1:-1] * vs - 0.5 * vs
    safe = (~occ.occupied) & (edt >= params.clearance)
    if params.height_band is not None:
        z = occ.origin[2] + (np.arange(occ.occupied.shape[0]) + 0.5) * vs
        band = (z >= params.height_band[0]) & (z <= params.height_band[1])
        safe &= band[:, None, None]
    labels, n = ndi.label(safe, structure=_S26)
    if n:
        sizes = np.bincount(labels.ravel())[1:] * vs**3
        safe &= np.isin(labels, np.flatnonzero(sizes >= params.min_volume_m3) + 1)
    return safe, edt


def skeletonize_free_space(
    safe: np.ndarray, edt: np.ndarray, reach_vox: float
) -> tuple[np.ndarray, int]:
    """Lee thinning plus repair; returns (skeleton, number of repairs).

    1. A free component whose skeleton is missing or in several pieces is re-joined (see
       :func:`_join_pieces`).
    2. Each cluster of free voxels farther than ``reach_vox`` voxels from the skeleton (a part
       the thinning erased, or a far room corner) gets branches (see :func:`_cover`), computed in
       a window around the cluster that is grown until it holds skeleton voxels.
    """
    from skimage.morphology import skeletonize

    skel = skeletonize(safe).astype(bool)
    labels, _ = ndi.label(safe, structure=_S26)
    sk_labels, _ = ndi.label(skel, structure=_S26)
    repaired = 0
    for comp_id, sl in enumerate(ndi.find_objects(labels), start=1):
        if sl is None:
            continue
        comp = labels[sl] == comp_id
        if len(np.unique(sk_labels[sl][comp & skel[sl]])) != 1:
            skel[sl] = np.where(comp, _join_pieces(comp, edt[sl], skel[sl] & comp), skel[sl])
            repaired += 1
    far = safe & (ndi.distance_transform_edt(~skel) > reach_vox)
    far_labels, _ = ndi.label(far, structure=_S26)
    shape = np.array(safe.shape)
    for cluster_id, sl in enumerate(ndi.find_objects(far_labels), start=1):
        if sl is None:
            continue
        members = far_labels[sl] == cluster_id
        if not (far[sl] & members).any():
            continue  # covered by an earlier cluster's branches
        comp_id = int(labels[sl][members].max())
        pad = int(math.ceil(2 * reach_vox)) + 2
        while True:
            lo = np.maximum([s.start - pad for s in sl], 0)
            hi = np.minimum([s.stop + pad for s in sl], shape)
            win = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
            region = labels[win] == comp_id
            if (skel[win] & region).any() or (np.all(lo == 0) and np.all(hi == shape)):
                break
            pad *= 2
        skel[win] |= _cover(region, edt[win], skel[win] & region, reach_vox)
        far[win] &= ndi.distance_transform_edt(~skel[win]) > reach_vox
        repaired += 1
    return skel, repaired


def _turn_angles(path: np.ndarray, w: int) -> np.ndarray:
    """Turn angle (degrees) at each point of a voxel path, arms of ``w`` points either side."""
    n = len(path)
    out = np.zeros(n)
    if n < 3:
        return out
    idx = np.arange(n)
    a = path[np.clip(idx - w, 0, n - 1)]
    b = path[np.clip(idx + w, 0, n - 1)]
    u, v = path - a, b - path
    nu, nv = np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1)
    ok = (nu > 0) & (nv > 0)
    cos = np.einsum("ij,ij->i", u[ok], v[ok]) / (nu[ok] * nv[ok])
    out[ok] = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    return out


def _order_path(adj, members: np.ndarray) -> np.ndarray:
    """Order the voxels of a path component (degrees <= 2 inside it) from one end to the other."""
    member_set = set(members.tolist())
    inside = {
        int(v): [int(u) for u in adj.indices[adj.indptr[v] : adj.indptr[v + 1]] if u in member_set]
        for v in members
    }
    ends = [v for v, nb in inside.items() if len(nb) <= 1]
    start = ends[0] if ends else int(members[0])
    order, prev, cur = [start], -1, start
    while True:
        nxt = [u for u in inside[cur] if u != prev and u not in order[-2:]]
        if not nxt or nxt[0] == start:
            break
        prev, cur = cur, nxt[0]
        order.append(cur)
        if len(order) > len(members):
            break
    return np.array(order)


def build_voxel_graph(
    occ: Occupancy, params: VoxelGraphParams | None = None, source: str = "<voxels>"
) -> TopoGraph:
    """Build a TopoGraph from an occupancy grid (see the module docstring)."""
    p = params or VoxelGraphParams()
    vs, origin = occ.voxel_size, np.asarray(occ.origin, dtype=np.float64)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    safe, edt = free_space(occ, p)
    timings["distance_transform"] = time.perf_counter() - t0
    if not safe.any():
        raise InputError(
            f"{source}: no free space at least {p.clearance} m from obstacles",
            hint="lower --clearance or check the occupancy (True = occupied)",
        )
    t0 = time.perf_counter()
    skel, repaired = skeletonize_free_space(safe, edt, p.coverage_radius / vs)
    timings["thinning"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    coords = np.argwhere(skel)  # (z, y, x) voxel indices
    world = origin[None, :] + (coords[:, ::-1] + 0.5) * vs  # x, y, z metres
    adj = _neighbour_graph(coords)
    degree = np.diff(adj.indptr)
    kind = np.full(len(coords), "", dtype=object)
    kind[degree <= 1] = "end"
    kind[degree >= 3] = "branch"
    # Corners: turn angle along the paths between end/branch voxels (and along pure cycles).
    interior = np.flatnonzero(degree == 2)
    sub = adj[interior][:, interior]
    n_seg, seg_label = connected_components(sub, directed=False)
    w = max(1, int(round(p.corner_window_m / vs)))
    min_sep = max(1, int(round(p.merge_radius / vs)))
    for s in range(n_seg):
        members = interior[seg_label == s]
        path = _order_path(adj, members)
        ang = _turn_angles(world[path], w)
        order = np.argsort(-ang, kind="stable")
        taken: list[int] = []
        for k in order:
            if ang[k] < p.corner_angle_deg:
                break
            if all(abs(k - t) >= min_sep for t in taken):
                taken.append(int(k))
                kind[path[k]] = "corner"
    timings["classification"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    # Every skeleton component needs an anchor; a pure cycle gets two, half-way round each other.
    n_comp, comp_of = connected_components(adj, directed=False)
    for c in range(n_comp):
        members = np.flatnonzero(comp_of == c)
        if not np.any(kind[members] != ""):
            kind[members[0]] = "corner"
        cand = members[kind[members] != ""]
        if len(cand) == 1 and len(members) > 2 * min_sep:
            d = dijkstra(adj, indices=int(cand[0]))
            far = members[np.argmax(d[members])]
            kind[far] = "corner"
    cand = np.flatnonzero(kind != "")
    # Merge candidates closer than merge_radius (connected components of the radius graph).
    pairs = cKDTree(world[cand]).query_pairs(max(p.merge_radius, 1e-9), output_type="ndarray")
    m = (
        coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(cand), len(cand)))
        if len(pairs)
        else coo_matrix((len(cand), len(cand)))
    )
    n_clusters, cluster = connected_components(m, directed=False)
    anchors, anchor_kind = [], []
    for c in range(n_clusters):
        mem = cand[cluster == c]
        centre = world[mem].mean(axis=0)
        anchors.append(int(mem[np.argmin(np.linalg.norm(world[mem] - centre, axis=1))]))
        anchor_kind.append(min((kind[v] for v in mem), key=_PRIORITY.__getitem__))
    # Regions along the skeleton: each voxel belongs to its nearest anchor (multi-source Dijkstra).
    dist, pred, src = dijkstra(adj, indices=anchors, min_only=True, return_predecessors=True)
    anchor_index = {v: k for k, v in enumerate(anchors)}
    owner = np.array([anchor_index.get(int(s), -1) for s in src])
    coo = adj.tocoo()
    cross = (owner[coo.row] != owner[coo.col]) & (owner[coo.row] >= 0) & (owner[coo.col] >= 0)
    best: dict[tuple[int, int], tuple[float, int, int]] = {}
    for u, v in zip(coo.row[cross], coo.col[cross], strict=True):
        a, b = owner[u], owner[v]
        key = (min(a, b), max(a, b))
        length = dist[u] + dist[v] + adj[u, v]
        if key not in best or length < best[key][0]:
            best[key] = (length, (u if a < b else v), (v if a < b else u))

    def to_anchor(v: int) -> list[int]:
        out = [v]
        while pred[out[-1]] >= 0:
            out.append(int(pred[out[-1]]))
        return out

    nodes: list[tuple[np.ndarray, str]] = [
        (world[a], k) for a, k in zip(anchors, anchor_kind, strict=True)
    ]
    edges: list[tuple[int, int]] = []
    for (a, b), (_, u, v) in sorted(best.items()):
        path = to_anchor(u)[::-1] + to_anchor(v)  # anchor a ... u, v ... anchor b
        _emit_chain(np.array(path), a, b, world, nodes, edges, occ.occupied, origin, vs, p)
    timings["edges"] = time.perf_counter() - t0

    # Coverage: how far free voxels are from the nearest macro node.
    positions = np.array([n[0] for n in nodes])
    free_pts = origin[None, :] + (np.argwhere(safe)[:, ::-1] + 0.5) * vs
    d_cov, _ = cKDTree(positions).query(free_pts[:: max(1, len(free_pts) // 200000)])
    return _assemble(nodes, edges, p, occ, source, timings, repaired, skel.sum(), d_cov, edt, safe)


def _emit_chain(path, a, b, world, nodes, edges, occupied, origin, vs, p) -> None:
    """Split a skeleton path into obstacle-free straight edges, adding corner / waypoint nodes."""
    pts = world[path]
    ids = {0: a, len(path) - 1: b}

    def split(i: int, j: int) -> None:
        if j - i < 2:
            return
        if segment_blocked(occupied, origin, vs, pts[i], pts[j]):
            chord = pts[j] - pts[i]
            rel = pts[i + 1 : j] - pts[i]
            norm = np.linalg.norm(chord)
            dev = (
                np.linalg.norm(np.cross(rel, chord), axis=1) / norm
                if norm > 0
                else np.linalg.norm(rel, axis=1)
            )
            k = i + 1 + int(np.argmax(dev))
            ids[k] = len(nodes)
            nodes.append((pts[k], "corner"))
            split(i, k)
            split(k, j)

    split(0, len(path) - 1)
    if p.max_edge_length > 0:
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        keys = sorted(ids)
        for i, j in zip(keys[:-1], keys[1:], strict=True):
            span = cum[j] - cum[i]
            n_extra = int(math.ceil(span / p.max_edge_length)) - 1
            for e in range(1, n_extra + 1):
                k = int(np.searchsorted(cum, cum[i] + span * e / (n_extra + 1)))
                if (
                    i < k < j
                    and k not in ids
                    and not (
                        segment_blocked(occupied, origin, vs, pts[i], pts[k])
                        or segment_blocked(occupied, origin, vs, pts[k], pts[j])
                    )
                ):
                    ids[k] = len(nodes)
                    nodes.append((pts[k], "waypoint"))
    chain = [ids[k] for k in sorted(ids)]
    edges.extend(zip(chain[:-1], chain[1:], strict=True))


def _assemble(
    nodes, edges, p, occ, source, timings, repaired, n_skel, d_cov, edt, safe
) -> TopoGraph:
    # Deterministic ids: macro nodes sorted by position (z, y, x).
    order = sorted(
        range(len(nodes)),
        key=lambda k: (
            round(nodes[k][0][2], 6),
            round(nodes[k][0][1], 6),
            round(nodes[k][0][0], 6),
        ),
    )
    new_id = {old: new for new, old in enumerate(order)}
    macros = []
    for new, old in enumerate(order):
        pos, kind = nodes[old]
        views = [
            MicroNode(id=new * p.views + k, macro=new, yaw=2 * math.pi * k / p.views)
            for k in range(p.views)
        ]
        macros.append(
            MacroNode(id=new, position=tuple(float(c) for c in pos), kind=kind, views=views)
        )
    seen: set[tuple[int, int]] = set()
    out_edges = []
    for a, b in edges:
        a, b = new_id[a], new_id[b]
        key = (min(a, b), max(a, b))
        if a == b or key in seen:
            continue
        seen.add(key)
        length = float(np.linalg.norm(np.subtract(macros[a].position, macros[b].position)))
        out_edges.append(Edge(key[0], key[1], length, "free-line"))
    out_edges.sort(key=lambda e: (e.source, e.target))
    meta = {
        "source": "voxels",
        "builder": "topocli.graph.voxels",
        "params": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(p).items()},
        "voxel_size": occ.voxel_size,
        "occupancy_shape_zyx": list(occ.occupied.shape),
        "skeleton_voxels": int(n_skel),
        "repaired_components": int(repaired),
        "coverage_max_m": float(d_cov.max()) if len(d_cov) else 0.0,
        "coverage_p95_m": float(np.percentile(d_cov, 95)) if len(d_cov) else 0.0,
        "max_clearance_m": float(edt[safe].max()),
    }
    graph = TopoGraph(macros, out_edges, meta=meta, source=source)
    graph.build_timings = dict(timings)
    return graph


def file_fingerprint(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def occupancy_from_ply(path: str | Path, voxel_size: float, padding_m: float = 0.0) -> Occupancy:
    """Voxelise a PLY point cloud: every voxel holding a point is occupied."""
    from plyfile import PlyData

    path = Path(path)
    if voxel_size is None or not voxel_size > 0:
        raise InputError(f"{path}: a point cloud needs --voxel-size (metres)")
    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"]
        pts = np.stack([np.asarray(v["x"]), np.asarray(v["y"]), np.asarray(v["z"])], axis=1).astype(
            np.float64
        )
    except (KeyError, ValueError, OSError, Exception) as exc:  # plyfile raises its own errors
        raise InputError(
            f"{path}: not a readable PLY point cloud with x, y, z vertices ({exc})"
        ) from None
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        raise InputError(f"{path}: point cloud has no points")
    lo = pts.min(axis=0) - padding_m
    dims = np.floor((pts.max(axis=0) + padding_m - lo) / voxel_size).astype(int) + 1
    if np.prod(dims) > 512**3:
        raise InputError(
            f"{path}: {dims.tolist()} voxels at {voxel_size} m is too large; use a larger --voxel-size"
        )
    ijk = np.floor((pts - lo) / voxel_size).astype(int)
    occ = np.zeros(dims[::-1], dtype=bool)
    occ[ijk[:, 2], ijk[:, 1], ijk[:, 0]] = True
    return Occupancy(occ, float(voxel_size), lo)
