"""Graph and attention blocks of CSMG, TC-GAT and S2G, and the reciprocal-rank-fusion Bayes filter,
against references computed by hand (numpy only) on tiny inputs with hand-set weights: each test
fails when the block's equation is changed. The papers:

- CSMG: "A Scene Graph Encoding and Matching Network for UAV Visual Localization";
- TC-GAT: "Enhancing Visual Place Recognition with Multi-modal Features and Time-constrained
  Graph Attention Aggregation";
- S2G: Yoshida, Yamamoto, Wakayama, Hiroki, Tanaka, "Classification and Embedding of Semantic
  Scene Graphs for Active Cross-Domain Self-Localization".
"""

import math

import numpy as np
import pytest
import torch
from topocli_csmg.model import CSMGEncoder, cosine_triplet_loss, csmg_loss
from topocli_csmg.nonlocal_block import NonLocalBlock
from topocli_s2g.localizer import S2GNet, collate
from topocli_tcgat.model import SharedFusionBlock, tc_gat

from topocli.graph.model import Edge, MacroNode, MicroNode, TopoGraph
from topocli.methods.temporal.rrf import (
    MotionModel,
    fuse_views,
    reciprocal_ranks,
    relative_pose,
    rrf,
)

EYE2 = np.eye(2, dtype=np.float32)


def _softmax(a: np.ndarray) -> np.ndarray:
    e = np.exp(a - a.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def _sigmoid(a: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-a))


def _layer_norm(a: np.ndarray, eps: float = 1e-5) -> np.ndarray:
    mu = a.mean(axis=-1, keepdims=True)
    return (a - mu) / np.sqrt(((a - mu) ** 2).mean(axis=-1, keepdims=True) + eps)


def _gelu(a: np.ndarray) -> np.ndarray:
    return 0.5 * a * (1.0 + np.vectorize(math.erf)(a / math.sqrt(2.0)))


def _eye_(lin) -> None:
    """Identity weights (a Linear, or a 1 × 1 (transposed) convolution), zero bias."""
    with torch.no_grad():
        w = lin.weight
        w.copy_(torch.eye(w.shape[0], w.shape[1]).reshape(w.shape))
        lin.bias.zero_()


# -- CSMG ------------------------------------------------------------------------------------
def test_csmg_nonlocal_block_is_eq_1_softmax_over_maxpooled_keys_plus_residual():
    """CSMG Eq. (1): z_i = W_z y_i + x_i, y = softmax(xᵀ W_θ W_φ x̂) g(x̂), x̂ = maxpool(x).
    Two channels on a 2 × 4 map, θ = φ = g = W_z = identity (W_z's batch norm the identity too):
    the 2 × 2 max pool leaves two keys, x̂_0 = (1, 1) and x̂_1 = (2, 0). Position (0, 0), x = (1, 0):
    logits (1, 2), softmax (0.2689, 0.7311), y = 0.2689·(1, 1) + 0.7311·(2, 0) = (1.7311, 0.2689),
    z = y + x = (2.7311, 0.2689). Every position is computed the same way with numpy."""
    block = NonLocalBlock(2, inter=2).eval()
    for conv in (block.theta, block.phi, block.g, block.w_z[0]):
        _eye_(conv)
    bn = block.w_z[1]
    with torch.no_grad():
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0)
        bn.weight.fill_(math.sqrt(1.0 + bn.eps))  # BN(y) = y
        bn.bias.zero_()
    x = np.array(
        [[[1, 0, 0, 2], [0, 0, 1, 0]], [[0, 1, 0, 0], [1, 0, 0, -1]]], dtype=np.float32
    )  # C × H × W
    with torch.no_grad():
        got = block(torch.from_numpy(x)[None]).numpy()[0]
    feats = x.reshape(2, -1).T  # N × C, row-major positions
    keys = x.reshape(2, 2, 2, 2).max(axis=(1, 3)).T  # the 2 × 2 max pool: M × C
    assert keys.tolist() == [[1, 1], [2, 0]]
    y = _softmax(feats @ keys.T) @ keys
    want = (y + feats).T.reshape(x.shape)
    assert got == pytest.approx(want, abs=1e-5)
    assert got[:, 0, 0] == pytest.approx([2.7311, 0.2689], abs=1e-4)


