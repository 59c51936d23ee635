"""The building blocks of the RGB-D place-recognition method of 002_cfd69b13c0f1f8ed.txt
(dual-branch fusion and time-constrained graph attention, "TC-GAT").

- :class:`NoiseFilter` — the noise filter module, Eq. (1): channel max, min and mean of the
  depth features, [max − min; mean − min], a 7 × 7 convolution, a sigmoid, multiplied into F_D.
- :class:`DeformableCrossAttention` — Eq. (2)-(3): queries from the RGB sequence; a uniform 1-D
  grid of N_G = N / r reference points in (−1, 1), moved by offsets that an offset network
  (depthwise convolution, GELU, 1 × 1 convolution) computes from the queries; the depth sequence
  sampled there by linear interpolation gives keys and values; m heads; the attention weights
  are sigmoid(Q Kᵀ / √d), as Eq. (3) writes (not a softmax).
- :class:`SharedFusionBlock` — Eq. (4) around it, one block shared by every feature level:
  z' = MHSA(LN(z)) + z, F̄_D = MLP(LN(z')) + z', with per-level patch embeddings (and their
  inverses) so that sequences of any length pass through the same block.
- :func:`tc_gat` — Eq. (5)-(7): over a window of descriptors, e_ij = ‖v_i − v_j‖, soft time
  labels t_ij normalised per row, α_ij ∝ exp(−e_ij² / η) / t_ij, v̄_i = (1 − θ) v_i + θ Σ α_ik v_k.

What the paper leaves open and we chose is said at each class.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F


class NoiseFilter(nn.Module):
    """Eq. (1): F̃_D = σ(Conv7×7([F_Dmax − F_Dmin; F_Davg − F_Dmin])) × F_D (pooling along the
    channels, as CBAM's spatial attention)."""

    def __init__(self, kernel: int = 7):
        super().__init__()
        self.conv = nn.Conv2d(2, 1, kernel, padding=kernel // 2)

    def weights(self, fd: torch.Tensor) -> torch.Tensor:
        """The B × 1 × H × W weight map σ(·), in (0, 1)."""
        mx = fd.amax(dim=1, keepdim=True)
        mn = fd.amin(dim=1, keepdim=True)
        avg = fd.mean(dim=1, keepdim=True)
        return torch.sigmoid(self.conv(torch.cat([mx - mn, avg - mn], dim=1)))

    def forward(self, fd: torch.Tensor) -> torch.Tensor:
        return self.weights(fd) * fd


class DeformableCrossAttention(nn.Module):
    """RGB queries attend to depth keys and values sampled at deformed 1-D reference points.

    ``dim`` = C', ``heads`` = m, ``ratio`` = r (N_G = ⌈N / r⌉ reference points). The offset
    network is a depthwise 1-D convolution of kernel and stride r over the query sequence (so
    that it yields one offset per reference point, as the deformable attention of Xia et al.
    downsamples its queries), a GELU and a 1 × 1 convolution to one offset; offsets are bounded
    by tanh to ``offset_range`` grid steps. The reference grid is the centres of N_G equal
    segments of (−1, 1); sampling is linear interpolation along the sequence (align_corners
    False: −1 and +1 are the outer edges of the first and last token)."""

    def __init__(self, dim: int, heads: int = 4, ratio: int = 4, offset_range: float = 2.0):
        super().__init__()
        if dim % heads:
            raise ValueError("dim must be divisible by heads")
        self.dim, self.heads, self.ratio, self.offset_range = dim, heads, ratio, offset_range
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)
        self.offset = nn.Sequential(
            nn.Conv1d(dim, dim, ratio, stride=ratio, groups=dim),
            nn.GELU(),
            nn.Conv1d(dim, 1, 1),
        )

    def n_points(self, n: int) -> int:
        """N_G = ⌈N / r⌉ reference points for a sequence of N tokens."""
        return max(1, math.ceil(n / self.ratio))

    def reference_points(self, n: int, device=None) -> torch.Tensor:
        """N_G points, the centres of N_G equal segments of (−1, 1)."""
        ng = self.n_points(n)
        return (torch.arange(ng, device=device, dtype=torch.float32) + 0.5) / ng * 2 - 1

    def sample(self, z: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """φ(Z; p): the B × N × C sequence at B × N_G positions in (−1, 1) (linear interpolation)."""
        img = z.transpose(1, 2).unsqueeze(2)  # B × C × 1 × N
        grid = torch.stack([pos, torch.zeros_like(pos)], dim=-1).unsqueeze(1)  # B × 1 × N_G × 2
        out = F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=False)
        return out.squeeze(2).transpose(1, 2)  # B × N_G × C

    def offsets(self, q: torch.Tensor) -> torch.Tensor:
        """Δp, B × N_G, in units of the reference grid's (−1, 1) coordinates."""
        n = q.shape[1]
        ng = self.n_points(n)
        x = q.transpose(1, 2)
        if n < ng * self.ratio:  # pad the tail so that every reference point has a window
            x = F.pad(x, (0, ng * self.ratio - n), mode="replicate")
        raw = self.offset(x).squeeze(1)  # B × N_G
        return torch.tanh(raw) * self.offset_range * (2.0 / ng)

    def forward(self, zr: torch.Tensor, zd: torch.Tensor) -> torch.Tensor:
        b, n, c = zr.shape
        q = self.q(zr)
        pos = self.reference_points(n, zr.device)[None].expand(b, -1) + self.offsets(q)
        zd_bar = self.sample(zd, pos.clamp(-1.0, 1.0))
        k, v = self.k(zd_bar), self.v(zd_bar)
        h, d = self.heads, c // self.heads
        qh = q.view(b, n, h, d).transpose(1, 2)  # B × m × N × d
        kh = k.view(b, -1, h, d).transpose(1, 2)  # B × m × N_G × d
        vh = v.view(b, -1, h, d).transpose(1, 2)
        att = torch.sigmoid(qh @ kh.transpose(-1, -2) / math.sqrt(d))  # Eq. (3)
        z = (att @ vh).transpose(1, 2).reshape(b, n, c)
        return self.out(z)


class SharedFusionBlock(nn.Module):
    """Patch embeddings per level, then one shared block: z = DeformableCrossAttention(Z_R, Z_D),
    z' = MHSA(LN(z)) + z, F̄_D = MLP(LN(z')) + z' (Eq. (4)); F̄_D goes back to the level's map
    shape and F_fusion = F_R + F̄_D. The paper projects P × P patches of C channels to C' and
    shares the block across levels, so C' is one width for all levels (the patch embedding and
    its inverse are the per-level parts); position embeddings are learned per level."""

    def __init__(
        self,
        level_channels: tuple[int, ...],
        level_tokens: tuple[int, ...],
        patch: tuple[int, ...],
        dim: int = 256,
        heads: int = 4,
        ratio: int = 4,
        mlp_ratio: float = 2.0,
        depth_channels: tuple[int, ...] | None = None,
    ):
        super().__init__()
        self.patch = patch
        depth_channels = depth_channels or level_channels  # the two branches may differ
        self.embed_r = nn.ModuleList(
            nn.Conv2d(c, dim, p, stride=p) for c, p in zip(level_channels, patch, strict=True)
        )
        self.embed_d = nn.ModuleList(
            nn.Conv2d(c, dim, p, stride=p) for c, p in zip(depth_channels, patch, strict=True)
        )
        self.unembed = nn.ModuleList(
            nn.ConvTranspose2d(dim, c, p, stride=p)
            for c, p in zip(level_channels, patch, strict=True)
        )
        self.pos = nn.ParameterList(nn.Parameter(torch.zeros(1, n, dim)) for n in level_tokens)
        for p in self.pos:
            nn.init.trunc_normal_(p, std=0.02)
        self.cross = DeformableCrossAttention(dim, heads, ratio)
        self.ln1 = nn.LayerNorm(dim)
        self.mhsa = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.ln2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, level: int, fr: torch.Tensor, fd: torch.Tensor) -> torch.Tensor:
        """F_fusion of one level: F_R + F̄_D (same shape as F_R)."""
        er = self.embed_r[level](fr)
        gh, gw = er.shape[2:]
        zr = er.flatten(2).transpose(1, 2) + self.pos[level]
        zd = self.embed_d[level](fd).flatten(2).transpose(1, 2) + self.pos[level]
        z = self.cross(zr, zd)
        y = self.ln1(z)
        z1 = self.mhsa(y, y, y, need_weights=False)[0] + z
        fbar = self.mlp(self.ln2(z1)) + z1
        fbar = fbar.transpose(1, 2).reshape(fr.shape[0], -1, gh, gw)
        up = self.unembed[level](fbar)
        return fr + up[..., : fr.shape[2], : fr.shape[3]]


