"""The GRNN network of Felicioni et al., "Vision-based Topological Localization for MAVs" §III-B:
spatial correlation (Alg. 1–3), temporal correlation (Eq. 2) and node prediction (Eq. 3), over
block-diagonal graph batches.

Sizes follow §III-C2: every Φ is Linear → ReLU → Dropout(0.2) → Linear with a 512-unit hidden
layer; Φ^v outputs ``phi_v_out`` (the paper says 256 in §III-B2 and 128 in §III-C2; we take
256 because it is the size that makes Φ^{v,u}'s stated input ℝ^{1280} = 512 + 256 + 512 add
up); Φ^{v,u} and Φ^u output 512; the temporal GCN is one 512 → 512 layer. The two Node Model
calls of Alg. 1 have their own weights (Battaglia-style blocks are not shared).

Shared by two backends (docs/architecture.md, 'Shared blocks': such blocks live in
``topocli/nn``, not in a plugin): ``grnn`` and ``goln``, whose paper row is this network
without MLF, TC and GC.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from topocli.methods.layers.graph import MLP, GraphBatch


class NodeModel(nn.Module):
    """Alg. 2: X' = Φ^{v,u}([X; mean over self and neighbour macro nodes of Φ^v(X); ρ^{u→v}(u)]).

    ``product``: the input also carries X ⊙ u (the experiment ``grnn:xu``: the network is
    handed the per-dimension agreement of node and frame instead of having to learn it from
    the concatenation). Not in the paper."""

    def __init__(self, d: int, hidden: int, phi_v_out: int, dropout: float, product=False):
        super().__init__()
        self.phi_v = MLP(d, hidden, phi_v_out, dropout)
        self.product = product
        self.phi_vu = MLP(d + phi_v_out + d + (d if product else 0), hidden, d, dropout)
        self.d, self.dv = d, phi_v_out

    def aggregate(self, x: torch.Tensor, batch: GraphBatch) -> torch.Tensor:
        return torch.sparse.mm(batch.mean_op, self.phi_v(x))

    def forward(self, x: torch.Tensor, u: torch.Tensor, batch: GraphBatch) -> torch.Tensor:
        agg = self.aggregate(x, batch)
        ub = batch.broadcast(u)
        parts = [x, agg, ub] + ([x * ub] if self.product else [])
        return self.phi_vu(torch.cat(parts, dim=1))

    def split_first_layer(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Φ^{v,u}'s first weight split over its concatenated inputs: (W_x, W_agg, W_u, b)."""
        lin = self.phi_vu[0]
        w = lin.weight
        a, b = self.d, self.d + self.dv
        return w[:, :a], w[:, a:b], w[:, b : b + self.d], lin.bias

    def product_weight(self) -> torch.Tensor | None:
        """The first layer's weight of the X ⊙ u input (None without ``product``)."""
        return self.phi_vu[0].weight[:, 2 * self.d + self.dv :] if self.product else None


class GlobalModel(nn.Module):
    """Alg. 3: u' = Φ^u([u; mean over the graph's nodes of X'])."""

    def __init__(self, d: int, hidden: int, dropout: float):
        super().__init__()
        self.phi_u = MLP(2 * d, hidden, d, dropout)

    def forward(self, x: torch.Tensor, u: torch.Tensor, batch: GraphBatch) -> torch.Tensor:
        return self.phi_u(torch.cat([u, batch.segment_mean(x)], dim=1))