def test_csmg_encoder_is_eq_4_5_masked_similarity_sums_sorted_by_share():
    """CSMG Eq. (4)-(5): X*(k, i) = ReLU(c_kᵀ x_i) ⊙ x_i, d_k = Σ_i X*(k, i), on L2-normalised
    features; the nodes sorted by their share of the image (§III-D), Eq. (7)'s positions the
    mean (row, column) above the threshold. Centroids e_1, e_2; a 2 × 2 map with features
    (2, 0), (0, 3), (3, 4), (−1, 0), normalised (1, 0), (0, 1), (0.6, 0.8), (−1, 0). S = [[1, 0,
    0.6, 0], [0, 1, 0.8, 0]] (the last feature is masked out by the ReLU): d_1 = (1.36, 0.48),
    d_2 = (0.48, 1.64). Centroid 2 is the best match of two positions, centroid 1 of one, the
    last position of none: order (2, 1), shares (1/2, 1/4). Threshold mean + std: only the
    strongest position of each row counts, node positions (0.25, 0.75) and (0.25, 0.25) (cell
    centres on the unit square). f = [d_2 / ‖d_2‖, d_1 / ‖d_1‖] / √2."""
    enc = CSMGEncoder(clusters=2, dim=2)
    enc.init_from_centroids(EYE2)
    x = np.array([[2, 0], [0, 3], [3, 4], [-1, 0]], dtype=np.float32).T.reshape(1, 2, 2, 2)
    with torch.no_grad():
        g = enc(torch.from_numpy(x))
    d1, d2 = np.array([1.36, 0.48]), np.array([0.48, 1.64])
    assert g.order[0].tolist() == [1, 0]
    assert g.phi[0].numpy() == pytest.approx(np.stack([d2, d1]), abs=1e-5)
    assert g.share[0].numpy() == pytest.approx([0.5, 0.25])
    assert g.positions[0].numpy() == pytest.approx(np.array([[0.25, 0.75], [0.25, 0.25]]))
    want_f = np.concatenate([d2 / np.linalg.norm(d2), d1 / np.linalg.norm(d1)]) / math.sqrt(2)
    assert g.f[0].numpy() == pytest.approx(want_f, abs=1e-5)


def test_csmg_loss_is_eq_9_cosine_triplet_and_eq_10_its_beta_mix():
    """CSMG Eq. (9): L_cos = Σ_j l(min_i(1 − cos(f^a, f^p_i)) + α + cos(f^a, f^n_j)), l(x) =
    max(x, 0) (averaged over the batch), and Eq. (10): L = β L_cos^Ω + (1 − β) L_cos. α = 0.1.
    Anchor (1, 0), positives (2, 2), (0, 3): best 1 − cos = 1 − 0.7071 = 0.2929; negatives
    (1, −1), (−2, 0): l(0.2929 + 0.1 + 0.7071) + l(0.2929 + 0.1 − 1) = 1.1. Anchor (0, 2),
    positives (0, 1), (1, 0): 0; negatives (1, 1), (0, −1): 0.8071 + 0. Mean 0.95355. The second
    triple (a = p, n ⟂ a) gives 0.1 for both anchors, so β = 0.7: 0.7·0.95355 + 0.3·0.1."""
    t = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    a = t([[1, 0], [0, 2]])
    pos = t([[[2, 2], [0, 3]], [[0, 1], [1, 0]]])
    negs = t([[[1, -1], [-2, 0]], [[1, 1], [0, -1]]])
    r = 1 / math.sqrt(2)
    want = ((1 - r + 0.1 + r) + (0 + 0.1 + r)) / 2
    assert want == pytest.approx(0.95355, abs=1e-5)
    assert cosine_triplet_loss(a, pos, negs, 0.1).item() == pytest.approx(want, abs=1e-6)
    fa = t([[1, 0], [0, 1]])
    f = (fa, fa[:, None], t([[[0, 1]], [[1, 0]]]))
    got = csmg_loss((a, pos, negs), f, beta=0.7, margin=0.1).item()
    assert got == pytest.approx(0.7 * want + 0.3 * 0.1, abs=1e-6)


