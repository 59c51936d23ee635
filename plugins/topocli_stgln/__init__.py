"""``stgln``: an ST-GLN-like localizer (Niwa et al., IROS 2022), as the MAV paper
(000_e5fb82e85a2544a6.txt, §IV-B) ran it: a graph-convolutional LSTM — the structured sequence
model of Seo et al. (ICONIP 2018), LSTM gates computed by Chebyshev graph convolutions — that
carries a state over the frames of a sequence and gives, per frame, the closest node of the graph.

Per frame k and micro node i the GCLSTM's input is [x_i; u_k; x_i ⊙ u_k]: the node's image
features, the frame's, and their product (the MAV paper does not say how ST-GLN combines the
two; the product lets a gate see their agreement directly). Features are the last block of the
backbone, globally average-pooled (the MAV paper: ST-GLN encodes observations with the last layer
of a ResNet), projected by PCA to ``feature_dim``. The hidden state goes through dropout and a
linear layer to one logit per micro node; softmax over the graph.

Because the frame enters every node the same way, the input convolution splits (L̃ is block-
diagonal, u constant over a graph): Σ_k T_k [x; u; x ⊙ u] W_k = Σ_k T_k x W_k^x + (T_k 1)(u W_k^u)
+ (T_k x ⊙ u) W_k^p, so T_k x, T_k 1 and the x term are computed once per graph.

What the papers leave open and we chose (``STGLNConfig``): hidden size 256, Chebyshev order
K = 3 on the micro graph of :func:`topocli.nn.graph.micro_adjacency_scipy`, PCA to 256, dropout
0.2, and the training of the MAV paper's §III-C2 (GRNN's).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from topocli.features.extract import FeatureSpec
from topocli.nn.graph import GraphBatch
from topocli.nn.graph_localizer import GraphLocalizer, GraphTrainingConfig, PreparedModel
from topocli.nn.recurrent import GConvLSTM, chebyshev_basis


@dataclass
class STGLNConfig(GraphTrainingConfig):
    feature_dim: int = 256
    hidden: int = 256
    cheb_k: int = 3
    dropout: float = 0.2


class STGLN(nn.Module):
    def __init__(self, d: int, hidden: int = 256, k: int = 3, dropout: float = 0.2):
        super().__init__()
        self.d, self.k = d, k
        self.lstm = GConvLSTM(3 * d, hidden, k)
        self.drop = nn.Dropout(dropout)
        self.out = nn.Linear(hidden, 1)

    def _weights(self) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor]:
        """Per order k the x and u parts of W_k (4H × d each), and the stacked product part
        (4H × K·d)."""
        ws = [lin.weight for lin in self.lstm.conv_x.lins]
        wx = [w[:, : self.d] for w in ws]
        wu = [w[:, self.d : 2 * self.d] for w in ws]
        wp = torch.cat([w[:, 2 * self.d :] for w in ws], dim=1)
        return wx, wu, wp

    def precompute(self, x: torch.Tensor, batch: GraphBatch) -> dict:
        lap = batch.cheb_op
        tx = chebyshev_basis(x, lap, self.k)
        t1 = chebyshev_basis(torch.ones(x.shape[0], 1, dtype=x.dtype), lap, self.k)
        wx, _, _ = self._weights()
        gx = sum(t @ w.T for t, w in zip(tx, wx, strict=True)) + self.lstm.conv_x.bias
        return {"gx": gx, "tx": torch.cat(tx, dim=1), "t1": torch.cat(t1, dim=1)}

    def input_gates(self, u: torch.Tensor, batch: GraphBatch, pre: dict) -> torch.Tensor:
        """W_x ∗ [x; u; x ⊙ u] + b for frame features u (G × d), from the precomputed terms."""
        _, wu, wp = self._weights()
        seg = batch.segment
        g = pre["gx"] + (pre["tx"] * u.repeat(1, self.k)[seg]) @ wp.T
        for k in range(self.k):
            g = g + pre["t1"][:, k : k + 1] * (u @ wu[k].T)[seg]
        return g

    def forward(self, x, u, batch: GraphBatch, state=None, pre: dict | None = None):
        """(log-probabilities over each graph's micro nodes, new state (h, c))."""
        pre = pre if pre is not None else self.precompute(x, batch)
        h, c = self.lstm.cell(self.input_gates(u, batch, pre), state, batch.cheb_op)
        return batch.log_softmax(self.out(self.drop(h)).squeeze(1)), (h, c)

    def prepare(self, x: torch.Tensor, batch: GraphBatch) -> PreparedModel:
        return PreparedModel(self, x, batch)


class STGLNLocalizer(GraphLocalizer):
    name = "stgln"
    modalities = frozenset({"rgb"})
    temporal = True
    Config = STGLNConfig
    graph_ops = ("cheb",)

    def feature_spec(self) -> FeatureSpec:
        c = self.config
        return FeatureSpec(
            backbone=c.backbone,
            weights=c.weights,
            layers=("last",),
            pool=1,
            image_size=c.image_size,
        )

    def build_model(self) -> STGLN:
        c = self.config
        return STGLN(c.feature_dim, c.hidden, c.cheb_k, c.dropout)
