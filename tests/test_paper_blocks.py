"""Paper blocks against references computed by hand on tiny inputs, independently of the code
under test: each test fails when the block's equation is changed."""

import math

import numpy as np
import pytest
import torch


def test_patchnetvlad_fusion_standardises_each_scale_before_weighting():
    """Patch-NetVLAD (Hausler et al., CVPR 2021) §3.5: each patch size's scores are normalised
    over the candidates of a query, then summed with the scale weights. Two candidates, two
    scales: standardised, scale 1 gives z = (−1, +1) and scale 2 z = (+1, −1), so with weights
    0.6 / 0.4 the fused scores are (−0.2, +0.2) — candidate 1 first. Weighting the raw scores
    instead would give (40, 36.6): candidate 0 first."""
    from topocli.methods.rerank.scoring import fuse_scales

    fused = fuse_scales(np.array([[0.0, 100.0], [1.0, 90.0]]), (0.6, 0.4))
    assert fused == pytest.approx([-0.2, 0.2])
    # three candidates: z of scale 1 = (−√1.5, 0, √1.5), of scale 2 = (−√1.5, √1.5, 0)
    fused = fuse_scales(np.array([[1.0, 10.0], [2.0, 30.0], [3.0, 20.0]]), (0.45, 0.55))
    r = math.sqrt(1.5)
    assert fused == pytest.approx([-r, 0.55 * r, 0.45 * r])
    # a scale on which every candidate scores the same carries no evidence
    assert fuse_scales(np.array([[1.0, 7.0], [3.0, 7.0]]), (0.5, 0.5)) == pytest.approx([-0.5, 0.5])


def test_ransac_score_counts_inliers_of_a_homography_over_query_patches():
    """Patch-NetVLAD §3.4 (GC): inliers of a RANSAC homography between matched patch centres,
    divided by the query's patch count. Eight matches on one translation and two far off it:
    8 inliers of 20 query patches."""
    from topocli.methods.rerank.scoring import ransac_score

    q = np.array([[0, 0], [10, 0], [0, 10], [10, 10], [5, 5], [20, 0], [0, 20], [20, 20]], float)
    c = q + np.array([3.0, -2.0])
    q_all = np.vstack([q, [[100.0, 0.0], [0.0, 100.0]]])
    c_all = np.vstack([c, [[0.0, 90.0], [95.0, 3.0]]])
    assert ransac_score(q_all, c_all, n_query=20, threshold_px=1.5) == pytest.approx(8 / 20)
    assert ransac_score(q[:3], c[:3], n_query=20, threshold_px=1.5) == 0.0  # < 4 matches


def test_tcgat_cross_attention_is_eq_2_and_3_sigmoid_not_softmax():
    """The RGB-D TC-GAT paper's Eq. (2)-(3): K, V from the depth sequence sampled at the
    reference points p + Δp, attention weights σ(Q Kᵀ / √d) — a sigmoid, not a softmax. With
    identity projections and zero offsets, two reference points on four tokens sit at −0.5 and
    +0.5, i.e. halfway between tokens 0 and 1 and between tokens 2 and 3 (linear interpolation,
    grid edges at ±1); the output is then computed here with numpy alone."""
    from topocli_tcgat.model import DeformableCrossAttention

    torch.manual_seed(0)
    att = DeformableCrossAttention(dim=4, heads=1, ratio=2)
    with torch.no_grad():
        for lin in (att.q, att.k, att.v, att.out):
            lin.weight.copy_(torch.eye(4))
            lin.bias.zero_()
        att.offset[2].weight.zero_()  # Δp = tanh(0) = 0
        att.offset[2].bias.zero_()
    rng = np.random.default_rng(1)
    zr = rng.normal(size=(1, 4, 4)).astype(np.float32)
    zd = rng.normal(size=(1, 4, 4)).astype(np.float32)
    with torch.no_grad():
        got = att(torch.from_numpy(zr), torch.from_numpy(zd)).numpy()[0]
    zd_bar = np.stack([(zd[0, 0] + zd[0, 1]) / 2, (zd[0, 2] + zd[0, 3]) / 2])
    logits = zr[0] @ zd_bar.T / math.sqrt(4)
    want = (1 / (1 + np.exp(-logits))) @ zd_bar
    assert got == pytest.approx(want, abs=1e-5)
    softmax = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    assert not np.allclose(got, softmax @ zd_bar, atol=1e-3)  # the two readings differ here
