"""Graph building blocks shared by the graph localizers (GRNN, GOLN, ST-GLN).

A topological graph enters a network as fixed sparse operators over its micro nodes:

- :func:`neighbourhood_mean_scipy` — the averaging of the MAV paper's Node Model (Alg. 2): for micro
  node (i, j), the mean over itself and every micro node of every macro node adjacent to i;
- :func:`gcn_operator_scipy` — Kipf & Welling's D̃^{-1/2} (A + I) D̃^{-1/2} over the *macro* graph, lifted
  to micro nodes so that view (i, j) exchanges state with the view of each neighbour macro node
  that looks the same way (nearest yaw): one GCN shared across the views;
- :func:`micro_adjacency_scipy` and :func:`scaled_laplacian_scipy` — the micro-node graph of GOLN's message
  passing and ST-GLN's Chebyshev filters (views of one place connected, plus the nearest-heading
  view of each adjacent place);
- :class:`GraphBatch` — several graphs as one block-diagonal graph (no padding), with the segment
  bookkeeping that per-graph means and per-graph softmaxes need.

Operators are scipy sparse matrices (:data:`OPERATORS`), handed to torch as ``sparse_csr``
tensors (:func:`sparse_to_torch`) once per batch of graphs; building them costs
O(edges × views²) once per graph.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy import sparse
from torch import nn

from topocli.graph.model import TopoGraph


def sparse_to_torch(m: sparse.spmatrix) -> torch.Tensor:
    """A scipy sparse matrix as a float32 sparse CSR tensor, its indices sorted."""
    m = sparse.csr_matrix(m, dtype=np.float32)
    m.sort_indices()
    with warnings.catch_warnings():  # "CSR support is in beta": spmm on CSR is what we need
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(
            torch.from_numpy(m.indptr.astype(np.int64)),
            torch.from_numpy(m.indices.astype(np.int64)),
            torch.from_numpy(m.data),
            size=m.shape,
            device="cpu",  # built on the CPU; GraphBatch.to moves a batch to its device
            check_invariants=False,
        )


def _macro_members(graph: TopoGraph) -> list[np.ndarray]:
    order = np.argsort(graph.macro_of, kind="stable")
    bounds = np.searchsorted(graph.macro_of[order], np.arange(graph.n_macro + 1))
    return [order[bounds[i] : bounds[i + 1]] for i in range(graph.n_macro)]


def neighbourhood_mean_scipy(graph: TopoGraph) -> sparse.csr_matrix:
    """N × N row-stochastic matrix: row (i, j) averages micro node (i, j) itself and every micro
    node of the macro nodes adjacent to i (the paper's N_i = X_V[z, :, :] for e_iz ∈ E)."""
    members = _macro_members(graph)
    rows, cols = [], []
    adj = graph.adjacency
    for i in range(graph.n_macro):
        nb = adj.indices[adj.indptr[i] : adj.indptr[i + 1]]
        others = np.concatenate([members[z] for z in nb]) if len(nb) else np.zeros(0, np.int64)
        for a in members[i]:
            cs = np.concatenate([[a], others])
            rows.append(np.full(len(cs), a))
            cols.append(cs)
    r, c = np.concatenate(rows), np.concatenate(cols)
    m = sparse.csr_matrix((np.ones(len(r), np.float32), (r, c)), shape=(graph.n_micro,) * 2)
    return sparse.diags(1.0 / np.asarray(m.sum(axis=1)).ravel()) @ m


def _lift(graph: TopoGraph, macro: sparse.csr_matrix, same_place: str) -> sparse.csr_matrix:
    """Lift an M × M macro matrix to micro nodes: entry ((i, a), (z, b)) = macro[i, z] where b is
    the view of z whose yaw is closest to a's. For z = i, ``same_place`` says which views: "self"
    (a itself) or "others" (every other view of i, the views of one place being all related)."""
    if same_place not in ("self", "others"):
        raise ValueError(f"same_place must be 'self' or 'others', not {same_place!r}")
    members = _macro_members(graph)
    yaw = graph.micro_yaw
    rows, cols, vals = [], [], []
    for i in range(graph.n_macro):
        for p in range(macro.indptr[i], macro.indptr[i + 1]):
            z, w = macro.indices[p], macro.data[p]
            src, dst = members[i], members[z]
            if z != i:  # wrapped angular difference, nearest heading of z for each view of i
                diff = np.abs(np.angle(np.exp(1j * (yaw[src, None] - yaw[None, dst]))))
                r, c = src, dst[np.argmin(diff, axis=1)]
            elif same_place == "self":
                r, c = src, src
            else:
                r, c = np.repeat(src, len(src)), np.tile(src, len(src))
                r, c = r[r != c], c[r != c]
            rows.append(r)
            cols.append(c)
            vals.append(np.full(len(r), w, np.float32))
    if not rows:
        return sparse.csr_matrix((graph.n_micro,) * 2, dtype=np.float32)
    return sparse.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(graph.n_micro,) * 2,
    )


