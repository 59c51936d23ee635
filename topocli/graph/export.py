"""Graph export to GraphML and networkx node-link JSON (for Gephi, yEd, networkx, d3)."""

from __future__ import annotations

import io
import json
from pathlib import Path

from topocli.core.storage import write_bytes_atomic, write_text_atomic
from topocli.graph.model import TopoGraph

EXPORT_FORMATS = ("graphml", "node-link")


def to_graphml_bytes(graph: TopoGraph) -> bytes:
    """GraphML with scalar attributes only (x, y, z, kind, n_views, micro_ids, yaws)."""
    import networkx as nx

    g = nx.Graph()
    for m in graph.macro_nodes:
        g.add_node(
            m.id,
            x=float(m.position[0]),
            y=float(m.position[1]),
            z=float(m.position[2]),
            kind=m.kind,
            n_views=len(m.views),
            micro_ids=" ".join(str(v.id) for v in m.views),
            yaws=" ".join(f"{v.yaw:.6f}" for v in m.views),
        )
    for e in graph.edges:
        g.add_edge(e.source, e.target, length=float(e.length), kind=e.kind)
    buf = io.BytesIO()
    nx.write_graphml(g, buf)
    return buf.getvalue()


def to_node_link(graph: TopoGraph) -> dict:
    import networkx as nx

    g = graph.to_networkx()
    return nx.node_link_data(g, edges="edges")


def export_graph(graph: TopoGraph, fmt: str, out: str | Path) -> Path:
    if fmt == "graphml":
        return write_bytes_atomic(out, to_graphml_bytes(graph))
    if fmt == "node-link":
        return write_text_atomic(out, json.dumps(to_node_link(graph), indent=2) + "\n")
    raise ValueError(f"unknown export format {fmt!r}")
