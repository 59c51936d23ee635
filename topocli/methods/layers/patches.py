"""Patch-level NetVLAD descriptors (Hausler et al., Patch-NetVLAD, CVPR 2021, §3.2).

Each p × p window (stride s) of a feature map gets its own NetVLAD vector: the soft-assigned
residuals a_k(x_l)(x_l − c_k) summed over the window's locations, intra-normalised, L2-normalised,
then projected by the global descriptor's PCA-whitening and L2-normalised again, as Patch-NetVLAD
reuses the global WPCA for patches. The window sums of every window come from integral images
(see :func:`patch_descriptors_batch`).
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch
from torch.nn import functional as F

from topocli.methods.layers.netvlad import NetVLAD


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


@torch.no_grad()
def patch_descriptors(
    layer: NetVLAD,
    fmap: torch.Tensor,
    sizes: tuple[int, ...],
    stride: int = 1,
    pca_mean: np.ndarray | None = None,
    pca_proj: np.ndarray | None = None,
    pca_bias: np.ndarray | None = None,
) -> list[np.ndarray]:
    """For one D × H × W map: per patch size, a P × d float32 array of patch descriptors
    (windows larger than the map are clipped to the map)."""
    batch = patch_descriptors_batch(layer, fmap[None], sizes, stride, pca_mean, pca_proj, pca_bias)
    return batch[0]


@contextlib.contextmanager
def flush_denormals():
    """Subnormal floats flushed to zero inside (restored after).

    The soft assignment's sharpness α = 100 leaves many assignments below 1e-38, and residual
    sums built from them are subnormal; x86 handles those in microcode, tens of times slower
    than normal floats. Flushing changes no result that matters (values below 1e-38 of unit
    vectors) and is measured in ``benchmarks/rerank_denormals.py``.
    """
    # set_flush_denormal returns whether the CPU supports it, not the previous mode, and torch
    # has no getter: restore the default (off), or numpy in this thread would flush too
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


@torch.no_grad()
def patch_descriptors_batch(
    layer: NetVLAD,
    fmaps: torch.Tensor,
    sizes: tuple[int, ...],
    stride: int = 1,
    pca_mean: np.ndarray | None = None,
    pca_proj: np.ndarray | None = None,
    pca_bias: np.ndarray | None = None,
    budget_bytes: int = 256 * 2**20,
) -> list[list[np.ndarray]]:
    """:func:`patch_descriptors` of B maps (B × D × H × W) at once.

    A window's residual sum Σ_l a_k(x_l)(x_l − c_k) = Σ_l a_k(x_l) x_l − c_k Σ_l a_k(x_l) is, for
    every window at once, one batched product of its p² assignments (K × p²) with its p²
    descriptors (p² × D): P·K·D·p² multiply-adds, linear in the map size, where a
    window-membership product over the whole map (our earlier form) is quadratic (a 30 × 40 map
    has 1,131 windows of size 2). Unlike the reference's integral image, the sums are exact:
    differences of running sums leave float32 noise in clusters absent from a window, which
    intra-normalisation blows up to unit vectors. Maps go through in chunks whose unfolded
    windows stay under ``budget_bytes``; the WPCA product runs once per patch size a chunk.
    """
    x = fmaps
    if layer.normalize_input:
        x = F.normalize(x, dim=1)
    k, d = layer.num_clusters, layer.dim
    b, _, h, w = x.shape
    out: list[list[np.ndarray]] = [[] for _ in range(b)]
    proj = shift = None
    if pca_proj is not None:  # torch, not numpy's BLAS (see PCAProjection.transform)
        proj = torch.from_numpy(pca_proj).to(fmaps.device)
        shift = torch.from_numpy(pca_mean).to(fmaps.device)[None] @ proj  # (v − μ)W = vW − μW
        if pca_bias is not None:  # a published WPCA: W v + b
            shift = shift - torch.from_numpy(pca_bias).to(fmaps.device)[None]
    with flush_denormals():
        a_all = F.softmax(layer.conv(x), dim=1)  # B × K × H × W
        for p in sizes:
            p = min(p, h, w)
            n_patch = ((h - p) // stride + 1) * ((w - p) // stride + 1)
            per_map = n_patch * (k * d + (k + d) * p * p) * 4
            chunk = max(1, int(budget_bytes // per_map))
            for c0 in range(0, b, chunk):
                xc, ac = x[c0 : c0 + chunk], a_all[c0 : c0 + chunk]
                n = len(xc)
                # windows in patch_grid order (row-major over y, then x)
                xw = F.unfold(xc, p, stride=stride).reshape(n, d, p * p, n_patch)
                aw = F.unfold(ac, p, stride=stride).reshape(n, k, p * p, n_patch)
                xw = xw.permute(0, 3, 2, 1).reshape(n * n_patch, p * p, d)
                aw = aw.permute(0, 3, 1, 2).reshape(n * n_patch, k, p * p)
                v = torch.bmm(aw, xw)  # Σ_l a_k x_l, (n·P) × K × D
                v.addcmul_(aw.sum(dim=2, keepdim=True), layer.centroids, value=-1.0)
                # Intra-normalisation and the global L2 in one pass: the global norm after
                # intra-normalisation follows from the block norms alone.
                norms = torch.linalg.vector_norm(v, dim=2, keepdim=True)
                intra = 1.0 / norms.clamp(min=1e-12)
                total = (norms * intra).square().sum(dim=1, keepdim=True).sqrt().clamp(min=1e-12)
                v = (v * (intra / total)).reshape(n * n_patch, k * d)
                if proj is not None:
                    v = F.normalize(v @ proj - shift, dim=1)
                v = v.reshape(n, n_patch, -1).cpu().numpy()
                for i in range(n):
                    out[c0 + i].append(np.ascontiguousarray(v[i], dtype=np.float32))
    return out