def tc_gat(
    v: torch.Tensor,
    t: torch.Tensor | None,
    theta: float = 0.8,
    eta: float = 20.0,
    use_time: bool = True,
    gaps: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eq. (5)-(7) on n descriptors ``v`` (n × d) taken at times ``t`` (n): every node refined
    by the others of its complete graph — e_ij = ‖v_i − v_j‖₂, soft time labels t_ij = |t_i −
    t_j| / Σ_k |t_i − t_k|, α_ij = (exp(−e_ij² / η) / t_ij) / Σ_k (exp(−e_ik² / η) / t_ik) over
    the other nodes k ≠ i, v̄_i = (1 − θ) v_i + θ Σ_k α_ik v_k. ``use_time=False`` drops the
    1 / t_ij factor (the paper's GAT row); ``gaps`` (n × n) gives the time differences
    directly instead of ``t``. One node alone is returned as it is."""
    n = v.shape[0]
    if n < 2 or theta == 0.0:
        return v.clone()
    e2 = torch.cdist(v[None], v[None])[0] ** 2
    w = torch.exp(-e2 / eta)
    others = ~torch.eye(n, dtype=torch.bool, device=v.device)
    if use_time:
        gap = (gaps if gaps is not None else (t[:, None] - t[None, :]).abs()).to(v.dtype)
        soft = gap / gap.sum(dim=1, keepdim=True).clamp(min=1e-12)
        w = torch.where(others, w / soft.clamp(min=1e-12), torch.zeros_like(w))
    else:
        w = torch.where(others, w, torch.zeros_like(w))
    alpha = w / w.sum(dim=1, keepdim=True).clamp(min=1e-30)
    return (1.0 - theta) * v + theta * alpha @ v
