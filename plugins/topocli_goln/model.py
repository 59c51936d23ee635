"""Graph-network blocks in the style of Battaglia et al. 2018 ("Relational inductive biases, deep
learning, and graph networks", Alg. 1): an edge update, a node update and a global update.

For a graph with node attributes V, directed edges k (receiver r_k, sender s_k) with attributes
e_k and a global attribute u:

    e'_k = φ^e([e_k; v_{r_k}; v_{s_k}; u])
    ē'_i = ρ^{e→v}({e'_k : r_k = i})              (mean over incoming edges)
    v'_i = φ^v([ē'_i; v_i; u])
    u'   = φ^u([ρ^{e→u}(E'); ρ^{v→u}(V'); u])     (means over the graph's edges and nodes)

Every φ is the shared :class:`~topocli.methods.layers.graph.MLP` (Linear → ReLU → Dropout → Linear). The
first layer of φ^e and φ^v is applied to each *input* before the gather (W [e; v_r; v_s; u] =
W_e e + (W_r V)[r] + (W_s V)[s] + W_u u), so an edge costs one hidden-size addition instead of a
4·latent × hidden product, and the terms that do not change from frame to frame can be computed
once (:meth:`GNBlock.precompute`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy import sparse
from torch import nn

from topocli.methods.layers.graph import MLP, GraphBatch, segment_mean, sparse_to_torch


@dataclass
class EdgeSet:
    """The directed edges of a batch's ``adj_op`` with their bookkeeping."""

    recv: torch.Tensor  # E receiver index (ascending)
    send: torch.Tensor  # E sender index
    to_node_mean: torch.Tensor  # sparse N × E: mean over each node's incoming edges
    segment: torch.Tensor  # E graph index of each edge
    counts: torch.Tensor  # G edges per graph (at least 1, so a graph without edges means 0)

    @classmethod
    def of(cls, batch: GraphBatch) -> EdgeSet:
        if batch.adj_op is None:
            raise ValueError("EdgeSet needs a GraphBatch built with the 'adj' operator")
        device = batch.adj_op.device  # built on the CPU, then moved where the batch is
        crow = batch.adj_op.crow_indices().cpu().numpy()
        send = batch.adj_op.col_indices().cpu().numpy()
        deg = np.diff(crow)
        recv = np.repeat(np.arange(len(deg)), deg)
        n, e = len(deg), len(send)
        w = (1.0 / np.maximum(deg, 1))[recv].astype(np.float32)
        mean = sparse.csr_matrix((w, (recv, np.arange(e))), shape=(n, e))
        seg = batch.segment.cpu().numpy()[recv]
        counts = np.maximum(np.bincount(seg, minlength=batch.n_graphs), 1).astype(np.float32)
        return cls(
            torch.from_numpy(recv.astype(np.int64)).to(device),
            torch.from_numpy(send.astype(np.int64)).to(device),
            sparse_to_torch(mean).to(device),
            torch.from_numpy(seg.astype(np.int64)).to(device),
            torch.from_numpy(counts).to(device),
        )

    def segment_mean(self, e: torch.Tensor) -> torch.Tensor:
        """G × D mean of each graph's edge rows."""
        return segment_mean(e, self.segment, self.counts)


EDGE_FEATURES = 7


def edge_geometry(batch: GraphBatch, edges: EdgeSet) -> torch.Tensor:
    """E × 7 edge attributes: the sender's place in the receiver view's frame (forward, left, up
    in metres), their distance, cos and sin of the heading difference, and 1 for two views of
    the same place. Invariant to moving or rotating the whole map."""
    p, yaw = batch.position, batch.yaw
    d = p[edges.send] - p[edges.recv]
    c, s = torch.cos(yaw[edges.recv]), torch.sin(yaw[edges.recv])
    fwd = d[:, 0] * c + d[:, 1] * s
    left = -d[:, 0] * s + d[:, 1] * c
    dyaw = yaw[edges.send] - yaw[edges.recv]
    same = (torch.linalg.norm(d[:, :2], dim=1) < 1e-6).to(d.dtype)
    return torch.stack(
        [fwd, left, d[:, 2], torch.linalg.norm(d, dim=1), torch.cos(dyaw), torch.sin(dyaw), same],
        dim=1,
    )


class GNBlock(nn.Module):
    """One full graph-network block (edge, node and global updates) on latent size ``d``."""

    def __init__(self, d: int, hidden: int, dropout: float = 0.2):
        super().__init__()
        self.phi_e = MLP(4 * d, hidden, d, dropout)
        self.phi_v = MLP(3 * d, hidden, d, dropout)
        self.phi_u = MLP(3 * d, hidden, d, dropout)
        self.d = d

    def _split(self, mlp: MLP) -> list[torch.Tensor]:
        return list(mlp[0].weight.split(self.d, dim=1))

    def precompute(self, v: torch.Tensor, e: torch.Tensor, edges: EdgeSet) -> dict:
        """The u-independent pre-activations of φ^e (E × hidden) and φ^v's node term (N × hidden)."""
        we, wr, ws, _ = self._split(self.phi_e)
        pe = torch.addmm(self.phi_e[0].bias, e, we.T)
        pe = pe + (v @ wr.T)[edges.recv] + (v @ ws.T)[edges.send]
        _, wv, _ = self._split(self.phi_v)
        pv = torch.addmm(self.phi_v[0].bias, v, wv.T)
        return {"edge": pe, "node": pv}

    def forward(
        self,
        v: torch.Tensor,
        e: torch.Tensor,
        u: torch.Tensor,
        batch: GraphBatch,
        edges: EdgeSet,
        pre: dict | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(V', E', u'), each with a residual connection (encode-process-decode style)."""
        pre = pre if pre is not None else self.precompute(v, e, edges)
        wu_e = self._split(self.phi_e)[3]
        h = pre["edge"] + (u @ wu_e.T)[edges.segment]
        e1 = self.phi_e[3](self.phi_e[2](self.phi_e[1](h)))
        agg = torch.sparse.mm(edges.to_node_mean, e1)
        wa, _, wu_v = self._split(self.phi_v)
        h = pre["node"] + agg @ wa.T + batch.broadcast(u @ wu_v.T)
        v1 = self.phi_v[3](self.phi_v[2](self.phi_v[1](h)))
        g = torch.cat(
            [edges.segment_mean(e1), batch.segment_mean(v1), u],
            dim=1,
        )
        u1 = self.phi_u(g)
        return v + v1, e + e1, u + u1
