"""The Localizer of ``goln`` (and the modules it needs), loaded on first use: the package
(topocli_goln/__init__.py) holds the description and the card that ``topocli backends`` reads."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from topocli.features.extract import FeatureSpec
from topocli.methods.graph_localizer import GraphLocalizer, GraphTrainingConfig, PreparedModel
from topocli.methods.layers.graph import MLP, GraphBatch
from topocli.methods.layers.grnn import GRNN
from topocli_goln import CARD
from topocli_goln.model import EDGE_FEATURES, EdgeSet, GNBlock, edge_geometry


@dataclass
class GOLNConfig(GraphTrainingConfig):
    # "paper": the MAV paper's GOLN row (its GRNN network without MLF, TC, GC; see above);
    # "gn": a Battaglia-style graph network on MLF features (ours, from GOLN's description)
    network: str = "paper"
    latent: int = 128  # gn
    hidden: int = 256  # gn; the paper network uses GRNN's sizes (512, Φ^v 256)
    blocks: int = 2  # gn
    dropout: float = 0.2

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.network not in ("paper", "gn"):
            raise ValueError("network must be 'paper' or 'gn'")
        if self.blocks < 1:
            raise ValueError("blocks must be >= 1")


def _edges(batch: GraphBatch) -> tuple[EdgeSet, torch.Tensor]:
    edges = EdgeSet.of(batch)
    return edges, edge_geometry(batch, edges)


class GOLN(nn.Module):
    """Encode → graph-network blocks → node decoder (Battaglia et al.'s encode-process-decode)."""

    def __init__(self, d: int, latent: int = 128, hidden: int = 256, blocks: int = 2, dropout=0.2):
        super().__init__()
        self.enc_v = MLP(d, hidden, latent, dropout)
        self.enc_e = MLP(EDGE_FEATURES, hidden, latent, dropout)
        self.enc_u = MLP(d, hidden, latent, dropout)
        self.blocks = nn.ModuleList(GNBlock(latent, hidden, dropout) for _ in range(blocks))
        self.dec = MLP(latent, hidden, 1, dropout)

    def precompute(self, x: torch.Tensor, batch: GraphBatch) -> dict:
        """Node and edge encodings and the first block's frame-independent pre-activations."""
        edges, geometry = batch.memoized("goln-edges", lambda: _edges(batch))
        v = self.enc_v(x)
        e = self.enc_e(geometry)
        return {"edges": edges, "v": v, "e": e, "first": self.blocks[0].precompute(v, e, edges)}

    def forward(
        self,
        x: torch.Tensor,
        u: torch.Tensor,
        batch: GraphBatch,
        state=None,
        pre: dict | None = None,
    ) -> tuple[torch.Tensor, None]:
        """Log-probabilities over each graph's micro nodes; no temporal state (``None``)."""
        pre = pre if pre is not None else self.precompute(x, batch)
        v, e, g = pre["v"], pre["e"], self.enc_u(u)
        for i, block in enumerate(self.blocks):
            v, e, g = block(v, e, g, batch, pre["edges"], pre["first"] if i == 0 else None)
        return batch.log_softmax(self.dec(v).squeeze(1)), None

    def prepare(self, x: torch.Tensor, batch: GraphBatch) -> PreparedModel:
        return PreparedModel(self, x, batch)


class GOLNLocalizer(GraphLocalizer):
    card = CARD
    Config = GOLNConfig

    @property
    def graph_ops(self) -> tuple[str, ...]:
        return ("mean", "gcn") if self.config.network == "paper" else ("adj",)

    def feature_spec(self) -> FeatureSpec:
        c = self.config
        layers = ("last",) if c.network == "paper" else ("mlf",)
        return FeatureSpec(
            backbone=c.backbone, weights=c.weights, layers=layers, image_size=c.feature_input()
        )

    def build_model(self) -> nn.Module:
        c = self.config
        if c.network == "paper":
            return GRNN(c.feature_dim, 512, 256, c.dropout, temporal=False)
        return GOLN(c.feature_dim, c.latent, c.hidden, c.blocks, c.dropout)
