"""Patch-level NetVLAD descriptors (Hausler et al., Patch-NetVLAD, CVPR 2021, §3.2).

Each p × p window (stride s) of a feature map gets its own NetVLAD vector: the soft-assigned
residuals a_k(x_l)(x_l − c_k) summed over the window's locations, intra-normalised, L2-normalised,
then projected by the global descriptor's PCA-whitening and L2-normalised again, as Patch-NetVLAD
reuses the global WPCA for patches. Window sums are computed for all windows at once by box
filtering (average pooling times p²) over the K·D × H × W residual maps.
"""

from __future__ import annotations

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
    size for the whole batch. Measured on 2 cores: per map, the product with the 20,480 × 512
    WPCA matrix read the matrix from memory for only 49 rows; batching 32 maps makes it a real
    matrix product."""
    x = fmaps
    if layer.normalize_input:
        x = F.normalize(x, dim=1)
    a = F.softmax(layer.conv(x), dim=1)  # B × K × H × W
    k, d = layer.num_clusters, layer.dim
    b, _, h, w = x.shape
    # Residual contributions a_k(x_l) (x_l - c_k) as a B × (K·D) × H × W stack.
    res = (a[:, :, None] * (x[:, None] - layer.centroids[None, :, :, None, None])).reshape(
        b, k * d, h, w
    )
    out: list[list[np.ndarray]] = [[] for _ in range(b)]
    for p in sizes:
        p = min(p, h, w)
        v = F.avg_pool2d(res, kernel_size=p, stride=stride) * (p * p)  # window sums
        n_patch = v.shape[2] * v.shape[3]
        v = v.reshape(b, k, d, n_patch).permute(0, 3, 1, 2)  # B × P × K × D
        v = F.normalize(v, dim=3).reshape(b * n_patch, k * d)
        v = F.normalize(v, dim=1)
        if pca_proj is not None:  # torch, not numpy's BLAS (see PCAProjection.transform)
            v = F.normalize((v - torch.from_numpy(pca_mean)) @ torch.from_numpy(pca_proj), dim=1)
        v = v.reshape(b, n_patch, -1).numpy()
        for i in range(b):
            out[i].append(np.ascontiguousarray(v[i], dtype=np.float32))
    return out
