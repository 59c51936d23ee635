"""Matching patch descriptors and scoring geometric consistency (Patch-NetVLAD §3.3–3.4).

- mutual nearest neighbours between query and candidate patch descriptors;
- ``GC``: RANSAC homography between the matched window centres (OpenCV), score = inliers /
  query patches (at least four matches, else 0);
- ``s-GC`` (rapid spatial scoring): with d_i the grid displacement of match i and d̄ their mean,
  score = Σ_i [(x_max − |d_i,x − d̄_x|)² + (y_max − |d_i,y − d̄_y|)²] / query patches, x_max and
  y_max the largest window indices — large when matches move together, no sampling;
- multi-scale fusion: each patch size's scores standardised over the candidates of a query, then
  summed with weights (performance configuration: sizes 2, 5, 8 with 0.45, 0.15, 0.4).
"""

from __future__ import annotations

import cv2
import numpy as np


def mutual_nearest_neighbours(q: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i in q, j in c) that are each other's nearest neighbour (cosine), listed in
    candidate-patch order as the reference matcher lists them (RANSAC's result depends on the
    order of its points, so the same pairs in another order can give another inlier count)."""
    sim = q @ c.T
    fw = np.argmax(sim, axis=1)  # best candidate patch for each query patch
    bw = np.argmax(sim, axis=0)  # best query patch for each candidate patch
    j = np.flatnonzero(fw[bw] == np.arange(len(c)))
    return bw[j], j


def ransac_score(q_pts: np.ndarray, c_pts: np.ndarray, n_query: int, threshold_px: float) -> float:
    if len(q_pts) < 4:
        return 0.0
    _, mask = cv2.findHomography(
        c_pts.astype(np.float32),
        q_pts.astype(np.float32),
        cv2.RANSAC,
        ransacReprojThreshold=threshold_px,
    )
    return 0.0 if mask is None else float(mask.sum()) / n_query


def rapid_spatial_score(
    q_idx: np.ndarray, c_idx: np.ndarray, n_query: int, grid_max: tuple[int, int]
) -> float:
    if len(q_idx) == 0:
        return 0.0
    disp = c_idx.astype(np.float64) - q_idx.astype(np.float64)
    res = np.abs(disp - disp.mean(axis=0))
    return float(
        (((grid_max[0] - res[:, 0]) ** 2) + ((grid_max[1] - res[:, 1]) ** 2)).sum() / n_query
    )


def fuse_scales(per_scale: np.ndarray, weights: tuple[float, ...]) -> np.ndarray:
    """C × S scores (higher better) → C fused scores: standardise each scale over candidates."""
    per_scale = np.asarray(per_scale, dtype=np.float64)
    std = per_scale.std(axis=0)
    z = np.where(std > 0, (per_scale - per_scale.mean(axis=0)) / np.where(std > 0, std, 1.0), 0.0)
    return z @ np.asarray(weights, dtype=np.float64)
