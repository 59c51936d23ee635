"""GRNN, MLF and GOLN blocks against references computed by hand on tiny inputs.

Paper: S. Felicioni, B. M. Rizzo, C. Tortorici, G. Costante, "Vision-based Topological
Localization for MAVs" (below: "the MAV paper"). Every expected value here is worked out by hand
(the docstrings give the numbers) or with numpy alone from weights set in the test; nothing is
rebuilt from the modules under test, so a test fails when a block's equation is changed.

The hand graphs: A is the path of places 0 - 1 - 2 with two views each (yaw 0 and π), micro
node 2·i + j for view j of place i; B is the pair of places 0 - 1 with one view each. In a batch
[A, B], A holds rows 0-5 and B rows 6-7.
"""

import math

import numpy as np
import pytest
import sklearn.decomposition  # noqa: F401 - loaded here, not in a test: the PCA imports it lazily
import torch
from helpers import log_softmax_per_graph, make_graph
from torch import nn

from topocli.methods.layers.graph import GraphBatch

# -- hand-written graph structure ---------------------------------------------------------------
# Alg. 2: N_i = X_V[z, :, :] for every z with e_iz ∈ E; micro node (i, j) averages itself and
# every view of every adjacent place (not the other views of its own place).
NEIGH_A = {0: (0, 2, 3), 1: (1, 2, 3), 2: (2, 0, 1, 4, 5), 3: (3, 0, 1, 4, 5), 4: (4, 2, 3)}
NEIGH_A[5] = (5, 2, 3)
NEIGH_B = {0: (0, 1), 1: (1, 0)}
S6 = 1 / math.sqrt(6)  # Â = D̃^{-1/2}(A + I)D̃^{-1/2} of A's places: degrees with self loop 2, 3, 2
AHAT_A_MACRO = np.array([[1 / 2, S6, 0], [S6, 1 / 3, S6], [0, S6, 1 / 2]])
AHAT_B = np.full((2, 2), 1 / 2)


def _graphs():
    return make_graph(3, [(0, 1), (1, 2)], views=2), make_graph(2, [(0, 1)], views=1)


def _mean_matrix(neigh: dict) -> np.ndarray:
    m = np.zeros((len(neigh), len(neigh)))
    for a, cols in neigh.items():
        m[a, list(cols)] = 1 / len(cols)
    return m


def _ahat_a() -> np.ndarray:
    """Â of graph A on its micro nodes: view j of place i exchanges state with view j of each
    adjacent place (Z ∈ ℝ^{M×4×512}: one GCN over the places, per view)."""
    out = np.zeros((6, 6))
    for i in range(3):
        for z in range(3):
            for j in range(2):
                out[2 * i + j, 2 * z + j] = AHAT_A_MACRO[i, z]
    return out


