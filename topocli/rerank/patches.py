"""Patch-level NetVLAD descriptors (Hausler et al., Patch-NetVLAD, CVPR 2021, §3.2).

Each p × p window (stride s) of a feature map gets its own NetVLAD vector: the soft-assigned
residuals a_k(x_l)(x_l − c_k) summed over the window's locations, intra-normalised, L2-normalised,
then projected by the global descriptor's PCA-whitening and L2-normalised again, as Patch-NetVLAD
reuses the global WPCA for patches. The window sums of all windows of a size come from one
matrix product per map (see :func:`patch_descriptors_batch`).
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from torch.nn import functional as F

from topocli.nn.netvlad import NetVLAD


def patch_grid(
    h: int, w: int, size: int, stride: int, cell_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """(grid indices P × 2 as (x, y), window centres P × 2 in image pixels) of the windows."""
    ys = np.arange(0, h - size + 1, stride)
    xs = np.arange(0, w - size + 1, stride)
    gy, gx = np.meshgrid(ys, xs, indexing="ij")
    idx = np.stack([gx.ravel(), gy.ravel()], axis=1)
    centres = (idx + size / 2.0) * cell_px
    return idx, centres


@functools.lru_cache(maxsize=64)
def window_members(h: int, w: int, size: int, stride: int) -> torch.Tensor:
    """P × (H·W) 0/1 matrix: row j marks the cells of window j (``patch_grid`` order). Built once
    per map shape and patch size, not per query."""
    idx, _ = patch_grid(h, w, size, stride, 1.0)
    member = np.zeros((len(idx), h, w), np.float32)
    for j, (x0, y0) in enumerate(idx):
        member[j, y0 : y0 + size, x0 : x0 + size] = 1.0
    return torch.from_numpy(member.reshape(len(idx), h * w))


@torch.no_grad()
def patch_descriptors(
    layer: NetVLAD,
    fmap: torch.Tensor,
    sizes: tuple[int, ...],
    stride: int = 1,
    pca_mean: np.ndarray | None = None,
    pca_proj: np.ndarray | None = None,
) -> list[np.ndarray]:
    """For one D × H × W map: per patch size, a P × d float32 array of patch descriptors
    (windows larger than the map are clipped to the map)."""
    return patch_descriptors_batch(layer, fmap[None], sizes, stride, pca_mean, pca_proj)[0]


@torch.no_grad()
def patch_descriptors_batch(
    layer: NetVLAD,
    fmaps: torch.Tensor,
    sizes: tuple[int, ...],
    stride: int = 1,
    pca_mean: np.ndarray | None = None,
    pca_proj: np.ndarray | None = None,
) -> list[list[np.ndarray]]:
    """:func:`patch_descriptors` of B maps (B × D × H × W) at once: one WPCA product per patch
    size for the whole batch (per map, the product with the 20,480 × 512 WPCA matrix read the
    matrix from memory for only 49 rows; batching makes it a real matrix product).

    A window's residual sum Σ_l a_k(x_l)(x_l − c_k) = Σ_l a_k(x_l) x_l − c_k Σ_l a_k(x_l) is one
    matrix product per map, (S ⊙ a) x^T with the P × L window-membership matrix S, so the
    K·D × H × W residual maps are never formed; with one-pass normalisation and the WPCA mean
    folded into the product, 3× faster than box-filtering them on 2 cores (8 × 8 maps, K = 64,
    D = 320: 26–30 against 73–90 ms a map, measured side by side)."""
    x = fmaps
    if layer.normalize_input:
        x = F.normalize(x, dim=1)
    k, d = layer.num_clusters, layer.dim
    b, _, h, w = x.shape
    a = F.softmax(layer.conv(x), dim=1).flatten(2)  # B × K × L
    xt = x.flatten(2).transpose(1, 2)  # B × L × D
    out: list[list[np.ndarray]] = [[] for _ in range(b)]
    for p in sizes:
        p = min(p, h, w)
        sm = window_members(h, w, p, stride)  # P × L
        n_patch = sm.shape[0]
        chunk = max(1, int(64e6 // (n_patch * k * h * w * 4)))  # keep S ⊙ a under 64 MB
        parts = []
        for c0 in range(0, b, chunk):
            ac = a[c0 : c0 + chunk]
            weighted = sm[None, :, None, :] * ac[:, None]  # b' × P × K × L
            v = torch.bmm(weighted.reshape(len(ac), n_patch * k, h * w), xt[c0 : c0 + chunk])
            mass = torch.einsum("pl,bkl->bpk", sm, ac)  # Σ_l a_k over each window
            v = v.reshape(len(ac), n_patch, k, d)
            v.addcmul_(mass[..., None], layer.centroids.expand_as(v), value=-1.0)
            parts.append(v)
        v = torch.cat(parts) if len(parts) > 1 else parts[0]  # B × P × K × D
        # Intra-normalisation and the global L2 in one pass: the global norm after intra-
        # normalisation follows from the block norms alone.
        norms = torch.linalg.vector_norm(v, dim=3, keepdim=True)
        intra = 1.0 / norms.clamp(min=1e-12)
        total = (norms * intra).square().sum(dim=2, keepdim=True).sqrt().clamp(min=1e-12)
        v.mul_(intra / total)
        v = v.reshape(b * n_patch, k * d)
        if pca_proj is not None:  # torch, not numpy's BLAS (see PCAProjection.transform)
            proj = torch.from_numpy(pca_proj)
            shift = torch.from_numpy(pca_mean)[None] @ proj  # (v − μ)W = vW − μW
            v = F.normalize(v @ proj - shift, dim=1)
        v = v.reshape(b, n_patch, -1).numpy()
        for i in range(b):
            out[i].append(np.ascontiguousarray(v[i], dtype=np.float32))
    return out