class GRNN(nn.Module):
    def __init__(
        self,
        d: int = 512,
        hidden: int = 512,
        phi_v_out: int = 256,
        dropout: float = 0.2,
        temporal: bool = True,
        product: bool = False,
    ):
        super().__init__()
        self.node1 = NodeModel(d, hidden, phi_v_out, dropout, product)
        self.glob = GlobalModel(d, hidden, dropout)
        self.node2 = NodeModel(d, hidden, phi_v_out, dropout)
        self.temporal = temporal
        self.gcn = nn.Linear(d, d)  # GCN(Z) = Â Z W + b (Kipf & Welling), one layer
        self.out = nn.Linear(d, 1)  # Eq. (3): W Z + b per micro node, softmax over the graph

    def precompute(self, x: torch.Tensor, batch: GraphBatch) -> torch.Tensor:
        """The frame-independent part of the first Node Model: Φ^v(X), its aggregation, and the
        X and aggregate terms of Φ^{v,u}'s first layer (N × hidden). Computed once per sequence
        window in training and once per graph in inference."""
        wx, wa, _, b = self.node1.split_first_layer()
        return torch.addmm(b, x, wx.T) + self.node1.aggregate(x, batch) @ wa.T

    def spatial(
        self,
        x: torch.Tensor,
        u: torch.Tensor,
        batch: GraphBatch,
        pre: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Alg. 1 → X''. ``pre``: :meth:`precompute`'s result for these nodes."""
        if pre is None:
            pre = self.precompute(x, batch)
        mlp = self.node1.phi_vu
        wu = self.node1.split_first_layer()[2]
        h = pre + batch.broadcast(u @ wu.T)
        wxu = self.node1.product_weight()
        if wxu is not None:
            h = h + (x * batch.broadcast(u)) @ wxu.T
        x1 = mlp[3](mlp[2](mlp[1](h)))  # = NodeModel₁(X, u)
        u1 = self.glob(x1, u, batch)
        return self.node2(x1, u1, batch)

    def temporal_step(
        self, x2: torch.Tensor, z_prev: torch.Tensor | None, batch: GraphBatch
    ) -> torch.Tensor:
        """Eq. (2): Z_k = ReLU(X'' + GCN(Z_{k-1}, E)); Z_0 = 0. Without TC, Z_k = X''."""
        if not self.temporal:
            return x2
        if z_prev is None:
            return F.relu(x2 + self.gcn.bias)
        msg = torch.sparse.mm(batch.gcn_op, z_prev @ self.gcn.weight.T)
        return F.relu(x2 + msg + self.gcn.bias)

    def forward(
        self,
        x: torch.Tensor,
        u: torch.Tensor,
        batch: GraphBatch,
        z_prev: torch.Tensor | None = None,
        pre: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One timestep for every graph of the batch: (log-probabilities over each graph's
        micro nodes (N), new state Z (N × d))."""
        z = self.temporal_step(self.spatial(x, u, batch, pre), z_prev, batch)
        return batch.log_softmax(self.out(z).squeeze(1)), z

    def prepare(self, x: torch.Tensor, batch: GraphBatch) -> PreparedGraph:
        return PreparedGraph(self, x, batch)


class PreparedGraph:
    """GRNN inference on one graph with every frame-independent product precomputed (§III-C3).

    ``prepare`` runs Φ^v of the first Node Model and its aggregation, and the X and aggregate
    parts of Φ^{v,u}'s first layer (its weight split over the concatenated inputs), once per
    graph. A step then costs, per micro node, 512·(512 + 1024 + 256 + 256 + 512 + 512) multiply-
    adds: Φ^{v,u}₁'s output layer, one fused product of X' with Φ^v₂'s and Φ^{v,u}₂'s first
    layers, Φ^v₂'s output layer, the aggregate part of Φ^{v,u}₂, its output layer, and the GCN.
    """

    def __init__(self, model: GRNN, x: torch.Tensor, batch: GraphBatch):
        model.eval()
        with torch.inference_mode():
            n1, n2 = model.node1, model.node2
            self.p1 = model.precompute(x, batch)  # N × hidden
            self.w1u = n1.split_first_layer()[2].T.contiguous()
            wxu = n1.product_weight()
            self.w1xu = None if wxu is None else wxu.T.contiguous()
            self.x = x
            self.l12 = (n1.phi_vu[3].weight.T.contiguous(), n1.phi_vu[3].bias)
            self.glob = model.glob.phi_u
            wx2, wa2, wu2, b2 = n2.split_first_layer()
            v2a = n2.phi_v[0]
            self.hidden_v = v2a.weight.shape[0]
            self.wcat = torch.cat([v2a.weight, wx2], dim=0).T.contiguous()  # d × (hv + hidden)
            self.bv2a = v2a.bias
            self.v2b = (n2.phi_v[3].weight.T.contiguous(), n2.phi_v[3].bias)
            self.wa2, self.wu2, self.b2 = wa2.T.contiguous(), wu2.T.contiguous(), b2
            self.l22 = (n2.phi_vu[3].weight.T.contiguous(), n2.phi_vu[3].bias)
            self.temporal = model.temporal
            self.wg, self.bg = model.gcn.weight.T.contiguous(), model.gcn.bias
            self.wout, self.bout = model.out.weight.T.contiguous(), model.out.bias
        self.mean_op, self.gcn_op = batch.mean_op, batch.gcn_op
        self.n = x.shape[0]

    def flops_per_step(self) -> int:
        d, h = self.l12[0].shape[1], self.p1.shape[1]
        hv, dv = self.hidden_v, self.v2b[0].shape[1]
        per_node = h * d + d * (hv + h) + hv * dv + dv * h + h * d + (d * d if self.temporal else 0)
        if self.w1xu is not None:
            per_node += d * h
        return 2 * self.n * (per_node + d)

    @torch.inference_mode()
    def step(
        self, u: torch.Tensor, z_prev: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """u: 1 × d → (log-probabilities N, state Z N × d)."""
        h1 = self.p1 + u @ self.w1u
        if self.w1xu is not None:
            h1 = h1.addmm_(self.x * u, self.w1xu)
        h1 = torch.relu_(h1)
        x1 = torch.addmm(self.l12[1], h1, self.l12[0])
        u1 = self.glob(torch.cat([u, x1.mean(dim=0, keepdim=True)], dim=1))
        y = x1 @ self.wcat
        a = torch.relu_(y[:, : self.hidden_v] + self.bv2a)
        e2 = torch.addmm(self.v2b[1], a, self.v2b[0])
        agg2 = torch.sparse.mm(self.mean_op, e2)
        h2 = y[:, self.hidden_v :].add_(u1 @ self.wu2 + self.b2).addmm_(agg2, self.wa2).relu_()
        x2 = torch.addmm(self.l22[1], h2, self.l22[0])
        if not self.temporal:
            z = x2
        elif z_prev is None:
            z = torch.relu_(x2 + self.bg)
        else:
            z = torch.relu_(x2.add_(torch.sparse.mm(self.gcn_op, z_prev @ self.wg)).add_(self.bg))
        logits = torch.addmm(self.bout, z, self.wout).squeeze(1)
        return torch.log_softmax(logits, dim=0), z
