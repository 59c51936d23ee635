"""The topological graph (docs/graph-format.md): macro nodes (places) holding micro nodes
(views), and undirected edges between macro nodes.

Micro ids are global and contiguous (0..N-1) so that a backend's score vector indexes them
directly; ``graph.macro_of[micro]`` maps a micro node back to its macro node.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from topocli.core.errors import GraphError

MACRO_KINDS = frozenset({"end", "corner", "branch", "waypoint", "region", "cell", "keyframe"})
EDGE_KINDS = frozenset({"free-line", "odometry", "adjacent"})
VIEW_MODALITIES = ("rgb", "depth", "semantics")


@dataclass(frozen=True)
class MicroNode:
    """One view of a place: a heading ``yaw`` (radians) and the files captured there."""

    id: int
    macro: int
    yaw: float
    image: str | None = None
    depth: str | None = None
    semantics: str | None = None

    def path_of(self, modality: str) -> str | None:
        return {"rgb": self.image, "depth": self.depth, "semantics": self.semantics}[modality]


@dataclass
class MacroNode:
    """A place: ``position`` [x, y, z] in metres, a ``kind`` and its views (micro nodes)."""

    id: int
    position: tuple[float, float, float]
    kind: str
    views: list[MicroNode] = field(default_factory=list)


@dataclass(frozen=True)
class Edge:
    """Undirected adjacency between two macro nodes, ``length`` in metres."""

    source: int
    target: int
    length: float
    kind: str = "free-line"
    # Optional: the micro node of each end that faces the other (source's, target's) — the
    # thesis's "starting node" of a region-graph connection (§2.4), so a planner knows
    # which way to turn before it leaves.
    views: tuple[int, int] | None = None


class TopoGraph:
    """A validated topological graph.

    Construction checks structure (ids, kinds, edges); :func:`topocli.graph.load_graph` also
    checks the files on disk. ``root`` is the graph directory that view paths are relative to.
    """

    def __init__(
        self,
        macro_nodes: Sequence[MacroNode],
        edges: Sequence[Edge],
        meta: dict[str, Any] | None = None,
        root: str | Path | None = None,
        source: str = "<graph>",
    ):
        self.macro_nodes = list(macro_nodes)
        self.edges = list(edges)
        self.meta = dict(meta or {})
        self.root = Path(root) if root is not None else None
        self.source = source
        self.build_timings: dict[str, float] = {}  # seconds per builder stage (not saved)
        self._validate()
        self.micro_nodes: list[MicroNode] = [v for m in self.macro_nodes for v in m.views]
        self.micro_nodes.sort(key=lambda v: v.id)
        self.macro_of = np.array([v.macro for v in self.micro_nodes], dtype=np.int64)
        self.micro_yaw = np.array([v.yaw for v in self.micro_nodes], dtype=np.float64)
        self.positions = np.array([m.position for m in self.macro_nodes], dtype=np.float64).reshape(
            -1, 3
        )

    # -- validation -------------------------------------------------------------------------
    def _fail(self, problem: str) -> None:
        raise GraphError(f"{self.source}: {problem}")

    def _validate(self) -> None:
        if not self.macro_nodes:
            self._fail("graph has no macro nodes")
        ids = [m.id for m in self.macro_nodes]
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            self._fail(f"duplicate macro node id {dup[0]}")
        if sorted(ids) != list(range(len(ids))):
            self._fail(f"macro node ids must be contiguous 0..{len(ids) - 1}")
        self.macro_nodes.sort(key=lambda m: m.id)
        micro_ids: list[int] = []
        for m in self.macro_nodes:
            if m.kind not in MACRO_KINDS:
                self._fail(
                    f"macro node {m.id}: unknown kind {m.kind!r} (one of {sorted(MACRO_KINDS)})"
                )
            if len(m.position) != 3 or not np.all(np.isfinite(m.position)):
                self._fail(f"macro node {m.id}: position must be 3 finite numbers")
            if not m.views:
                self._fail(f"macro node {m.id} has no views (micro nodes)")
            for v in m.views:
                if v.macro != m.id:
                    self._fail(
                        f"micro node {v.id} is listed under macro node {m.id} but says {v.macro}"
                    )
                if not np.isfinite(v.yaw):
                    self._fail(f"micro node {v.id}: yaw must be finite")
                micro_ids.append(v.id)
        if len(set(micro_ids)) != len(micro_ids):
            dup = sorted({i for i in micro_ids if micro_ids.count(i) > 1})
            self._fail(f"duplicate micro node id {dup[0]}")
        if sorted(micro_ids) != list(range(len(micro_ids))):
            self._fail(f"micro node ids must be global and contiguous 0..{len(micro_ids) - 1}")
        seen: set[tuple[int, int]] = set()
        n = len(self.macro_nodes)
        for e in self.edges:
            for end in (e.source, e.target):
                if not (0 <= end < n):
                    self._fail(f"edge {e.source}-{e.target} refers to missing macro node {end}")
            if e.source == e.target:
                self._fail(f"edge {e.source}-{e.target} is a self-loop")
            key = (min(e.source, e.target), max(e.source, e.target))
            if key in seen:
                self._fail(f"duplicate edge {key[0]}-{key[1]}")
            seen.add(key)
            if e.kind not in EDGE_KINDS:
                self._fail(f"edge {e.source}-{e.target}: unknown kind {e.kind!r}")
            if not (np.isfinite(e.length) and e.length >= 0):
                self._fail(f"edge {e.source}-{e.target}: length must be a finite number >= 0")
            if e.views is not None:
                for end, v in zip((e.source, e.target), e.views, strict=True):
                    if v not in {m.id for m in self.macro_nodes[end].views}:
                        self._fail(
                            f"edge {e.source}-{e.target}: view {v} is not a micro node of {end}"
                        )

    # -- structure --------------------------------------------------------------------------
    @property
    def n_macro(self) -> int:
        return len(self.macro_nodes)

    @property
    def n_micro(self) -> int:
        return len(self.micro_nodes)

    @functools.cached_property
    def adjacency(self):
        """Symmetric macro-node adjacency as a scipy CSR matrix of edge lengths."""
        from scipy.sparse import csr_matrix

        if not self.edges:
            return csr_matrix((self.n_macro, self.n_macro))
        src = np.array([e.source for e in self.edges] + [e.target for e in self.edges])
        dst = np.array([e.target for e in self.edges] + [e.source for e in self.edges])
        w = np.array([e.length for e in self.edges] * 2, dtype=np.float64)
        return csr_matrix((np.maximum(w, 1e-9), (src, dst)), shape=(self.n_macro, self.n_macro))

    @functools.cached_property
    def hop_distances(self) -> np.ndarray:
        """All-pairs hop counts between macro nodes (M × M float, ``inf`` when unreachable)."""
        from scipy.sparse.csgraph import shortest_path

        hops = shortest_path(self.adjacency, method="D", directed=False, unweighted=True)
        hops.setflags(write=False)
        return hops

    # Graphs up to this many macro nodes keep the all-pairs hop matrix (8 MB at 1 000); larger
    # ones answer hops_between by breadth-first search from the nodes asked about.
    DENSE_HOPS_MAX = 4096

    def hops_between(self, a: np.ndarray, b: np.ndarray, limit: int | None = None) -> np.ndarray:
        """Hop counts between macro nodes ``a`` and ``b`` (index arrays of one broadcast shape;
        ``inf`` when unreachable), without an M × M matrix on a large graph: one breadth-first
        search per distinct node of ``b``, 256 at a time (memory 256 × M). Callers bound the
        number of pairs (compare scores a block of frames at a time: runner.SCORE_BLOCK).

        ``limit``: counts above it are ``inf`` — all a "within k hops" metric needs; on a large
        graph each search then stops at ``limit`` hops, and ``limit`` 1 (every hop metric of
        docs/metrics.md) is a look-up in the adjacency, no search at all."""
        a, b = np.broadcast_arrays(np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64))
        if self.n_macro <= self.DENSE_HOPS_MAX:
            d = self.hop_distances[a, b]
            return d if limit is None else np.where(d <= limit, d, np.inf)
        if limit is not None and limit <= 1:
            out = np.full(a.shape, np.inf)
            if limit >= 1 and a.size:
                near = np.asarray(self.adjacency[a.ravel(), b.ravel()]).reshape(a.shape) != 0
                out[near] = 1.0
            if limit >= 0:
                out[a == b] = 0.0
            return out
        from scipy.sparse.csgraph import dijkstra

        targets, where = np.unique(b, return_inverse=True)
        where = where.reshape(b.shape)
        out = np.empty(a.shape, dtype=np.float64)
        for s in range(0, len(targets), 256):
            block = dijkstra(
                self.adjacency,
                directed=False,
                unweighted=True,
                indices=targets[s : s + 256],
                limit=np.inf if limit is None else limit,
            )
            sel = (where >= s) & (where < s + 256)
            out[sel] = block[where[sel] - s, a[sel]]
        return out

    def within_hops(self, macro: int, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(sorted ids of the macro nodes at most ``k`` hops from ``macro``, itself included;
        their hop counts from it)."""
        from scipy.sparse.csgraph import dijkstra

        d = dijkstra(self.adjacency, directed=False, unweighted=True, indices=[int(macro)], limit=k)
        ids = np.flatnonzero(d[0] <= k)
        return ids, d[0][ids].astype(np.int64)

    def subgraph(self, macros: np.ndarray) -> tuple[TopoGraph, np.ndarray]:
        """The graph induced by the macro nodes ``macros`` (sorted ids), renumbered from 0 in
        that order, and the original ids of its micro nodes (its micro id k is ``micro[k]``)."""
        macros = np.asarray(macros, dtype=np.int64)
        new_of = {int(m): k for k, m in enumerate(macros)}
        micro_new: dict[int, int] = {}
        nodes = []
        for k, m in enumerate(macros):
            node = self.macro_nodes[int(m)]
            views = []
            for v in node.views:
                micro_new[v.id] = len(micro_new)
                views.append(dataclasses.replace(v, id=micro_new[v.id], macro=k))
            nodes.append(dataclasses.replace(node, id=k, views=views))
        edges = [
            dataclasses.replace(
                e,
                source=new_of[e.source],
                target=new_of[e.target],
                views=None if e.views is None else tuple(micro_new[v] for v in e.views),
            )
            for e in self.edges
            if e.source in new_of and e.target in new_of
        ]
        sub = TopoGraph(nodes, edges, self.meta, self.root, f"{self.source} (subgraph)")
        return sub, np.array(sorted(micro_new, key=micro_new.get), dtype=np.int64)

    def neighbors(self, macro: int) -> np.ndarray:
        a = self.adjacency
        return np.sort(a.indices[a.indptr[macro] : a.indptr[macro + 1]])

    def to_networkx(self):
        """A ``networkx.Graph`` over macro nodes with position, kind, views and edge lengths."""
        import networkx as nx

        g = nx.Graph(**self.meta)
        for m in self.macro_nodes:
            g.add_node(
                m.id,
                position=tuple(m.position),
                kind=m.kind,
                micro_ids=[v.id for v in m.views],
                yaws=[v.yaw for v in m.views],
            )
        for e in self.edges:
            g.add_edge(e.source, e.target, length=e.length, kind=e.kind)
        return g

    # -- files ------------------------------------------------------------------------------
    @property
    def modalities(self) -> frozenset[str]:
        """Modalities that every micro node has a file for."""
        return frozenset(
            mod for mod in VIEW_MODALITIES if all(v.path_of(mod) for v in self.micro_nodes)
        )

    def view_path(self, micro: int, modality: str = "rgb") -> Path:
        rel = self.micro_nodes[micro].path_of(modality)
        if rel is None:
            raise GraphError(f"{self.source}: micro node {micro} has no {modality} file")
        if self.root is None:
            raise GraphError(f"{self.source}: graph has no directory to load images from")
        return self.root / rel

    def load_view(self, micro: int, modality: str = "rgb") -> np.ndarray:
        """Load one micro node's image (RGB uint8, depth float32 metres, semantics int32)."""
        from topocli.core.images import read_modality

        return read_modality(self.view_path(micro, modality), modality)

    def __repr__(self) -> str:
        return (
            f"TopoGraph({self.n_macro} macro nodes, {self.n_micro} micro nodes, "
            f"{len(self.edges)} edges, source={self.source!r})"
        )
