"""Graph building blocks shared by the graph localizers (GRNN, GOLN, ST-GLN).

A topological graph enters a network as fixed sparse operators over its micro nodes:

- :func:`neighbourhood_mean` — the averaging of the MAV paper's Node Model (Alg. 2): for micro
  node (i, j), the mean over itself and every micro node of every macro node adjacent to i;
- :func:`gcn_operator` — Kipf & Welling's D̃^{-1/2} (A + I) D̃^{-1/2} over the *macro* graph, lifted
  to micro nodes so that view (i, j) exchanges state with the view of each neighbour macro node
  that looks the same way (nearest yaw): one GCN shared across the views;
- :class:`GraphBatch` — several graphs as one block-diagonal graph (no padding), with the segment
  bookkeeping that per-graph means and per-graph softmaxes need.

Operators are ``torch.sparse_csr`` tensors; building them costs O(edges × views²) once per graph.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch
from scipy import sparse
from torch import nn

from topocli.graph.model import TopoGraph


def _to_torch(m: sparse.spmatrix) -> torch.Tensor:
    m = sparse.csr_matrix(m, dtype=np.float32)
    m.sort_indices()
    with warnings.catch_warnings():  # "CSR support is in beta": spmm on CSR is what we need
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(
            torch.from_numpy(m.indptr.astype(np.int64)),
            torch.from_numpy(m.indices.astype(np.int64)),
            torch.from_numpy(m.data),
            size=m.shape,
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


def gcn_operator_scipy(graph: TopoGraph) -> sparse.csr_matrix:
    """N × N lift of the macro GCN operator Â = D̃^{-1/2}(A + I)D̃^{-1/2}: entry ((i, a), (z, b))
    = Â[i, z] where b is the view of z whose yaw is closest to a's (a itself when z = i)."""
    a = (graph.adjacency > 0).astype(np.float32) + sparse.eye(graph.n_macro, dtype=np.float32)
    d = 1.0 / np.sqrt(np.asarray(a.sum(axis=1)).ravel())
    a_hat = sparse.csr_matrix(sparse.diags(d) @ a @ sparse.diags(d))
    members = _macro_members(graph)
    yaw = graph.micro_yaw
    rows, cols, vals = [], [], []
    for i in range(graph.n_macro):
        for p in range(a_hat.indptr[i], a_hat.indptr[i + 1]):
            z, w = a_hat.indices[p], a_hat.data[p]
            src, dst = members[i], members[z]
            if z == i:
                match = src
            else:  # wrapped angular difference, nearest heading of z for each view of i
                diff = np.abs(np.angle(np.exp(1j * (yaw[src, None] - yaw[None, dst]))))
                match = dst[np.argmin(diff, axis=1)]
            rows.append(src)
            cols.append(match)
            vals.append(np.full(len(src), w, np.float32))
    return sparse.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(graph.n_micro,) * 2,
    )


def neighbourhood_mean(graph: TopoGraph) -> torch.Tensor:
    return _to_torch(neighbourhood_mean_scipy(graph))


def gcn_operator(graph: TopoGraph) -> torch.Tensor:
    return _to_torch(gcn_operator_scipy(graph))


@dataclass
class GraphBatch:
    """Graphs stacked block-diagonally: node features are concatenated along dim 0."""

    mean_op: torch.Tensor  # sparse N × N, block diagonal
    gcn_op: torch.Tensor  # sparse N × N, block diagonal
    segment: torch.Tensor  # N, graph index of each micro node
    offsets: np.ndarray  # G + 1 start rows
    macro_of: np.ndarray  # N, macro id within its own graph

    @property
    def n_graphs(self) -> int:
        return len(self.offsets) - 1

    @classmethod
    def of(cls, graphs: list[TopoGraph], cache: dict | None = None) -> GraphBatch:
        """``cache`` (keyed by ``id(graph)``) keeps each graph's scipy operators between calls."""
        cache = {} if cache is None else cache
        means, gcns, sizes = [], [], []
        for g in graphs:
            if id(g) not in cache:
                cache[id(g)] = (neighbourhood_mean_scipy(g), gcn_operator_scipy(g))
            m, c = cache[id(g)]
            means.append(m)
            gcns.append(c)
            sizes.append(g.n_micro)
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        segment = torch.from_numpy(np.repeat(np.arange(len(graphs)), sizes))
        return cls(
            _to_torch(sparse.block_diag(means, format="csr")),
            _to_torch(sparse.block_diag(gcns, format="csr")),
            segment,
            offsets,
            np.concatenate([g.macro_of for g in graphs]),
        )

    def segment_mean(self, x: torch.Tensor) -> torch.Tensor:
        """G × D mean of each graph's rows."""
        out = torch.zeros(self.n_graphs, x.shape[1], dtype=x.dtype)
        out.index_add_(0, self.segment, x)
        counts = torch.from_numpy(np.diff(self.offsets)).to(x.dtype)
        return out / counts[:, None]

    def broadcast(self, g: torch.Tensor) -> torch.Tensor:
        """G × D per-graph rows → N × D (each node gets its graph's row)."""
        return g[self.segment]

    def log_softmax(self, logits: torch.Tensor) -> torch.Tensor:
        """Log-softmax of N node logits within each graph (softmax over that graph's nodes)."""
        big = torch.full((self.n_graphs,), -torch.inf, dtype=logits.dtype)
        big = big.scatter_reduce(0, self.segment, logits.detach(), reduce="amax")
        shifted = logits - big[self.segment]
        denom = torch.zeros(self.n_graphs, dtype=logits.dtype).index_add_(
            0, self.segment, shifted.exp()
        )
        return shifted - denom.log()[self.segment]


class MLP(nn.Sequential):
    """Linear → ReLU → Dropout → Linear: the MAV paper's Φ blocks (§III-C2)."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int, dropout: float = 0.2):
        super().__init__(
            nn.Linear(d_in, d_hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(d_hidden, d_out)
        )