def _self_looped(graph: TopoGraph) -> sparse.spmatrix:
    """Binary macro adjacency A + I."""
    return (graph.adjacency > 0).astype(np.float32) + sparse.eye(graph.n_macro, dtype=np.float32)


def _gcn_macro(graph: TopoGraph) -> sparse.csr_matrix:
    """The macro GCN operator Â = D̃^{-1/2}(A + I)D̃^{-1/2} (Kipf & Welling), M × M."""
    a = _self_looped(graph)
    d = 1.0 / np.sqrt(np.asarray(a.sum(axis=1)).ravel())
    return sparse.csr_matrix(sparse.diags(d) @ a @ sparse.diags(d))


def gcn_operator_scipy(graph: TopoGraph) -> sparse.csr_matrix:
    """N × N lift of the macro GCN operator Â = D̃^{-1/2}(A + I)D̃^{-1/2}: entry ((i, a), (z, b))
    = Â[i, z] where b is the view of z whose yaw is closest to a's (a itself when z = i)."""
    return _lift(graph, _gcn_macro(graph), "self")


def gcn_place_operator_scipy(graph: TopoGraph) -> sparse.csr_matrix:
    """N × N lift of Â in which the views of a place share their state: entry ((i, a), (z, b))
    = Â[i, z] / |views of z| for *every* view b of z (z = i included), so each view receives
    the mean state of every view of itself and of each adjacent place. The alternative reading
    of the paper's Z ∈ R^{M×4×512} to :func:`gcn_operator_scipy`'s, where state
    moves only between views of the same heading."""
    a_hat = _gcn_macro(graph)
    members = _macro_members(graph)
    rows, cols, vals = [], [], []
    for i in range(graph.n_macro):
        for p in range(a_hat.indptr[i], a_hat.indptr[i + 1]):
            z, w = a_hat.indices[p], a_hat.data[p]
            src, dst = members[i], members[z]
            rows.append(np.repeat(src, len(dst)))
            cols.append(np.tile(dst, len(src)))
            vals.append(np.full(len(src) * len(dst), w / max(len(dst), 1), np.float32))
    return sparse.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(graph.n_micro,) * 2,
    )


def micro_adjacency_scipy(graph: TopoGraph) -> sparse.csr_matrix:
    """Binary symmetric N × N micro-node graph: the views of one place are all connected, and a
    view connects to the nearest-heading view of every adjacent place (both directions). The
    graph of GOLN's message passing and ST-GLN's Chebyshev filters."""
    m = _lift(graph, sparse.csr_matrix(_self_looped(graph)), "others")
    m = ((m + m.T) > 0).astype(np.float32)
    return sparse.csr_matrix(m)


def scaled_laplacian_scipy(graph: TopoGraph) -> sparse.csr_matrix:
    """Chebyshev's rescaled Laplacian L̃ = 2L/λ_max − I of the micro adjacency, with the symmetric
    normalised L = I − D^{-1/2} A D^{-1/2} and λ_max = 2 (Defferrard et al.'s usual bound, as in
    Seo et al.'s GCRN): L̃ = −D^{-1/2} A D^{-1/2}. Isolated nodes get a zero row."""
    a = micro_adjacency_scipy(graph)
    deg = np.asarray(a.sum(axis=1)).ravel()
    d = np.where(deg > 0, 1.0 / np.sqrt(np.maximum(deg, 1e-12)), 0.0).astype(np.float32)
    return sparse.csr_matrix(-(sparse.diags(d) @ a @ sparse.diags(d)))


OPERATORS = {
    "mean": neighbourhood_mean_scipy,
    "gcn": gcn_operator_scipy,
    "gcn_place": gcn_place_operator_scipy,
    "adj": micro_adjacency_scipy,
    "cheb": scaled_laplacian_scipy,
}