# -- TC-GAT ----------------------------------------------------------------------------------
def test_tcgat_fusion_block_is_eq_4_pre_norm_transformer_with_two_residuals():
    """TC-GAT Eq. (4): z' = MHSA(LN(z)) + z, F̄_D = MLP(LN(z')) + z', F_fusion = F_R + F̄_D,
    with z the cross-attention of Eq. (3). One level of C = C' = 4 channels on a 1 × 3 map,
    1 × 1 patches, identity patch embeddings, zero position embeddings, one head, r = 1 (the
    reference points are the token centres, zero offsets: Z̄_D = Z_D), identity projections
    everywhere, an MLP of identity linears around the GELU. So z = σ(Z_R Z_Dᵀ / 2) Z_D,
    MHSA(y) = softmax(y yᵀ / 2) y, MLP(u) = GELU(u), LN without affine; computed with numpy."""
    block = SharedFusionBlock((4,), (3,), (1,), dim=4, heads=1, ratio=1, mlp_ratio=1.0).eval()
    cross = block.cross
    for lin in (
        block.embed_r[0], block.embed_d[0], block.unembed[0], cross.q, cross.k, cross.v,
        cross.out, block.mhsa.out_proj, block.mlp[0], block.mlp[2],
    ):  # fmt: skip
        _eye_(lin)
    with torch.no_grad():
        block.pos[0].zero_()
        cross.offset[2].weight.zero_()
        cross.offset[2].bias.zero_()
        block.mhsa.in_proj_weight.copy_(torch.eye(4).repeat(3, 1))
        block.mhsa.in_proj_bias.zero_()
    rng = np.random.default_rng(4)
    fr = rng.normal(size=(1, 4, 1, 3)).astype(np.float32)
    fd = rng.normal(size=(1, 4, 1, 3)).astype(np.float32)
    with torch.no_grad():
        got = block(0, torch.from_numpy(fr), torch.from_numpy(fd)).numpy()
    zr, zd = fr[0].reshape(4, 3).T, fd[0].reshape(4, 3).T  # N × C'
    z = _sigmoid(zr @ zd.T / 2.0) @ zd
    y = _layer_norm(z)
    z1 = _softmax(y @ y.T / 2.0) @ y + z
    fbar = _gelu(_layer_norm(z1)) + z1
    want = fr + fbar.T.reshape(1, 4, 1, 3)
    assert got == pytest.approx(want, abs=1e-5)


