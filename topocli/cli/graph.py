"""``topocli graph validate|show|plot|export``."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import click
import numpy as np
from rich.table import Table

from topocli.cli.console import out
from topocli.graph.export import EXPORT_FORMATS, export_graph
from topocli.graph.io import load_graph


@click.group("graph")
def graph_group() -> None:
    """Inspect a topological graph (a directory with graph.json)."""


@graph_group.command("validate")
@click.argument("path", type=click.Path(path_type=Path))
def validate_cmd(path: Path) -> None:
    """Check schema, ids, edges and files; exit 2 with the first problem."""
    g = load_graph(path)
    out.print(
        f"ok: {g.source}: {g.n_macro} macro nodes, {g.n_micro} micro nodes, {len(g.edges)} edges"
    )


def graph_summary(g) -> dict:
    import networkx as nx

    nxg = g.to_networkx()
    comps = list(nx.connected_components(nxg))
    largest = nxg.subgraph(max(comps, key=len))
    degrees = np.array([d for _, d in nxg.degree()])
    lengths = np.array([e.length for e in g.edges]) if g.edges else np.zeros(1)
    return {
        "macro nodes": g.n_macro,
        "micro nodes": g.n_micro,
        "views per macro node": ", ".join(
            f"{k}×{v}" for k, v in sorted(Counter(len(m.views) for m in g.macro_nodes).items())
        ),
        "edges": len(g.edges),
        "kinds": ", ".join(
            f"{k} {v}" for k, v in sorted(Counter(m.kind for m in g.macro_nodes).items())
        ),
        "edge kinds": ", ".join(
            f"{k} {v}" for k, v in sorted(Counter(e.kind for e in g.edges).items())
        )
        or "—",
        "degree min/mean/max": f"{degrees.min()} / {degrees.mean():.2f} / {degrees.max()}",
        "edge length min/mean/max [m]": f"{lengths.min():.2f} / {lengths.mean():.2f} / {lengths.max():.2f}",
        "connected components": len(comps),
        "hop diameter (largest component)": nx.diameter(largest) if len(largest) > 1 else 0,
        "modalities": ", ".join(sorted(g.modalities)) or "none",
        "extent x/y/z [m]": " / ".join(
            f"{lo:.1f}…{hi:.1f}"
            for lo, hi in zip(g.positions.min(0), g.positions.max(0), strict=True)
        ),
    }


@graph_group.command("show")
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--nodes", is_flag=True, help="Also list every macro node.")
def show_cmd(path: Path, nodes: bool) -> None:
    """Print a summary: counts, kinds, degrees, components, modalities, meta."""
    g = load_graph(path)
    t = Table(title=str(g.source), title_justify="left", show_header=False)
    t.add_column("property", style="bold")
    t.add_column("value")
    for k, v in graph_summary(g).items():
        t.add_row(k, str(v))
    for k, v in g.meta.items():
        t.add_row(f"meta.{k}", str(v))
    out.print(t)
    if nodes:
        nt = Table(title="macro nodes", title_justify="left")
        for col in ("id", "kind", "x", "y", "z", "micro ids", "yaw [deg]", "neighbours"):
            nt.add_column(col)
        for m in g.macro_nodes:
            nt.add_row(
                str(m.id),
                m.kind,
                *(f"{c:.2f}" for c in m.position),
                " ".join(str(v.id) for v in m.views),
                " ".join(f"{np.degrees(v.yaw):.0f}" for v in m.views),
                " ".join(str(n) for n in g.neighbors(m.id)),
            )
        out.print(nt)


@graph_group.command("plot")
@click.argument("path", type=click.Path(path_type=Path))
@click.option(
    "--out", "out_path", type=click.Path(path_type=Path), required=True, help="PNG to write."
)
@click.option(
    "--occupancy",
    type=click.Path(path_type=Path),
    default=None,
    help="occupancy.npz underlay (default: the one beside the graph directory, if any).",
)
@click.option("--no-ids", is_flag=True, help="Do not print node ids.")
@click.option(
    "--3d", "view_3d", is_flag=True, help="A 3D view (for voxel graphs) instead of top-down."
)
def plot_cmd(
    path: Path, out_path: Path, occupancy: Path | None, no_ids: bool, view_3d: bool
) -> None:
    """Write a top-down PNG: nodes coloured by kind, edges, ids, optional occupancy."""
    from topocli.core.occupancy import load_occupancy
    from topocli.graph.plot import plot_graph

    g = load_graph(path, check_files=False)
    if occupancy is None:
        gdir = Path(g.source).parent
        # build-graph keeps the map in the graph directory; datasets keep it beside it.
        occupancy = next(
            (p for p in (gdir / "occupancy.npz", gdir.parent / "occupancy.npz") if p.is_file()),
            None,
        )
    occ = load_occupancy(occupancy) if occupancy else None
    if view_3d:
        from topocli.graph.plot import plot_graph_3d

        plot_graph_3d(g, out_path)
    else:
        plot_graph(g, out_path, occupancy=occ, show_ids=not no_ids)
    out.print(f"wrote {out_path}")


@graph_group.command("export")
@click.argument("path", type=click.Path(path_type=Path))
@click.option(
    "--format", "fmt", type=click.Choice(EXPORT_FORMATS), default="graphml", show_default=True
)
@click.option("--out", "out_path", type=click.Path(path_type=Path), required=True)
def export_cmd(path: Path, fmt: str, out_path: Path) -> None:
    """Export to GraphML or networkx node-link JSON."""
    g = load_graph(path, check_files=False)
    export_graph(g, fmt, out_path)
    out.print(f"wrote {out_path} ({fmt})")


COMMANDS = [graph_group]