def _block_diag(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros((len(a) + len(b),) * 2)
    out[: len(a), : len(a)], out[len(a) :, len(a) :] = a, b
    return out


MEAN_AB = _block_diag(_mean_matrix(NEIGH_A), _mean_matrix(NEIGH_B))
AHAT_AB = _block_diag(_ahat_a(), AHAT_B)
SEG_AB = np.array([0] * 6 + [1] * 2)


# -- weights set by hand, reference maths in numpy -------------------------------------------------
def _t(a) -> torch.Tensor:
    return torch.tensor(np.asarray(a, dtype=np.float32))


def _set_linear(lin: nn.Linear, w, b) -> None:
    with torch.no_grad():
        lin.weight.copy_(_t(w))
        lin.bias.copy_(_t(b))


def _set_mlp(mlp: nn.Sequential, w1, b1, w2, b2) -> None:
    """The MAV paper's Φ (§III-C2): Linear → ReLU → Dropout → Linear."""
    _set_linear(mlp[0], w1, b1)
    _set_linear(mlp[3], w2, b2)


def _np_mlp(x: np.ndarray, p) -> np.ndarray:
    w1, b1, w2, b2 = p
    return np.maximum(x @ np.asarray(w1).T + b1, 0) @ np.asarray(w2).T + b2


def _relu_copy(d_in: int, hidden: int) -> tuple:
    """Φ(x) = ReLU(x): the first layer copies x into the hidden units, the second reads it."""
    w1 = np.zeros((hidden, d_in))
    w1[:d_in, :d_in] = np.eye(d_in)
    return w1, np.zeros(hidden), w1.T.copy(), np.zeros(d_in)


X_A = np.array([[1, -2], [3, 0], [-1, 2], [2, 2], [0, -4], [4, 1]], dtype=float)
X_B = np.array([[-1, -1], [2, -3]], dtype=float)
U_AB = np.array([[1, -1], [2, 3]], dtype=float)


# -- 1. GRNN node model and global model (Alg. 2, Alg. 3) ------------------------------------------
def test_grnn_node_model_averages_phi_v_of_self_and_every_view_of_adjacent_places():
    """The MAV paper, Alg. 2 and §III-B2: X̃[i, j] = mean of Φ^v over X[i, j] and its neighbours
    N_i = X[z, :, :] (e_iz ∈ E) — each fed through Φ^v *separately*, then averaged; ρ^{u→v}
    replicates u over the graph's micro nodes; X' = Φ^{v,u}([X; X̃; ρ^{u→v}(u)]).

    Hand weights: Φ^v(x) = ReLU(x); Φ^{v,u}'s hidden layer copies its input and its output
    layer reads ReLU(x) + 2·X̃ + 3·ReLU(u). On graph A with u = (1, −1), micro node 0 averages
    ReLU of nodes 0, 2, 3: ((1, 0) + (0, 2) + (2, 2)) / 3 = (1, 4/3), so X'[0] = (1, 0) +
    (2, 8/3) + (3, 0) = (6, 8/3). Node 2 (middle place) averages nodes 2, 0, 1, 4, 5:
    (8, 3) / 5, X'[2] = (0, 2) + (3.2, 1.2) + (3, 0) = (6.2, 3.2). Graph B (u = (2, 3)) gets its
    own u: X'_B = (0, 0) + (2, 0) + (6, 9) = (8, 9) and (2, 0) + (2, 0) + (6, 9) = (10, 9).
    Averaging the raw features before Φ^v would give (2/3, 2/3) for node 0's aggregate."""
    from topocli.methods.layers.grnn import NodeModel

    ga, gb = _graphs()
    batch = GraphBatch.of([ga, gb], ops=("mean",))
    node = NodeModel(d=2, hidden=6, phi_v_out=2, dropout=0.0).eval()
    _set_mlp(node.phi_v, *_relu_copy(2, 6))
    w2 = np.hstack([np.eye(2), 2 * np.eye(2), 3 * np.eye(2)])  # [X; X̃; u] → ReLU(X) + 2X̃ + 3ReLU(u)
    _set_mlp(node.phi_vu, np.eye(6), np.zeros(6), w2, np.zeros(2))
    with torch.no_grad():
        got = node(_t(np.vstack([X_A, X_B])), _t(U_AB), batch).numpy()
    want = [
        [6, 8 / 3],
        [3 + 10 / 3 + 3, 8 / 3],
        [6.2, 3.2],
        [2 + 4 + 3, 2 + 1.2],
        [4 / 3 + 3, 8 / 3],
        [4 + 4 + 3, 1 + 10 / 3],
        [8, 9],
        [10, 9],
    ]
    assert got == pytest.approx(np.array(want), abs=1e-5)


def test_the_xu_node_model_also_takes_the_elementwise_product_of_node_and_frame():
    """``grnn:xu`` (not in the paper): Φ^{v,u}'s input is [X; X̃; u; X ⊙ u]. With Φ^{v,u}
    reading only the product block (through its ReLU, plus the same on −X ⊙ u), each node's
    output is its own X ⊙ u: graph A's first node (1, −2) ⊙ (1, −1) = (1, 2), graph B's
    (−1, −1) ⊙ (2, 3) = (−2, −3)."""
    from topocli.methods.layers.grnn import NodeModel

    ga, gb = _graphs()
    batch = GraphBatch.of([ga, gb], ops=("mean",))
    node = NodeModel(d=2, hidden=4, phi_v_out=2, dropout=0.0, product=True).eval()
    _set_mlp(node.phi_v, *_relu_copy(2, 4))
    w1 = np.zeros((4, 8))  # inputs: X (0, 1), X̃ (2, 3), u (4, 5), X ⊙ u (6, 7)
    w1[0, 6], w1[1, 7], w1[2, 6], w1[3, 7] = 1, 1, -1, -1
    w2 = np.array([[1, 0, -1, 0], [0, 1, 0, -1]])  # ReLU(p) − ReLU(−p) = p
    _set_mlp(node.phi_vu, w1, np.zeros(4), w2, np.zeros(2))
    with torch.no_grad():
        got = node(_t(np.vstack([X_A, X_B])), _t(U_AB), batch).numpy()
    want = np.vstack([X_A * U_AB[0], X_B * U_AB[1]])
    assert got == pytest.approx(want, abs=1e-6)
    assert node.product_weight().shape == (4, 2)


def test_grnn_global_model_is_phi_u_of_u_and_the_mean_over_each_graphs_nodes():
    """The MAV paper, Alg. 3 and §III-B2: ρ^{v→u} averages X' over the nodes (of the frame's
    graph), u' = Φ^u([u; ρ^{v→u}(X')]).

    Hand weights: Φ^u's hidden layer copies [u; x̄], the output reads ReLU(u) + 2·ReLU(x̄).
    Graph A's six rows sum to (6, 6), so x̄_A = (1, 1) and u'_A = (1, 0) + (2, 2) = (3, 2) for
    u_A = (1, −1); B's two rows average to (2, −2), u'_B = (0, 5) + (4, 0) = (4, 5) for
    u_B = (−3, 5). A sum instead of the mean would give (13, 12) for A; a mean over the whole
    batch (1.25, 0.25)."""
    from topocli.methods.layers.grnn import GlobalModel

    ga, gb = _graphs()
    batch = GraphBatch.of([ga, gb], ops=("mean",))
    glob = GlobalModel(d=2, hidden=4, dropout=0.0).eval()
    w2 = np.hstack([np.eye(2), 2 * np.eye(2)])
    _set_mlp(glob.phi_u, np.eye(4), np.zeros(4), w2, np.zeros(2))
    x1 = np.array([[1, 2], [3, -4], [0, 0], [2, 2], [-6, 6], [6, 0], [4, -2], [0, -2]])
    u = np.array([[1, -1], [-3, 5]])
    with torch.no_grad():
        got = glob(_t(x1), _t(u), batch).numpy()
    assert got == pytest.approx(np.array([[3, 2], [4, 5]]), abs=1e-6)


# -- 2. GRNN temporal correlation (Eq. 2) ---------------------------------------------------------
def test_grnn_temporal_eq2_is_relu_of_x2_plus_normalised_gcn_of_previous_state():
    """The MAV paper, Eq. (2): Z_k = ReLU(X''_V + GCN(Z_{k−1}, E)), the GCN one layer
    Â Z W + b on the edges E (the paper cites [40] and does not spell the rule out; the code's
    reading, checked here, is Kipf & Welling's Â = D̃^{-1/2}(A + I)D̃^{-1/2} over the places,
    applied per view); the first frame has no previous state, GCN(0) = b.

    Hand values, W = I: on graph A, Â[0,0] = 1/2, Â[0,1] = 1/√6, Â[1,1] = 1/3, Â[2,2] = 1/2.
    With Z_{k−1} = (1,0), (0,1), (2,0), (0,2), (3,0), (0,3) for micro nodes 0-5, b = 0 and
    X'' = −1 everywhere, view 0 of place 0 receives 1/2·1 + 2/√6 = 1.3165, so Z[0] =
    (2/√6 − 1/2, ReLU(−1) = 0); the middle place 1/√6 + 2/3 + 3/√6, Z[2] = (4/√6 − 1/3, 0); the
    last 2/√6 + 3/2, Z[4] = (2/√6 + 1/2, 0); views 1 likewise on the second coordinate. On B,
    Â = [[½, ½], [½, ½]]: Z_{k−1} = (4, 0), (0, 2) gives (2, 1) − 1 = (1, 0) on both nodes.
    First frame with b = (0.5, 2): ReLU(−1 + b) = (0, 1) everywhere. Without Â's normalisation
    Z[0] would be (2, 0); without the ReLU, Z[0] would be (0.3165, −1)."""
    from topocli.methods.layers.grnn import GRNN

    ga, gb = _graphs()
    batch = GraphBatch.of([ga, gb])
    model = GRNN(d=2, hidden=4, phi_v_out=2, dropout=0.0).eval()
    x2 = torch.full((8, 2), -1.0)
    _set_linear(model.gcn, np.eye(2), [0.5, 2.0])
    with torch.no_grad():
        first = model.temporal_step(x2, None, batch).numpy()
    assert first == pytest.approx(np.tile([0.0, 1.0], (8, 1)))
    _set_linear(model.gcn, np.eye(2), [0.0, 0.0])
    z_prev = np.array([[1, 0], [0, 1], [2, 0], [0, 2], [3, 0], [0, 3], [4, 0], [0, 2]])
    with torch.no_grad():
        got = model.temporal_step(x2, _t(z_prev), batch).numpy()
    r = [2 * S6 - 1 / 2, 4 * S6 - 1 / 3, 2 * S6 + 1 / 2]
    want = [[r[0], 0], [0, r[0]], [r[1], 0], [0, r[1]], [r[2], 0], [0, r[2]], [1, 0], [1, 0]]
    assert got == pytest.approx(np.array(want), abs=1e-5)
    model.temporal = False  # Table II without TC: the spatial module's output is the state
    with torch.no_grad():
        assert torch.equal(model.temporal_step(x2, _t(z_prev), batch), x2)


# -- 1 + 2 + Eq. 3: the whole GRNN step, both code paths -----------------------------------------
def _grnn_params(rng, d=2, hidden=4, dv=3):
    def mlp(d_in, d_out):
        return (
            rng.integers(-2, 3, (hidden, d_in)) / 2,
            rng.integers(-2, 3, hidden) / 2,
            rng.integers(-2, 3, (d_out, hidden)) / 2,
            rng.integers(-2, 3, d_out) / 2,
        )

    return {
        "v1": mlp(d, dv),
        "vu1": mlp(d + dv + d, d),
        "u": mlp(2 * d, d),
        "v2": mlp(d, dv),
        "vu2": mlp(d + dv + d, d),
        "gcn": (rng.integers(-2, 3, (d, d)) / 2, rng.integers(-2, 3, d) / 2),
        "out": (rng.integers(-2, 3, (1, d)) / 2, rng.integers(-2, 3, 1) / 2),
    }


def _grnn_reference(p, x, u, z_prev, mean, ahat, seg):
    """Alg. 1-3, Eq. (2) and Eq. (3) in numpy."""

    def node_model(x, u, pv, pvu):
        agg = mean @ _np_mlp(x, pv)  # Φ^v per node, then the mean over self and N_i
        return _np_mlp(np.hstack([x, agg, u[seg]]), pvu)  # Φ^{v,u}([X; X̃; ρ^{u→v}(u)])

    x1 = node_model(x, u, p["v1"], p["vu1"])
    xbar = np.stack([x1[seg == g].mean(0) for g in range(len(u))])  # ρ^{v→u}
    u1 = _np_mlp(np.hstack([u, xbar]), p["u"])  # Φ^u([u; x̄'])
    x2 = node_model(x1, u1, p["v2"], p["vu2"])
    w, b = p["gcn"]
    gcn = (ahat @ z_prev if z_prev is not None else 0 * x2) @ w.T + b
    z = np.maximum(x2 + gcn, 0)  # Eq. (2)
    logits = (z @ p["out"][0].T + p["out"][1])[:, 0]  # Eq. (3): W Z + b, softmax over nodes
    return log_softmax_per_graph(logits, seg), z


def _load_grnn(model, p) -> None:
    for name, node in (("1", model.node1), ("2", model.node2)):
        _set_mlp(node.phi_v, *p["v" + name])
        _set_mlp(node.phi_vu, *p["vu" + name])
    _set_mlp(model.glob.phi_u, *p["u"])
    _set_linear(model.gcn, *p["gcn"])
    _set_linear(model.out, *p["out"])


def test_grnn_step_is_node_global_node_then_eq2_and_eq3_in_training_and_inference_paths():
    """The MAV paper, Alg. 1: X' = NodeModel(X, E, u), u' = GlobalModel(X', u),
    X'' = NodeModel(X', E, u'); Eq. (2): Z_k = ReLU(X'' + GCN(Z_{k−1}, E)); Eq. (3):
    s_k = Softmax(W Z_k + b) over the micro nodes of the frame's graph. Small weights
    (multiples of ½) are set by hand and the same step is computed with numpy for two frames
    (the second carrying the first's state), for the batched network used in training and for
    the precomputed single-graph step used at inference (§III-C3)."""
    from topocli.methods.layers.grnn import GRNN

    p = _grnn_params(np.random.default_rng(7))
    ga, gb = _graphs()
    model = GRNN(d=2, hidden=4, phi_v_out=3, dropout=0.0).eval()
    _load_grnn(model, p)
    x = np.vstack([X_A, X_B])
    frames = [U_AB, np.array([[-1, 2], [0.5, -1]])]
    batch = GraphBatch.of([ga, gb])
    z_ref = z = None
    for u in frames:
        lp_ref, z_ref = _grnn_reference(p, x, u, z_ref, MEAN_AB, AHAT_AB, SEG_AB)
        with torch.no_grad():
            lp, z = model(_t(x), _t(u), batch, z)
        assert lp.numpy() == pytest.approx(lp_ref, abs=1e-4)
        assert z.numpy() == pytest.approx(z_ref, abs=1e-4)
    assert np.abs(z_ref).max() > 0.5 and len(np.unique(lp_ref.round(4))) == 8  # not degenerate
    prepared = model.prepare(_t(X_A), GraphBatch.of([ga]))
    seg_a, z_ref = SEG_AB[:6], None
    z = None
    for u in frames:
        lp_ref, z_ref = _grnn_reference(p, X_A, u[:1], z_ref, MEAN_AB[:6, :6], _ahat_a(), seg_a)
        lp, z = prepared.step(_t(u[:1]), z)
        assert lp.numpy() == pytest.approx(lp_ref, abs=1e-4)
        assert z.numpy() == pytest.approx(z_ref, abs=1e-4)


# -- 3. MLF: multi-level features and their PCA -----------------------------------------------------
class _Crop(nn.Module):
    """Channel 2 of its input sampled every 4 pixels (a map smaller than the pooling grid)."""

    def forward(self, x):
        return x[:, 2:3, ::4, ::4]


def _hand_backbone():
    """Two 'blocks' with known outputs: the preprocessed image itself (3 × H × W) and the
    sampled channel 2 (1 × H/4 × W/4); a third stage that is not a block."""
    from topocli.features.backbones import Backbone

    class Hand(Backbone):
        name = "hand"
        input_mode = "tf"  # (x − 127.5) / 127.5: 0 → −1, 255 → +1

        def __init__(self):
            super().__init__()
            self._add("b0", nn.Identity())
            self._add("b1", _Crop())
            self._add("head", nn.Identity())

        def block_stages(self):
            return ["b0", "b1"]

    return Hand()


def test_mlf_average_pools_each_block_to_4x4_flattens_and_concatenates_unnormalised():
    """The MAV paper, §III-B1: for each block, a 2D average pooling to a fixed (4, 4); the maps
    are flattened and concatenated (then PCA, §III-C2; no normalisation is mentioned).

    Hand image (8 × 8): channel 0 a one-pixel checkerboard of 0 / 255 (−1 / +1 after the input
    scaling), channel 1 all 255 (+1), channel 2 0 on the top half and 255 on the bottom half.
    Block 0 (the image, 3 × 8 × 8) pooled over 2 × 2 cells: channel 0 → 16 zeros (a max pool
    would give ones), channel 1 → 16 ones, channel 2 → 8 × (−1) then 8 × (+1). Block 1
    (channel 2 every 4 pixels: [[−1, −1], [+1, +1]]) is smaller than 4 × 4, so each value
    covers 2 × 2 cells: 8 × (−1) then 8 × (+1). 64 values in all, norm √48 (not 1)."""
    from topocli.features.extract import FeatureExtractor, FeatureSpec

    img = np.zeros((8, 8, 3), np.uint8)
    rr, cc = np.indices((8, 8))
    img[..., 0] = np.where((rr + cc) % 2 == 1, 255, 0)
    img[..., 1] = 255
    img[4:, :, 2] = 255
    fe = FeatureExtractor(FeatureSpec(backbone="hand", layers=("mlf",)), backbone=_hand_backbone())
    got = fe.forward(img[None])
    half = [-1.0] * 8 + [1.0] * 8
    want = [0.0] * 16 + [1.0] * 16 + half + half
    assert got.shape == (1, 64)
    assert got[0] == pytest.approx(want, abs=1e-6)


def test_mlf_uses_the_17_blocks_of_resnet50_giving_242688_values():
    """The MAV paper, §III-B1 and §III-C2: the outputs of the 17 convolutional blocks of
    ResNet-50, each pooled to 4 × 4, concatenate to 242 688 values. By hand: the stem (64
    channels) and the 3 + 4 + 6 + 3 bottlenecks of 256, 512, 1024 and 2048 channels give
    16 · (64 + 3·256 + 4·512 + 6·1024 + 3·2048) = 16 · 15 168 = 242 688. (Built on the meta
    device: only the structure is read, no weights are initialised.)"""
    from topocli.features.backbones import ResNet

    with torch.device("meta"):
        model = ResNet(50).eval()
    blocks = model.block_stages()
    assert blocks == ["stem"] + [
        f"layer{k}.{b}" for k, n in enumerate((3, 4, 6, 3), start=1) for b in range(n)
    ]
    channels = [model.stage_channels[b] for b in blocks]
    assert channels == [64] + [256] * 3 + [512] * 4 + [1024] * 6 + [2048] * 3
    assert 16 * sum(channels) == 242688


def test_pca_projection_is_centred_onto_the_principal_axes():
    """The MAV paper, §III-C2: PCA reduces the MLF vector (fitted on the training graphs' node
    features). Hand data: four points m + a_n·e1 + b_n·e2 with m = (1, 2, 3), e1 = (0.6, 0.8, 0),
    e2 = (0, 0, 1), a = (3, −3, 1, −1), b = (1, 1, −1, −1) (a ⟂ b, both centred): the axes are
    ±e1 (variance 20/3) and ±e2 (variance 4/3), explained ratios 5/6 and 1/6, and the point
    m + 2·e1 − 5·e2 projects to (±2, ±5). Without centring it would project to
    (m·e1 + 2, m·e2 − 5) = (4.2, −2) up to signs."""
    from topocli.features.pca import PCAProjection

    m, e1, e2 = np.array([1.0, 2, 3]), np.array([0.6, 0.8, 0]), np.array([0.0, 0, 1])
    a, b = np.array([3.0, -3, 1, -1]), np.array([1.0, 1, -1, -1])
    x = m + a[:, None] * e1 + b[:, None] * e2
    pca = PCAProjection.fit(x, dim=2)
    assert np.abs(pca.components) == pytest.approx(np.abs(np.stack([e1, e2])), abs=1e-5)
    assert pca.explained_variance_ratio == pytest.approx([5 / 6, 1 / 6], abs=1e-5)
    y = pca.transform((m + 2 * e1 - 5 * e2)[None])[0]
    assert np.abs(y) == pytest.approx([2, 5], abs=1e-5)
    assert np.abs(pca.transform(x)) == pytest.approx(np.abs(np.stack([a, b], 1)), abs=1e-5)


def _np_adaptive_pool(a: np.ndarray, out: int = 4) -> np.ndarray:
    """C × H × W → C × out × out average over cells [⌊iH/out⌋, ⌈(i+1)H/out⌉)."""
    c, h, w = a.shape
    res = np.empty((c, out, out))
    for i in range(out):
        for j in range(out):
            r0, r1 = (i * h) // out, -((-(i + 1) * h) // out)
            c0, c1 = (j * w) // out, -((-(j + 1) * w) // out)
            res[:, i, j] = a[:, r0:r1, c0:c1].mean(axis=(1, 2))
    return res


def _np_mlf(rgb: np.ndarray) -> np.ndarray:
    """The hand backbone's MLF vector of one H × W × 3 uint8 image, in numpy."""
    f = (rgb.astype(np.float64).transpose(2, 0, 1) - 127.5) / 127.5
    return np.concatenate(
        [_np_adaptive_pool(f).ravel(), _np_adaptive_pool(f[2:3, ::4, ::4]).ravel()]
    )


def test_mlf_backend_scores_are_the_cosine_of_pca_projected_mlf_vectors(tmp_path, monkeypatch):
    """The ``mlf`` row: MLF vectors (§III-B1) of the map's views and of the frame, PCA (here
    fitted on the map's own views, ``mlf:map``) as x ↦ (x − μ) Vᵀ with V the top right
    singular vectors of the centred features, then the cosine of frame and view. Reference:
    the hand backbone's features, the PCA by numpy's SVD, the cosine — all in numpy."""
    from topocli_mlf import MLFConfig, MLFLocalizer

    from topocli.core.images import read_rgb
    from topocli.data.model import Frame

    monkeypatch.setattr(
        "topocli.features.extract.create_backbone", lambda name, weights=None: _hand_backbone()
    )
    g = make_graph(3, [(0, 1), (1, 2)], views=2, root=tmp_path / "map")  # 6 random 16² views
    loc = MLFLocalizer(MLFConfig(pca_on="map", feature_dim=4))
    loc.prepare(g)
    frame_rgb = np.random.default_rng(3).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    got = loc.step(Frame(rgb=frame_rgb)).scores
    feats = np.stack([_np_mlf(read_rgb(g.view_path(i))) for i in range(g.n_micro)])
    mu = feats.mean(0)
    vt = np.linalg.svd(feats - mu, full_matrices=False)[2][:4]
    x, q = (feats - mu) @ vt.T, (_np_mlf(frame_rgb) - mu) @ vt.T
    want = (x / np.linalg.norm(x, axis=1, keepdims=True)) @ (q / np.linalg.norm(q))
    assert got == pytest.approx(want, abs=1e-4)


# -- 4. GOLN: the graph-network block --------------------------------------------------------------
def test_goln_gn_block_updates_edges_then_nodes_then_the_global_with_residuals():
    """GOLN (Felicioni et al., ICAR 2021), as the MAV paper runs it (§IV-B: "based on the GNN
    proposed by [33]"), uses Battaglia et al.'s graph-network block (Alg. 1 of "Relational
    inductive biases, deep learning, and graph networks"): e'_k = φ^e([e_k; v_{r_k}; v_{s_k};
    u]); ē'_i = ρ^{e→v} (mean) of e'_k over the edges with r_k = i; v'_i = φ^v([ē'_i; v_i; u]);
    u' = φ^u([mean e'; mean v'; u]) over the graph; outputs (v + v', e + e', u + u').

    Hand weights (d = 1): e' = e + 2v_r + 3v_s + 4u, v' = ē' + 2v + 3u, u' = ē' + 2v̄' + 3u.
    Batch: path 0-1-2 and pair 3-4 (one view each), directed edges (receiver, sender) (0,1),
    (1,0), (1,2), (2,1), (3,4), (4,3); v = (1, 0, 2, 1, 3), e = (1, 0, 2, 1, 0, 1), u = (1, 0).
    e' = (7, 7, 12, 9, 11, 10); ē' = (7, 9.5, 9, 11, 10); v' = (12, 12.5, 16, 13, 16);
    u'_1 = 35/4 + 2·13.5 + 3 = 38.75, u'_2 = 10.5 + 2·14.5 = 39.5. With residuals V = (13, 12.5,
    18, 14, 19), E = (8, 7, 14, 10, 11, 11), U = (39.75, 39.5). A sum aggregator would give
    node 1 ē' = 19; aggregating by sender 8."""
    from topocli_goln.model import EdgeSet, GNBlock

    g1, g2 = make_graph(3, [(0, 1), (1, 2)]), make_graph(2, [(0, 1)])
    batch = GraphBatch.of([g1, g2], ops=("adj",))
    edges = EdgeSet.of(batch)
    assert edges.recv.tolist() == [0, 1, 1, 2, 3, 4] and edges.send.tolist() == [1, 0, 2, 1, 4, 3]
    blk = GNBlock(1, 4, dropout=0.0).eval()
    pick3 = np.vstack([np.eye(3), np.zeros((1, 3))])
    _set_mlp(blk.phi_e, np.eye(4), np.zeros(4), [[1, 2, 3, 4]], [0])
    _set_mlp(blk.phi_v, pick3, np.zeros(4), [[1, 2, 3, 0]], [0])
    _set_mlp(blk.phi_u, pick3, np.zeros(4), [[1, 2, 3, 0]], [0])
    v, e, u = _t([[1], [0], [2], [1], [3]]), _t([[1], [0], [2], [1], [0], [1]]), _t([[1], [0]])
    with torch.no_grad():
        v1, e1, u1 = blk(v, e, u, batch, edges)
    assert e1[:, 0].numpy() == pytest.approx([8, 7, 14, 10, 11, 11])
    assert v1[:, 0].numpy() == pytest.approx([13, 12.5, 18, 14, 19])
    assert u1[:, 0].numpy() == pytest.approx([39.75, 39.5])