def segment_mean(x: torch.Tensor, segment: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """len(counts) × D mean of the rows of x that share a segment index (counts: rows each)."""
    out = torch.zeros(len(counts), x.shape[1], dtype=x.dtype, device=x.device)
    out = out.index_add_(0, segment, x)
    return out / counts[:, None]


@dataclass
class GraphBatch:
    """Graphs stacked block-diagonally: node features are concatenated along dim 0.

    ``ops`` names the operators to build (:data:`OPERATORS`): GRNN uses ``mean`` and ``gcn``,
    GOLN ``adj`` (its edges), ST-GLN ``cheb``; the ones not asked for are ``None``."""

    mean_op: torch.Tensor | None  # sparse N × N, block diagonal
    gcn_op: torch.Tensor | None  # sparse N × N, block diagonal
    segment: torch.Tensor  # N, graph index of each micro node
    offsets: np.ndarray  # G + 1 start rows
    macro_of: np.ndarray  # N, macro id within its own graph
    adj_op: torch.Tensor | None = None  # sparse binary micro adjacency
    cheb_op: torch.Tensor | None = None  # sparse rescaled Laplacian L̃
    position: torch.Tensor | None = None  # N × 3 position of each micro node's place [m]
    yaw: torch.Tensor | None = None  # N heading of each micro node [rad]
    memo: dict = field(default_factory=dict, repr=False, compare=False)  # see memoized()

    @property
    def n_graphs(self) -> int:
        return len(self.offsets) - 1

    @property
    def n_nodes(self) -> int:
        return int(self.offsets[-1])

    @classmethod
    def of(
        cls,
        graphs: list[TopoGraph],
        cache: dict | None = None,
        ops: tuple[str, ...] = ("mean", "gcn"),
    ) -> GraphBatch:
        """``cache`` (keyed by ``(id(graph), op)``) keeps each graph's scipy operators between
        calls."""
        cache = {} if cache is None else cache
        built: dict[str, list] = {op: [] for op in ops}
        for g in graphs:
            for op in ops:
                if (id(g), op) not in cache:
                    cache[(id(g), op)] = OPERATORS[op](g)
                built[op].append(cache[(id(g), op)])
        sizes = [g.n_micro for g in graphs]
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        segment = torch.from_numpy(np.repeat(np.arange(len(graphs)), sizes))
        stacked = {
            op: sparse_to_torch(sparse.block_diag(m, format="csr")) for op, m in built.items()
        }
        position = torch.from_numpy(
            np.concatenate([g.positions[g.macro_of] for g in graphs]).astype(np.float32)
        )
        yaw = torch.from_numpy(np.concatenate([g.micro_yaw for g in graphs]).astype(np.float32))
        return cls(
            stacked.get("mean"),
            stacked.get("gcn", stacked.get("gcn_place")),  # the temporal GCN's, either lift
            segment,
            offsets,
            np.concatenate([g.macro_of for g in graphs]),
            stacked.get("adj"),
            stacked.get("cheb"),
            position,
            yaw,
        )

    def to(self, device: str | torch.device) -> GraphBatch:
        """The batch with its operators and per-node tensors on ``device`` (itself when they
        are there already)."""
        device = torch.device(device)
        if self.segment.device == device:
            return self

        def move(t):
            return None if t is None else t.to(device)

        return GraphBatch(
            move(self.mean_op),
            move(self.gcn_op),
            move(self.segment),
            self.offsets,
            self.macro_of,
            move(self.adj_op),
            move(self.cheb_op),
            move(self.position),
            move(self.yaw),
        )

    def segment_mean(self, x: torch.Tensor) -> torch.Tensor:
        """G × D mean of each graph's rows."""
        counts = torch.from_numpy(np.diff(self.offsets)).to(x.device, x.dtype)
        return segment_mean(x, self.segment, counts)

    def memoized(self, key: str, build):
        """``build()`` once per batch: derived structure that depends only on the graphs (not
        on features or weights), reused by every training window over this batch."""
        if key not in self.memo:
            self.memo[key] = build()
        return self.memo[key]

    def broadcast(self, g: torch.Tensor) -> torch.Tensor:
        """G × D per-graph rows → N × D (each node gets its graph's row)."""
        return g[self.segment]

    def log_softmax(self, logits: torch.Tensor) -> torch.Tensor:
        """Log-softmax of N node logits within each graph (softmax over that graph's nodes)."""
        big = torch.full((self.n_graphs,), -torch.inf, dtype=logits.dtype, device=logits.device)
        big = big.scatter_reduce(0, self.segment, logits.detach(), reduce="amax")
        shifted = logits - big[self.segment]
        denom = torch.zeros(self.n_graphs, dtype=logits.dtype, device=logits.device).index_add_(
            0, self.segment, shifted.exp()
        )
        return shifted - denom.log()[self.segment]


class MLP(nn.Sequential):
    """Linear → ReLU → Dropout → Linear: the MAV paper's Φ blocks (§III-C2)."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int, dropout: float = 0.2):
        super().__init__(
            nn.Linear(d_in, d_hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(d_hidden, d_out)
        )
