"""The non-local block of Wang et al. (CVPR 2018), as Eq. (1) of the CSMG paper ("A Scene Graph
Encoding and Matching Network for UAV Visual Localization") writes it:

    z_i = W_z y_i + x_i,   y = softmax(xᵀ W_θ W_φ x̂) g(x̂),   x̂ = maxpool(x)

θ, φ and g are 1 × 1 convolutions to ``inter`` channels (the non-local paper: half the input's),
x̂ is the 2 × 2 max-pooled input (the paper's sub-sampling: keys and values on a quarter of the
positions), W_z a 1 × 1 convolution back to the input's channels followed by batch
normalisation whose scale and shift start at zero, so that a new block is the identity (the
non-local paper's initialisation) and can be put into a pretrained network. Input and output
have the same shape. CSMG's global-descriptor encoder uses it; TC-GAT and others may.
"""

from __future__ import annotations

import torch
from torch import nn


class NonLocalBlock(nn.Module):
    """Embedded-Gaussian (softmax of embedded dot products) non-local block, B × C × H × W in
    and out."""

    def __init__(self, channels: int, inter: int | None = None, subsample: bool = True):
        super().__init__()
        inter = inter or max(channels // 2, 1)
        self.channels, self.inter = channels, inter
        self.theta = nn.Conv2d(channels, inter, 1)
        self.phi = nn.Conv2d(channels, inter, 1)
        self.g = nn.Conv2d(channels, inter, 1)
        # ceil_mode: an odd side keeps its last row / column among the keys
        self.pool = nn.MaxPool2d(2, ceil_mode=True) if subsample else nn.Identity()
        self.w_z = nn.Sequential(nn.Conv2d(inter, channels, 1), nn.BatchNorm2d(channels))
        nn.init.zeros_(self.w_z[1].weight)
        nn.init.zeros_(self.w_z[1].bias)

    def attention(self, x: torch.Tensor) -> torch.Tensor:
        """softmax(xᵀ W_θ W_φ x̂): B × N × M weights of the N positions over the M keys."""
        q = self.theta(x).flatten(2).transpose(1, 2)  # B × N × inter
        k = self.phi(self.pool(x)).flatten(2)  # B × inter × M
        return torch.softmax(q @ k, dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        v = self.g(self.pool(x)).flatten(2).transpose(1, 2)  # B × M × inter
        y = (self.attention(x) @ v).transpose(1, 2).reshape(b, self.inter, h, w)
        return self.w_z(y) + x
