"""Grid place classes (Yoshida et al., "Classification and Embedding of Semantic Scene Graphs for
Active Cross-Domain Self-Localization", after Kim et al. 2019): the trajectory's x-y extent is cut
into square cells of ``cell`` metres, each visited cell becomes a macro node (kind ``cell``) at the
cell centre (height: the mean of its frames), and 4-adjacent visited cells are joined by
``adjacent`` edges of length ``cell``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from topocli.core.errors import InputError
from topocli.graph.model import Edge, MacroNode, TopoGraph
from topocli.graph.poses import PoseRecord
from topocli.graph.views import make_views, select_views


@dataclass
class GridGraphParams:
    cell: float = 2.0  # cell side in metres
    views: int = 4  # heading bins

    def __post_init__(self) -> None:
        if not self.cell > 0:
            raise InputError("--grid cell size must be positive")


def cell_index(xy: np.ndarray, origin: np.ndarray, cell: float) -> np.ndarray:
    return np.floor((xy - origin) / cell).astype(np.int64)


def build_grid_graph(
    poses: list[PoseRecord],
    params: GridGraphParams | None = None,
    graph_dir: Path | None = None,
    source: str = "<grid>",
) -> TopoGraph:
    p = params or GridGraphParams()
    pos = np.array([q.position for q in poses])
    origin = np.floor(pos[:, :2].min(axis=0) / p.cell) * p.cell
    idx = cell_index(pos[:, :2], origin, p.cell)
    cells = sorted({(int(i), int(j)) for i, j in idx}, key=lambda c: (c[1], c[0]))
    number = {c: k for k, c in enumerate(cells)}
    macros, micro = [], 0
    for m, (i, j) in enumerate(cells):
        members = np.flatnonzero((idx[:, 0] == i) & (idx[:, 1] == j))
        centre = np.array(
            [origin[0] + (i + 0.5) * p.cell, origin[1] + (j + 0.5) * p.cell, pos[members, 2].mean()]
        )
        frame_ids = select_views(centre, members.tolist(), poses, p.views)
        views = make_views(m, frame_ids, poses, graph_dir, micro)
        micro += len(views)
        macros.append(
            MacroNode(id=m, position=tuple(float(c) for c in centre), kind="cell", views=views)
        )
    edges = []
    for (i, j), a in number.items():
        for nb in ((i + 1, j), (i, j + 1)):
            if nb in number:
                edges.append(Edge(a, number[nb], p.cell, "adjacent"))
    meta = {
        "source": "grid",
        "builder": "topocli.graph.grid",
        "params": asdict(p),
        "origin_xy": origin.tolist(),
        "cells_x": int(idx[:, 0].max()) + 1,
        "cells_y": int(idx[:, 1].max()) + 1,
    }
    return TopoGraph(macros, edges, meta=meta, root=graph_dir, source=source)
