"""Ground-truth labels of posed frames on a topological graph, shared by the simulator and the
importers: the nearest macro node (with an obstacle-free line of sight when an occupancy map is
known), then its view whose heading is closest to the camera's."""

from __future__ import annotations

import numpy as np

from topocli.core.freespace import segment_blocked
from topocli.graph.model import TopoGraph


def views_per_macro(graph: TopoGraph) -> list[np.ndarray]:
    return [np.array([v.id for v in m.views]) for m in graph.macro_nodes]


def label_pose(
    graph: TopoGraph, occ, pose, views: list[np.ndarray] | None = None
) -> tuple[int, int, float]:
    """(gt_micro, gt_macro, distance in metres to that macro node) for ``pose`` = (x, y, z, yaw):
    the nearest macro node with an obstacle-free line of sight in ``occ`` (nearest overall if
    none of the 12 nearest is visible, or when ``occ`` is None), then its view with the heading
    closest to the camera yaw."""
    views = views if views is not None else views_per_macro(graph)
    p = np.array(pose[:3], dtype=np.float64)
    dist = np.linalg.norm(graph.positions - p[None], axis=1)
    order = np.argsort(dist, kind="stable")
    macro = int(order[0])
    if occ is not None:
        for m in order[:12]:
            if not segment_blocked(occ.occupied, occ.origin, occ.voxel_size, p, graph.positions[m]):
                macro = int(m)
                break
    ids = views[macro]
    diff = np.abs(np.angle(np.exp(1j * (graph.micro_yaw[ids] - pose[3]))))
    return int(ids[int(np.argmin(diff))]), macro, float(dist[macro])
