"""graph.json reading and writing with full validation (docs/graph-format.md).

A graph on disk is a directory holding ``graph.json``; every view path is relative to that
directory and must stay inside it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from topocli.core.errors import GraphError
from topocli.core.storage import read_json, write_json_atomic
from topocli.graph.model import VIEW_MODALITIES, Edge, MacroNode, MicroNode, TopoGraph

GRAPH_SCHEMA = "topocli.graph/1"
_VIEW_KEYS = {"rgb": "image", "depth": "depth", "semantics": "semantics"}


def resolve_inside(root: Path, rel: str, source: str, what: str) -> Path:
    """``root / rel``, refusing absolute paths and paths that escape ``root``."""
    if not isinstance(rel, str) or not rel:
        raise GraphError(f"{source}: {what} must be a non-empty relative path")
    p = Path(rel)
    if p.is_absolute():
        raise GraphError(f"{source}: {what} {rel!r} is absolute; paths must be relative")
    full = (root / p).resolve()
    try:
        full.relative_to(root.resolve())
    except ValueError:
        raise GraphError(f"{source}: {what} {rel!r} escapes the graph directory") from None
    return full


def _need(obj: dict, key: str, typ, source: str, where: str):
    if key not in obj:
        raise GraphError(f"{source}: {where} lacks {key!r}")
    val = obj[key]
    if typ is float and isinstance(val, int) and not isinstance(val, bool):
        val = float(val)
    if not isinstance(val, typ) or isinstance(val, bool):
        raise GraphError(f"{source}: {where}.{key} must be {getattr(typ, '__name__', typ)}")
    return val


def graph_from_dict(
    doc: Any, root: Path | None, source: str, check_files: bool = True
) -> TopoGraph:
    if not isinstance(doc, dict):
        raise GraphError(f"{source}: top level must be a JSON object")
    schema = doc.get("schema")
    if schema != GRAPH_SCHEMA:
        raise GraphError(
            f"{source}: unsupported schema {schema!r} (expected {GRAPH_SCHEMA!r})",
            hint="re-create the graph with this version of topocli (topocli build-graph)",
        )
    macros_doc = _need(doc, "macro_nodes", list, source, "graph")
    edges_doc = doc.get("edges", [])
    if not isinstance(edges_doc, list):
        raise GraphError(f"{source}: graph.edges must be a list")
    macros = []
    for k, m in enumerate(macros_doc):
        where = f"macro_nodes[{k}]"
        if not isinstance(m, dict):
            raise GraphError(f"{source}: {where} must be an object")
        mid = _need(m, "id", int, source, where)
        pos = _need(m, "position", list, source, where)
        if len(pos) != 3 or not all(
            isinstance(c, int | float) and not isinstance(c, bool) for c in pos
        ):
            raise GraphError(f"{source}: {where}.position must be [x, y, z] numbers")
        kind = _need(m, "kind", str, source, where)
        views = []
        for j, v in enumerate(_need(m, "views", list, source, where)):
            vw = f"{where}.views[{j}]"
            if not isinstance(v, dict):
                raise GraphError(f"{source}: {vw} must be an object")
            paths = {}
            for mod, key in _VIEW_KEYS.items():
                rel = v.get(key)
                if rel is None:
                    continue
                if root is not None:
                    full = resolve_inside(root, rel, source, f"{vw}.{key}")
                    if check_files and not full.is_file():
                        raise GraphError(f"{source}: {vw}.{key} file {rel!r} does not exist")
                paths[mod] = rel
            views.append(
                MicroNode(
                    id=_need(v, "id", int, source, vw),
                    macro=mid,
                    yaw=_need(v, "yaw", float, source, vw),
                    image=paths.get("rgb"),
                    depth=paths.get("depth"),
                    semantics=paths.get("semantics"),
                )
            )
        macros.append(
            MacroNode(id=mid, position=tuple(float(c) for c in pos), kind=kind, views=views)
        )
    edges = []
    for k, e in enumerate(edges_doc):
        where = f"edges[{k}]"
        if not isinstance(e, dict):
            raise GraphError(f"{source}: {where} must be an object")
        edges.append(
            Edge(
                source=_need(e, "source", int, source, where),
                target=_need(e, "target", int, source, where),
                length=_need(e, "length", float, source, where),
                kind=_need(e, "kind", str, source, where) if "kind" in e else "free-line",
                views=_edge_views(e, source, where),
            )
        )
    meta = doc.get("meta", {})
    if not isinstance(meta, dict):
        raise GraphError(f"{source}: graph.meta must be an object")
    return TopoGraph(macros, edges, meta=meta, root=root, source=source)


def load_graph(path: str | Path, check_files: bool = True) -> TopoGraph:
    """Load and validate a graph directory (or its ``graph.json``)."""
    path = Path(path)
    gfile = path if path.suffix == ".json" else path / "graph.json"
    if not gfile.is_file():
        raise GraphError(
            f"{gfile}: graph.json not found", hint="build one with `topocli build-graph`"
        )
    doc = read_json(gfile, GraphError, "graph.json")
    return graph_from_dict(doc, gfile.parent, str(gfile), check_files=check_files)


def graph_to_dict(graph: TopoGraph) -> dict[str, Any]:
    macros = []
    for m in graph.macro_nodes:
        views = []
        for v in m.views:
            d: dict[str, Any] = {"id": v.id, "yaw": float(v.yaw)}
            for mod in VIEW_MODALITIES:
                rel = v.path_of(mod)
                if rel is not None:
                    d[_VIEW_KEYS[mod]] = rel
            views.append(d)
        macros.append(
            {"id": m.id, "position": [float(c) for c in m.position], "kind": m.kind, "views": views}
        )
    return {
        "schema": GRAPH_SCHEMA,
        "units": "m",
        "meta": graph.meta,
        "macro_nodes": macros,
        "edges": [
            {
                "source": e.source,
                "target": e.target,
                "length": float(e.length),
                "kind": e.kind,
                **({"views": list(e.views)} if e.views is not None else {}),
            }
            for e in graph.edges
        ],
    }


def _edge_views(e: dict, source: str, where: str) -> tuple[int, int] | None:
    if "views" not in e:
        return None
    v = e["views"]
    if not (isinstance(v, list) and len(v) == 2 and all(type(x) is int for x in v)):
        raise GraphError(f"{source}: {where}.views must be two micro node ids [source's, target's]")
    return (v[0], v[1])


def save_graph(graph: TopoGraph, directory: str | Path) -> Path:
    """Write ``graph.json`` atomically into ``directory`` (images are expected there already)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    return write_json_atomic(directory / "graph.json", graph_to_dict(graph))
