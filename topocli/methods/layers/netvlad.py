"""NetVLAD pooling (Arandjelović et al., CVPR 2016; restated as Eq. (2) of the CSMG paper, "A Scene
Graph Encoding and Matching Network for UAV Visual Localization"):

    V(j, k) = Σ_i ᾱ_k(x_i) (x_i(j) − c_k(j)),   ᾱ_k(x_i) = softmax_k(w_kᵀ x_i + b_k)

over the L2-normalised local descriptors x_i of a feature map; each cluster's residual sum is
L2-normalised (intra-normalisation), the K·D vector flattened and L2-normalised. The soft
assignment is a 1 × 1 convolution initialised from k-means centroids as in the paper
(w_k = 2α c_k, b_k = −α ‖c_k‖², with c_k unit-norm so that ᾱ approaches hard assignment as α grows).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


def kmeans_centroids(descriptors: np.ndarray, k: int, seed: int = 0, niter: int = 25) -> np.ndarray:
    """k-means (faiss) on L2-normalised local descriptors; returns K × D float32 centroids."""
    import faiss

    x = np.ascontiguousarray(descriptors, dtype=np.float32)
    x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    km = faiss.Kmeans(x.shape[1], k, niter=niter, seed=seed, verbose=False, spherical=False)
    km.train(x)
    return km.centroids.astype(np.float32)


class NetVLAD(nn.Module):
    """NetVLAD over N × D × H × W maps → N × (K·D) descriptors (or per-location assignments)."""

    def __init__(
        self,
        num_clusters: int = 64,
        dim: int = 512,
        alpha: float = 100.0,
        normalize_input: bool = True,
    ):
        super().__init__()
        self.num_clusters, self.dim, self.alpha = num_clusters, dim, alpha
        self.normalize_input = normalize_input
        self.conv = nn.Conv2d(dim, num_clusters, kernel_size=1, bias=True)
        self.centroids = nn.Parameter(torch.rand(num_clusters, dim))

    def init_from_centroids(self, centroids: np.ndarray) -> None:
        c = torch.as_tensor(centroids, dtype=torch.float32, device=self.centroids.device)
        c = F.normalize(c, dim=1)
        with torch.no_grad():
            self.centroids.copy_(c)
            self.conv.weight.copy_((2.0 * self.alpha * c)[:, :, None, None])
            self.conv.bias.copy_(-self.alpha * (c * c).sum(dim=1))

    def aggregate(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Unnormalised V (N × K × D) of descriptors x (N × D × L) with assignments a (N × K × L)."""
        # Σ_i a_k(x_i) x_i(j) − c_k(j) Σ_i a_k(x_i)
        return torch.einsum("nkl,ndl->nkd", a, x) - a.sum(dim=2).unsqueeze(
            2
        ) * self.centroids.unsqueeze(0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = x.shape[0]
        if self.normalize_input:
            x = F.normalize(x, dim=1)
        a = F.softmax(self.conv(x), dim=1).flatten(2)
        v = self.aggregate(x.flatten(2), a)
        v = F.normalize(v, dim=2)  # intra-normalisation
        return F.normalize(v.reshape(n, -1), dim=1)


def triplet_ranking_loss(
    q: torch.Tensor, pos: torch.Tensor, negs: torch.Tensor, margin: float = 0.1
) -> torch.Tensor:
    """Weakly supervised ranking loss of NetVLAD: the best positive must be closer (squared L2)
    to the query than every negative by ``margin``; q: B × D, pos: B × P × D, negs: B × M × D."""
    d_pos = ((pos - q[:, None]) ** 2).sum(-1).min(dim=1).values  # best (closest) positive
    d_neg = ((negs - q[:, None]) ** 2).sum(-1)
    return F.relu(d_pos[:, None] + margin - d_neg).sum(dim=1).mean()
