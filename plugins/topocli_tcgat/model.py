"""The building blocks of the RGB-D place-recognition method of "Enhancing Visual Place Recognition
with Multi-modal Features and Time-constrained Graph Attention Aggregation" (dual-branch fusion and
time-constrained graph attention, "TC-GAT").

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
        # a map not divisible by the patch: the uncovered rim gets nothing from depth
        dh, dw = fr.shape[2] - up.shape[2], fr.shape[3] - up.shape[3]
        up = F.pad(up, (0, max(dw, 0), 0, max(dh, 0)))
        return fr + up[..., : fr.shape[2], : fr.shape[3]]

    def zero_init_output(self) -> None:
        """F̄_D starts at zero (the inverse embeddings zeroed), so F_fusion = F_R at the start of
        training: the network starts as the RGB-only NetVLAD and learns what depth adds."""
        for m in self.unembed:
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)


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


# -- the dual-branch network (§III-B, §III-C) ------------------------------------------------
class DepthEncoder(nn.Module):
    """The depth branch: ResNet-18 truncated after ``layer3`` (§III-B: "truncated ResNet18 with
    residual connections"), one input channel. Four levels at output strides 2, 4, 8 and 16 —
    the stem convolution (64), ``layer1`` (64), ``layer2`` (128), ``layer3`` (256) — the strides
    of the RGB levels, so that each pair of levels shares its grid. Key names are torchvision's
    (``conv1``, ``bn1``, ``layer1.0.conv1`` …): :meth:`load_resnet18` reads a torchvision
    checkpoint, summing the stem's RGB kernels into the one depth channel."""

    channels = (64, 64, 128, 256)

    def __init__(self) -> None:
        super().__init__()
        from topocli.features.backbones import BasicBlock, BatchNorm2d

        self.conv1 = nn.Conv2d(1, 64, 7, 2, 3, bias=False)
        self.bn1 = BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin, layers = 64, []
        for planes, stride in ((64, 1), (128, 2), (256, 2)):
            layers.append(
                nn.Sequential(BasicBlock(cin, planes, stride), BasicBlock(planes, planes, 1))
            )
            cin = planes
        self.layer1, self.layer2, self.layer3 = layers

    def load_resnet18(self, state: dict[str, torch.Tensor]) -> None:
        """Initialise from torchvision ResNet-18 weights (``layer4`` and ``fc`` are dropped)."""
        own = self.state_dict()
        picked = {k: v for k, v in state.items() if k in own}
        if "conv1.weight" in picked and picked["conv1.weight"].shape[1] == 3:
            picked["conv1.weight"] = picked["conv1.weight"].sum(dim=1, keepdim=True)
        missing = sorted(set(own) - set(picked))
        if missing:
            raise ValueError(
                f"not a ResNet-18 state dict (missing {missing[0]} and {len(missing) - 1} more)"
            )
        self.load_state_dict(picked, strict=True)

    def forward(self, depth: torch.Tensor) -> list[torch.Tensor]:
        x1 = self.relu(self.bn1(self.conv1(depth)))
        x2 = self.layer1(self.maxpool(x1))
        x3 = self.layer2(x2)
        return [x1, x2, x3, self.layer3(x3)]


class FrozenLevels(nn.Module):
    """A pretrained backbone cut into segments that end at the named level stages; frozen (no
    parameter is trained, batch norm in eval mode and folded into its convolutions) but
    differentiable, so that fused features can pass through the next segment with gradients
    flowing back to the fusion modules."""

    def __init__(self, backbone, levels: tuple[str, ...]):
        super().__init__()
        from topocli.features.backbones import fold_batchnorm

        names = [n for n, _ in backbone._stages]
        idx = [names.index(s) for s in levels]
        if idx != sorted(idx) or len(set(idx)) != len(idx):
            raise ValueError(f"levels must be distinct stages of {backbone.name} in network order")
        self.backbone = fold_batchnorm(backbone).eval()
        for p in self.backbone.parameters():
            p.requires_grad_(False)
        mods = [m for _, m in backbone._stages]
        starts = [0, *[i + 1 for i in idx[:-1]]]
        self.segments = [mods[a : b + 1] for a, b in zip(starts, idx, strict=True)]
        self.levels = tuple(levels)

    def train(self, mode: bool = True):  # the frozen backbone stays in eval mode
        super().train(mode)
        self.backbone.eval()
        return self

    def segment(self, i: int, x: torch.Tensor) -> torch.Tensor:
        for m in self.segments[i]:
            x = m(x)
        return x


class TCGATNet(nn.Module):
    """Image pair (RGB, depth) → NetVLAD descriptor of F_fusion at the last level.

    ``fusion`` selects the row of Table IV: ``"none"`` (RGB only: NetVLAD on F_R⁴), ``"add"``
    (RGB + depth, late addition: F_R⁴ + a 1 × 1 projection of F_D⁴), ``"nfm"`` (the same with
    the noise filter on F_D⁴), ``"sffm"`` (the method: at every level i, F_fusion^i = F_R^i +
    F̄_D^i with F̄_D^i from the shared fusion block over F_R^i and NFM(F_D^i), and F_fusion^i is
    what the next RGB segment reads — the fusion is in the RGB stream, so levels 1-3 shape the
    features that NetVLAD pools at level 4). Every depth path starts at zero output (zeroed
    projections), so training starts from the RGB-only network."""

    FUSIONS = ("none", "add", "nfm", "sffm")

    def __init__(
        self,
        backbone,
        levels: tuple[str, ...],
        image_hw: tuple[int, int],
        fusion: str = "sffm",
        clusters: int = 64,
        dim: int = 256,
        heads: int = 4,
        ratio: int = 4,
        alpha: float = 100.0,
    ):
        super().__init__()
        from topocli.methods.layers.netvlad import NetVLAD

        if fusion not in self.FUSIONS:
            raise ValueError(f"fusion must be one of {', '.join(self.FUSIONS)}")
        if len(levels) != 4:
            raise ValueError("the RGB branch needs four level stages (§III-B)")
        self.fusion = fusion
        self.rgb = FrozenLevels(backbone, levels)
        with torch.no_grad():
            x = torch.zeros(1, 3, *image_hw)
            shapes = []
            for i in range(4):
                x = self.rgb.segment(i, x)
                shapes.append(tuple(x.shape[1:]))
        self.level_shapes = shapes  # (C, H, W) per level
        c_last = shapes[-1][0]
        if fusion != "none":
            self.depth = DepthEncoder()
        if fusion == "sffm":
            last_h, last_w = shapes[-1][1:]
            patch = tuple(max(1, h // last_h) for _, h, _ in shapes)  # every level on the last grid
            tokens = tuple((h // p) * (w // p) for (_, h, w), p in zip(shapes, patch, strict=True))
            self.nfm = nn.ModuleList(NoiseFilter() for _ in range(4))
            self.sffm = SharedFusionBlock(
                tuple(s[0] for s in shapes),
                tokens,
                patch,
                dim=dim,
                heads=heads,
                ratio=ratio,
                depth_channels=DepthEncoder.channels,
            )
            self.sffm.zero_init_output()
        elif fusion in ("add", "nfm"):
            if fusion == "nfm":
                self.nfm = nn.ModuleList([NoiseFilter()])
            self.late = nn.Conv2d(DepthEncoder.channels[-1], c_last, 1)
            nn.init.zeros_(self.late.weight)
            nn.init.zeros_(self.late.bias)
        self.netvlad = NetVLAD(clusters, c_last, alpha=alpha)

    def trainable_state(self) -> dict[str, torch.Tensor]:
        """The state that a checkpoint keeps: everything but the frozen RGB backbone."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith("rgb.")}

    def local_features(self, rgb: torch.Tensor, depth: torch.Tensor | None) -> torch.Tensor:
        """F_fusion at the last level (F_R⁴ for ``fusion="none"``)."""
        fd = self.depth(depth) if self.fusion != "none" else None
        x = rgb
        for i in range(4):
            x = self.rgb.segment(i, x)
            if self.fusion == "sffm":
                d = fd[i]
                if d.shape[2:] != x.shape[2:]:  # odd sizes: the two branches round differently
                    d = F.interpolate(d, size=x.shape[2:], mode="bilinear", align_corners=False)
                x = self.sffm(i, x, self.nfm[i](d))
        if self.fusion in ("add", "nfm"):
            d = fd[-1]
            if self.fusion == "nfm":
                d = self.nfm[0](d)
            if d.shape[2:] != x.shape[2:]:
                d = F.interpolate(d, size=x.shape[2:], mode="bilinear", align_corners=False)
            x = x + self.late(d)
        return x

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor | None) -> torch.Tensor:
        return self.netvlad(self.local_features(rgb, depth))
