"""The Localizer of ``stgln`` (and the modules it needs), loaded on first use: the package
(topocli_stgln/__init__.py) holds the description and the card that ``topocli backends`` reads."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from topocli.features.extract import FeatureSpec
from topocli.methods.graph_localizer import GraphLocalizer, GraphTrainingConfig, PreparedModel
from topocli.methods.layers.graph import GraphBatch
from topocli_stgln import CARD
from topocli_stgln.model import GConvLSTM, chebyshev_basis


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
        t1 = chebyshev_basis(torch.ones(x.shape[0], 1, dtype=x.dtype, device=x.device), lap, self.k)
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
    card = CARD
    Config = STGLNConfig
    graph_ops = ("cheb",)

    def feature_spec(self) -> FeatureSpec:
        c = self.config
        return FeatureSpec(
            backbone=c.backbone,
            weights=c.weights,
            layers=("last",),
            pool=1,
            image_size=c.feature_input(),
        )

    def build_model(self) -> STGLN:
        c = self.config
        return STGLN(c.feature_dim, c.hidden, c.cheb_k, c.dropout)
