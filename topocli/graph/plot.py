"""Top-down plot of a topological graph: nodes coloured by kind (Fig. 2 of Felicioni et al.,
"Vision-based Topological Localization for MAVs": end light blue, corner green, branch red), edges,
node ids, and an optional occupancy underlay.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from topocli.core.storage import write_bytes_atomic
from topocli.graph.model import TopoGraph


def save_png(fig, out: str | Path) -> Path:
    """Render a matplotlib figure to PNG, write it atomically, and close it."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    return write_bytes_atomic(out, buf.getvalue())


KIND_COLOURS = {
    "end": "#5bc0eb",
    "corner": "#2ca02c",
    "branch": "#d62728",
    "region": "#9467bd",
    "cell": "#ff7f0e",
    "keyframe": "#7f7f7f",
    "waypoint": "#bcbd22",
}


def plot_graph(graph: TopoGraph, out: str | Path, occupancy=None, show_ids: bool = True) -> Path:
    """Write a PNG of the graph seen from above (x right, y up)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    if occupancy is not None:
        # Fraction of occupied voxels per column: walls are dark, rooms light (slabs count a little).
        proj = occupancy.occupied.mean(axis=0)
        x0, x1, y0, y1 = occupancy.extent_xy
        ax.imshow(proj, origin="lower", extent=(x0, x1, y0, y1), cmap="Greys", alpha=0.6, zorder=0)
    pos = graph.positions
    for e in graph.edges:
        a, b = pos[e.source], pos[e.target]
        ax.plot([a[0], b[0]], [a[1], b[1]], color="#555555", lw=1.2, zorder=1)
    _scatter_kinds(ax, graph, dims=2, s=60, linewidths=0.6, zorder=2)
    if show_ids and graph.n_macro <= 400:
        for m in graph.macro_nodes:
            ax.annotate(
                str(m.id), m.position[:2], fontsize=6, xytext=(3, 3), textcoords="offset points"
            )
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    env = graph.meta.get("environment", "")
    ax.set_title(
        f"{env} {graph.n_macro} macro / {graph.n_micro} micro nodes, {len(graph.edges)} edges"
    )
    ax.legend(loc="best", fontsize=8)
    return save_png(fig, out)


def _scatter_kinds(ax, graph: TopoGraph, dims: int, **style) -> None:
    """Macro nodes as points coloured by kind, one legend entry per kind with its count."""
    kinds = np.array([m.kind for m in graph.macro_nodes])
    for kind in sorted(set(kinds)):
        idx = kinds == kind
        coords = [graph.positions[idx, d] for d in range(dims)]
        ax.scatter(
            *coords,
            c=KIND_COLOURS[kind],
            edgecolors="black",
            label=f"{kind} ({idx.sum()})",
            **style,
        )


def plot_graph_3d(graph: TopoGraph, out: str | Path) -> Path:
    """Write a PNG of the graph in 3D (nodes coloured by kind, edges), for multi-storey maps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(7, 6), dpi=110)
    ax = fig.add_subplot(projection="3d")
    pos = graph.positions
    for e in graph.edges:
        a, b = pos[e.source], pos[e.target]
        ax.plot([a[0], b[0]], [a[1], b[1]], [a[2], b[2]], color="#555555", lw=1.0)
    _scatter_kinds(ax, graph, dims=3, s=30, linewidths=0.5, depthshade=False)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(f"{graph.n_macro} macro / {graph.n_micro} micro nodes, {len(graph.edges)} edges")
    ax.legend(loc="upper left", fontsize=8)
    return save_png(fig, out)