def test_tcgat_aggregation_is_eq_5_to_7_with_soft_time_labels():
    """TC-GAT Eq. (5)-(7): e_ij = ‖v_i − v_j‖, soft time labels t_ij = |t_i − t_j| / Σ_k |t_i − t_k|,
    α_ij = (exp(−e_ij² / η) / t_ij) / Σ_k (exp(−e_ik² / η) / t_ik) over the other nodes,
    v̄_i = (1 − θ) v_i + θ Σ_k α_ik v_k. Nodes (0, 0), (1, 0), (0, 2) at t = 0, 1, 3; η = 1,
    θ = 0.25. Node 0: t_01 = 1/4, t_02 = 3/4, weights 4e^−1 = 1.4715 and (4/3)e^−4 = 0.0244,
    α = (0.9837, 0.0163), v̄_0 = 0.25·(0.9837, 2·0.0163) = (0.2459, 0.0082). Node 1: t = (1/3,
    2/3), e² = (1, 5); node 2: t = (3/5, 2/5), e² = (4, 5). Without the time labels node 0's
    α = (0.9526, 0.0474). (The row sum that makes t_ij "soft" cancels in α's own row
    normalisation, so no output can tell whether it is applied.)"""
    v = np.array([[0, 0], [1, 0], [0, 2]], dtype=np.float64)
    t = np.array([0.0, 1.0, 3.0])
    e2 = ((v[:, None] - v[None]) ** 2).sum(-1)
    gap = np.abs(t[:, None] - t[None])
    soft = gap / gap.sum(1, keepdims=True)
    off = ~np.eye(3, dtype=bool)

    def refine(w: np.ndarray) -> np.ndarray:
        w = np.where(off, w, 0.0)
        return 0.75 * v + 0.25 * (w / w.sum(1, keepdims=True)) @ v

    with np.errstate(divide="ignore"):
        want = refine(np.exp(-e2) / soft)
    assert want[0] == pytest.approx([0.2459, 0.0082], abs=1e-4)
    got = tc_gat(torch.from_numpy(v), torch.from_numpy(t), theta=0.25, eta=1.0).numpy()
    assert got == pytest.approx(want, abs=1e-9)
    plain = tc_gat(torch.from_numpy(v), None, theta=0.25, eta=1.0, use_time=False).numpy()
    assert plain == pytest.approx(refine(np.exp(-e2)), abs=1e-9)
    assert plain[0] == pytest.approx([0.25 * 0.9526, 0.25 * 0.0474 * 2], abs=1e-4)


# -- S2G -------------------------------------------------------------------------------------
def test_s2g_gcn_layer_sums_self_and_neighbours_then_fc_relu_mean_readout():
    """S2G §3.2 (the code's reading): h_i' = ReLU(W (h_i + Σ_{j ∈ N(i)} h_j) + b), the node
    features averaged, a fully connected layer gives the place logits. The path 0 – 1 – 2 with
    x = (1, 0), (0, 1), (2, 1); W = [[1, −1], [0, 2]], b = (−0.5, −1): the sums (1, 1), (3, 2),
    (2, 2) give W s + b = (−0.5, 1), (0.5, 3), (−0.5, 3), ReLU (0, 1), (0.5, 3), (0, 3), mean
    (1/6, 7/3) = the logits (identity output layer). A second graph in the batch, one node
    (1, 1) without edges: ReLU((−0.5, 1)) = (0, 1)."""
    net = S2GNet(d_in=2, hidden=2, layers=1, n_classes=2)
    with torch.no_grad():
        net.convs[0].weight.copy_(torch.tensor([[1.0, -1.0], [0.0, 2.0]]))
        net.convs[0].bias.copy_(torch.tensor([-0.5, -1.0]))
    _eye_(net.out)
    path = (np.array([[1, 0], [0, 1], [2, 1]], np.float32), np.array([[0, 1], [1, 2]], np.int64))
    lone = (np.array([[1, 1]], np.float32), np.zeros((0, 2), np.int64))
    with torch.no_grad():
        got = net(*collate([path, lone])).numpy()
    assert got == pytest.approx(np.array([[1 / 6, 7 / 3], [0.0, 1.0]]), abs=1e-6)


# -- the reciprocal-rank-fusion Bayes filter --------------------------------------------------
def test_reciprocal_rank_fusion_is_one_over_k_plus_rank_ties_sharing_the_best_rank():
    """S2G §3.2 replaces the Bayes rule by reciprocal rank fusion (Cormack, Clarke & Büttcher,
    SIGIR 2009): RRF(d) = Σ_r 1 / (k + r(d)), rank 1 = best. Scores (0.3, 0.9, 0.3, 0.1), k = 1:
    ranks (2, 1, 2, 4) (the tie takes the best rank, the next rank is 4, not 3), 1 / (1 + r) =
    (1/3, 1/2, 1/3, 1/5); fused with (0.0, 0.5, 1.0, 0.2) (ranks 4, 2, 1, 3): (1/3 + 1/5,
    1/2 + 1/3, 1/3 + 1/2, 1/5 + 1/4)."""
    a, b = np.array([0.3, 0.9, 0.3, 0.1]), np.array([0.0, 0.5, 1.0, 0.2])
    assert reciprocal_ranks(a, 1.0) == pytest.approx([1 / 3, 1 / 2, 1 / 3, 1 / 5])
    want = [1 / 3 + 1 / 5, 1 / 2 + 1 / 3, 1 / 3 + 1 / 2, 1 / 5 + 1 / 4]
    assert rrf([a, b], 1.0) == pytest.approx(want)


