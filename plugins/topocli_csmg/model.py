"""The scene-graph encoding and matching network of "A Scene Graph Encoding and Matching Network for
UAV Visual Localization" (CSMG, §III).

A frozen backbone's stage map (VGG16 conv4 without its pooling, 28 × 28 × 512 at 224²; or the
default backbone's stride-16 stage) feeds two heads:

- the **global-descriptor encoder** (Fig. 2, Table IV): a channel-adapting 3 × 3 convolution to
  D = 256 channels, a non-local block (Eq. (1), :mod:`topocli_csmg.nonlocal_block`) and max
  pooling to stride 16 (14 × 14 at 224²): x_g; Ω = Flatten(x_g) (Eq. (6));
- the **CSMG encoder** (§III-C, D) on x_g with K learned centroids C: the similarity
  S = ReLU(Cᵀ X) (B × K × N), the masked features X*(k, i) = S(k, i) x_i (Eq. (4)), the node
  descriptors d_k = Σ_i X*(k, i) (Eq. (5)), the node positions p(k) = the mean (row, column) of
  the positions whose similarity exceeds an adaptive threshold (Eq. (7)), and the nodes sorted
  by their share of the image's features before Φ = [d_1 … d_K] is flattened into f (§III-D) —
  so that rotating the image does not reorder the nodes.

Training (§III-E) is the cosine triplet loss of Eq. (9) on both descriptors, weighted by
Eq. (10). What the paper leaves open and we chose, each a field of ``CSMGConfig``: local
features are L2-normalised before the similarity (as NetVLAD, which the encoder modifies); each
d_k is L2-normalised before flattening (NetVLAD's intra-normalisation) and f and Ω after it, so
that the dot products of Alg. 1 are the cosines the loss trains; the channel-adapting convolution
is followed by a ReLU; the threshold of Eq. (7) is ε_k = mean + one standard deviation of S(k, ·)
(the strongest position always counts); a node's share is the fraction of positions whose most
similar centroid it is (ties broken by its similarity mass).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from topocli_csmg.nonlocal_block import NonLocalBlock


class GlobalEncoder(nn.Module):
    """Channel-adapting convolution → non-local block → max pooling: the stage map to x_g."""

    def __init__(self, in_channels: int, dim: int = 256, kernel: int = 3, pool: int = 2):
        super().__init__()
        self.adapt = nn.Conv2d(in_channels, dim, kernel, padding=kernel // 2)
        self.nonlocal_block = NonLocalBlock(dim)
        self.pool = nn.MaxPool2d(pool) if pool > 1 else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pool(self.nonlocal_block(F.relu(self.adapt(x))))


@dataclass
class SceneGraph:
    """One batch of scene graphs G(p, Φ, Ω) of §III-D, nodes sorted (largest share first)."""

    f: torch.Tensor  # B × K·D: FS(Φ), the sorted, flattened, L2-normalised node descriptors
    phi: torch.Tensor  # B × K × D: d_k of Eq. (5), sorted, as summed
    positions: torch.Tensor  # B × K × 2: p(k) of Eq. (7), (row, column) in [0, 1], sorted
    share: torch.Tensor  # B × K: the fraction of the image's positions each node holds, sorted
    order: torch.Tensor  # B × K: the centroid index of each sorted node
    mask: torch.Tensor  # B × K × N: the positions of Eq. (7) (S(k, i) > ε_k), sorted


class CSMGEncoder(nn.Module):
    """Cluster similarity masking: B × D × H × W features → a :class:`SceneGraph` of K nodes."""

    def __init__(
        self,
        clusters: int = 4,
        dim: int = 256,
        normalize_input: bool = True,
        intra_norm: bool = True,
    ):
        super().__init__()
        self.clusters, self.dim = clusters, dim
        self.normalize_input, self.intra_norm = normalize_input, intra_norm
        self.centroids = nn.Parameter(F.normalize(torch.randn(clusters, dim), dim=1))

    def init_from_centroids(self, centroids: np.ndarray) -> None:
        with torch.no_grad():
            self.centroids.copy_(
                F.normalize(
                    torch.as_tensor(centroids, dtype=torch.float32, device=self.centroids.device),
                    dim=1,
                )
            )

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """X, B × D × N (L2-normalised along D when ``normalize_input``)."""
        x = x.flatten(2)
        return F.normalize(x, dim=1) if self.normalize_input else x

    def forward(self, x: torch.Tensor) -> SceneGraph:
        b, _, h, w = x.shape
        feats = self.features(x)
        s = F.relu(torch.einsum("kd,bdn->bkn", self.centroids, feats))  # S = ReLU(CᵀX): bmm
        # Eq. (4)-(5) summed without the B × D × K × N tensor: d_k = Σ_i S(k, i) x_i
        phi = torch.einsum("bkn,bdn->bkd", s, feats)
        # Eq. (7): positions above the adaptive threshold (the strongest one always counts)
        eps = s.mean(dim=2, keepdim=True) + s.std(dim=2, keepdim=True, unbiased=False)
        top = s.amax(dim=2, keepdim=True)
        mask = ((s > eps) | ((s == top) & (top > 0))).float()
        n = torch.arange(h * w, device=x.device)
        grid = torch.stack([(n // w).float() + 0.5, (n % w).float() + 0.5], dim=1)  # N × 2
        grid = grid / torch.tensor([h, w], dtype=torch.float32, device=x.device)
        count = mask.sum(dim=2, keepdim=True)
        pos = (mask @ grid) / count.clamp(min=1.0)
        pos = torch.where(count > 0, pos, torch.full_like(pos, 0.5))
        # §III-D: sort by the share of positions whose most similar centroid is this one
        with torch.no_grad():
            best = s.argmax(dim=1)  # B × N
            alive = s.amax(dim=1) > 0
            counts = F.one_hot(best, self.clusters).mul(alive[..., None]).sum(dim=1).float()
            mass = s.sum(dim=2)
            key = counts + 0.5 * mass / mass.sum(dim=1, keepdim=True).clamp(min=1e-12)
            order = torch.argsort(-key, dim=1, stable=True)
        take = lambda t: torch.gather(t, 1, order.view(b, -1, *([1] * (t.dim() - 2))).expand_as(t))  # noqa: E731
        phi, pos, mask = take(phi), take(pos), take(mask)
        share = torch.gather(counts, 1, order) / (h * w)
        flat = F.normalize(phi, dim=2) if self.intra_norm else phi
        f = F.normalize(flat.reshape(b, -1), dim=1)
        return SceneGraph(f=f, phi=phi, positions=pos, share=share, order=order, mask=mask)


class CSMGNet(nn.Module):
    """The trainable part of CSMG: a stage map → (Ω, the scene graph)."""

    def __init__(
        self,
        in_channels: int,
        dim: int = 256,
        clusters: int = 4,
        kernel: int = 3,
        pool: int = 2,
        intra_norm: bool = True,
    ):
        super().__init__()
        self.encoder = GlobalEncoder(in_channels, dim, kernel, pool)
        self.csmg = CSMGEncoder(clusters, dim, intra_norm=intra_norm)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, SceneGraph]:
        xg = self.encoder(x)
        omega = F.normalize(xg.flatten(1), dim=1)  # Eq. (6), unit length: Alg. 1's dot = cosine
        return omega, self.csmg(xg)


def cosine_triplet_loss(
    anchor: torch.Tensor, pos: torch.Tensor, negs: torch.Tensor, margin: float = 0.1
) -> torch.Tensor:
    """Eq. (9) as the paper writes it, averaged over the batch:
    L_cos = Σ_j l(min_i(1 − cos(f^a, f^p_i) + α + cos(f^a, f^n_j))), l(x) = max(x, 0).
    anchor: B × D, pos: B × P × D, negs: B × M × D. (Written so, the hinge only closes once a
    negative's cosine falls below −α: for descriptors of one sign it is a linear ranking loss.)"""
    cp = F.cosine_similarity(anchor[:, None], pos, dim=-1).amax(dim=1)  # min_i (1 − cos)
    cn = F.cosine_similarity(anchor[:, None], negs, dim=-1)
    return F.relu(1.0 - cp[:, None] + margin + cn).sum(dim=1).mean()


def csmg_loss(
    omega: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    f: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    beta: float = 0.5,
    margin: float = 0.1,
) -> torch.Tensor:
    """Eq. (10): L = β L_cos^Ω + (1 − β) L_cos, each an (anchor, positives, negatives) triple."""
    return beta * cosine_triplet_loss(*omega, margin) + (1.0 - beta) * cosine_triplet_loss(
        *f, margin
    )


def count_flops(module: nn.Module, x: torch.Tensor) -> int:
    """Floating-point operations of one forward pass (torch's FlopCounterMode: a multiply-add
    counts two); the paper's Table III (torchstat) counts multiply-adds, half of this."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter, torch.no_grad():
        module(x)
    return int(counter.get_total_flops())
