"""Region graphs from a posed walk, in the spirit of the region graph map (§2.3–2.4) of the indoor
visual-navigation thesis (visual markers; BoVW, transfer-learned and pooling-free CNNs for scene
recognition): a place (kind ``region``) every ``spacing`` metres of travel, revisits within
``merge_radius`` of an earlier place merged into it (loop closure), views chosen from the frames
nearest each place in each heading bin (8 bins in the thesis), and ``odometry`` edges between
consecutive places with the distance travelled between them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from topocli.core.errors import InputError
from topocli.graph.model import Edge, MacroNode, TopoGraph
from topocli.graph.poses import PoseRecord
from topocli.graph.views import make_views, select_views


@dataclass
class TrajectoryGraphParams:
    spacing: float = 1.0  # metres of travel between places
    merge_radius: float = 0.5  # metres: a revisit this close to an earlier place joins it
    view_radius: float | None = None  # metres around a place for its views (default: spacing / 2)
    views: int = 8  # heading bins: the thesis's 8 nodes a region, 45° apart

    def __post_init__(self) -> None:
        if not self.spacing > 0:
            raise InputError("--spacing must be positive")
        if self.merge_radius < 0:
            raise InputError("--merge-radius must be >= 0")
        if self.merge_radius >= self.spacing:
            raise InputError(
                "--merge-radius must be smaller than --spacing (else every place merges)"
            )


def assign_places(poses: list[PoseRecord], p: TrajectoryGraphParams):
    """(place positions, place of each frame, edges {(a, b): odometry length})."""
    places: list[np.ndarray] = [poses[0].position]
    frame_place = [0]
    edges: dict[tuple[int, int], float] = {}
    last, travelled = 0, 0.0
    for k in range(1, len(poses)):
        pos = poses[k].position
        travelled += float(np.linalg.norm(pos - poses[k - 1].position))
        cur = last
        if travelled >= p.spacing:
            d = np.linalg.norm(np.array(places) - pos, axis=1)
            near = int(np.argmin(d))
            if d[near] <= p.merge_radius:
                cur = near  # back at an earlier place (loop closure), or still at the last one
            else:
                places.append(pos)
                cur = len(places) - 1
            if cur != last:
                key = (min(last, cur), max(last, cur))
                edges[key] = min(edges.get(key, np.inf), travelled)
                last, travelled = cur, 0.0
        frame_place.append(last)
    return np.array(places), np.array(frame_place), edges


def facing_views(macros: list[MacroNode], a: int, b: int) -> tuple[int, int]:
    """The micro node of place ``a`` whose heading points nearest to place ``b``, and the one of
    ``b`` pointing nearest to ``a`` (the thesis's starting node of a connection)."""

    def facing(src: MacroNode, dst: MacroNode) -> int:
        bearing = np.arctan2(dst.position[1] - src.position[1], dst.position[0] - src.position[0])
        off = [abs(np.angle(np.exp(1j * (v.yaw - bearing)))) for v in src.views]
        return src.views[int(np.argmin(off))].id

    return facing(macros[a], macros[b]), facing(macros[b], macros[a])


def build_trajectory_graph(
    poses: list[PoseRecord],
    params: TrajectoryGraphParams | None = None,
    graph_dir: Path | None = None,
    source: str = "<trajectory>",
) -> TopoGraph:
    p = params or TrajectoryGraphParams()
    places, _, edges = assign_places(poses, p)
    radius = p.view_radius if p.view_radius is not None else p.spacing / 2
    tree = cKDTree(np.array([q.position for q in poses]))
    macros, micro = [], 0
    for m, place in enumerate(places):
        near = sorted(tree.query_ball_point(place, radius)) or [int(tree.query(place)[1])]
        frame_ids = select_views(place, near, poses, p.views)
        views = make_views(m, frame_ids, poses, graph_dir, micro)
        micro += len(views)
        macros.append(
            MacroNode(id=m, position=tuple(float(c) for c in place), kind="region", views=views)
        )
    out_edges = [
        Edge(a, b, float(length), "odometry", facing_views(macros, a, b))
        for (a, b), length in sorted(edges.items())
    ]
    meta = {
        "source": "trajectory",
        "builder": "topocli.graph.trajectory",
        "params": asdict(p),
        "frames": len(poses),
    }
    return TopoGraph(macros, out_edges, meta=meta, root=graph_dir, source=source)