def _three_places():
    """Places 0, 1, 2 at x = 0, 1, 2 m, two views each (yaw 0 and π): micro 2p + (0 | 1)."""
    macros = [
        MacroNode(
            id=p,
            position=(float(p), 0.0, 0.0),
            kind="keyframe",
            views=[MicroNode(id=2 * p + k, macro=p, yaw=k * math.pi) for k in (0, 1)],
        )
        for p in range(3)
    ]
    return TopoGraph(macros, [Edge(0, 1, 1.0), Edge(1, 2, 1.0)])


def test_rrf_motion_model_shifts_each_hypothesis_by_the_odometry_in_its_own_heading():
    """S2G §3.2: a noise-free motion model (a move shifts the belief exactly, no marginalisation)
    with an RRF update. The camera is now at x = 2 facing +x and was at x = 1 (odometry: 1 m
    behind, dx = −1). A hypothesis carries the step back along its own heading: "place 2, yaw 0"
    (micro 4) was at place 1 yaw 0 (micro 2); "place 0, yaw π" (micro 1) was 1 m towards +x,
    at place 1 yaw π (micro 3); "place 0, yaw 0" was at x = −1, off the map (radius 0.6 m).
    Turning by π maps each view to the other view of its place. With k = 0, ranks of the
    current scores (0.1, 0.2, 0.3, 0.4, 0.9, 0.5) are (6, 5, 4, 3, 1, 2) and of the earlier ones
    (0.5, 0, 0.9, 0.1, 0.2, 0.3) are (2, 6, 1, 5, 4, 3); the fused belief per micro node:
    0: 1/6 (no source), 1: 1/5 + 1/5 (from 3), 2: 1/4 + 1/2 (from 0), 3: 1/3 + 1/3 (from 5),
    4: 1 + 1 (from 2), 5: 1/2 (its source, x = 3, is off the map). Without motion the two
    reciprocal-rank vectors are summed node by node."""
    mm = MotionModel(_three_places(), radius=0.6, resolution=0.5, headings=2)
    now, then = (2.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)
    assert relative_pose(now, then) == pytest.approx((-1.0, 0.0, 0.0))
    assert mm.state_micro[:6].tolist() == [0, 1, 2, 3, 4, 5]  # each micro node is a state
    assert mm.implied(-1.0, 0.0, 0.0)[:6].tolist() == [-1, 3, 0, 5, 2, -1]
    assert mm.implied(0.0, 0.0, math.pi)[:6].tolist() == [1, 0, 3, 2, 5, 4]
    rr_now = reciprocal_ranks(np.array([0.1, 0.2, 0.3, 0.4, 0.9, 0.5]), 0.0)
    rr_then = reciprocal_ranks(np.array([0.5, 0.0, 0.9, 0.1, 0.2, 0.3]), 0.0)
    assert rr_then == pytest.approx([1 / 2, 1 / 6, 1, 1 / 5, 1 / 4, 1 / 3])
    fused = fuse_views(mm, now, rr_now, [(then, rr_then)])
    assert fused == pytest.approx([1 / 6, 2 / 5, 3 / 4, 2 / 3, 2.0, 1 / 2])
    still = fuse_views(None, now, rr_now, [(then, rr_then)])
    assert still == pytest.approx(
        [1 / 6 + 1 / 2, 1 / 5 + 1 / 6, 1 / 4 + 1, 1 / 3 + 1 / 5, 1 + 1 / 4, 1 / 2 + 1 / 3]
    )
