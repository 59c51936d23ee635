"""GOLN and ST-GLN: their graph layers (topocli_goln.model, topocli_stgln.model), the networks and
the localizers; the toy overfit of all three graph localizers (GRNN too).

The layers and networks are checked against references computed by hand or in numpy from
weights set in the test (never from the modules' own submodules). Paper: S. Felicioni,
B. M. Rizzo, C. Tortorici, G. Costante, "Vision-based Topological Localization for MAVs" (the
MAV paper), §IV-B, which runs GOLN (Felicioni et al., ICAR 2021) and ST-GLN (Niwa et al.,
IROS 2022) as baselines.

Hand graph A: places 0 - 1 - 2 in a row 1 m apart, two views each (yaw 0 and π), micro node
2·i + j; graph B: places 0 - 1, one view each (rows 6-7 after A in a batch).
"""

import math

import numpy as np
import pytest
import torch
from helpers import (
    assert_checkpoint_reproduces,
    assert_history_matters,
    log_softmax_per_graph,
    make_graph,
)
from scipy import sparse
from topocli_goln import GOLN, GOLNConfig, GOLNLocalizer
from topocli_goln.model import EdgeSet, edge_geometry
from topocli_grnn import GRNNConfig, GRNNLocalizer
from topocli_stgln import STGLN, STGLNConfig, STGLNLocalizer
from topocli_stgln.model import ChebConv, GConvLSTM

from topocli.data.native import load_dataset
from topocli.eval.runner import evaluate, run_backend
from topocli.graph.model import MacroNode, MicroNode, TopoGraph
from topocli.methods.layers.graph import (
    GraphBatch,
    micro_adjacency_scipy,
    scaled_laplacian_scipy,
    sparse_to_torch,
)

GOLN_SMALL = dict(network="gn", feature_dim=16, latent=16, hidden=32, dropout=0.0)
GRNN_SMALL = dict(
    feature_dim=16, hidden=32, phi_v_out=8, rerank="none", gc_train=False, dropout=0.0
)
STGLN_SMALL = dict(feature_dim=16, hidden=32, dropout=0.0)


def _ring():
    return make_graph(6, [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 0), (1, 4)], views=4)


def _graphs():
    return make_graph(3, [(0, 1), (1, 2)], views=2), make_graph(2, [(0, 1)], views=1)


# GOLN's and ST-GLN's micro graph, by hand: the views of a place are connected, and a view to the
# same-heading view of each adjacent place.
ADJ_A = np.array(
    [
        [0, 1, 1, 0, 0, 0],
        [1, 0, 0, 1, 0, 0],
        [1, 0, 0, 1, 1, 0],
        [0, 1, 1, 0, 0, 1],
        [0, 0, 1, 0, 0, 1],
        [0, 0, 0, 1, 1, 0],
    ],
    dtype=float,
)
R6 = 1 / math.sqrt(6)
# L̃ = 2L/λ_max − I with L = I − D^{-1/2} A D^{-1/2}, λ_max = 2: L̃ = −D^{-1/2} A D^{-1/2};
# degrees 2, 2, 3, 3, 2, 2: −1/2 between two degree-2 views, −1/√6 across, −1/3 for 2-3
LAP_A = -np.array(
    [
        [0, 1 / 2, R6, 0, 0, 0],
        [1 / 2, 0, 0, R6, 0, 0],
        [R6, 0, 0, 1 / 3, R6, 0],
        [0, R6, 1 / 3, 0, 0, R6],
        [0, 0, R6, 0, 0, 1 / 2],
        [0, 0, 0, R6, 1 / 2, 0],
    ]
)
LAP_B = -np.array([[0.0, 1], [1, 0]])
SEG_AB = np.array([0] * 6 + [1] * 2)
# directed edges (receiver, sender) of [A, B] in receiver order
EDGES_AB = [(0, 1), (0, 2), (1, 0), (1, 3), (2, 0), (2, 3), (2, 4), (3, 1), (3, 2), (3, 5)]
EDGES_AB += [(4, 2), (4, 5), (5, 3), (5, 4), (6, 7), (7, 6)]


def _block_diag(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros((len(a) + len(b),) * 2)
    out[: len(a), : len(a)], out[len(a) :, len(a) :] = a, b
    return out


def _t(a) -> torch.Tensor:
    return torch.tensor(np.asarray(a, dtype=np.float32))


def _csr(a: np.ndarray) -> torch.Tensor:
    return sparse_to_torch(sparse.csr_matrix(a))


def _set_linear(lin, w, b=None) -> None:
    with torch.no_grad():
        lin.weight.copy_(_t(w))
        if b is not None:
            lin.bias.copy_(_t(b))


def _half_ints(rng, *shape) -> np.ndarray:
    return rng.integers(-2, 3, shape) / 2


def _mlp_params(rng, d_in, hidden, d_out):
    return (
        _half_ints(rng, hidden, d_in),
        _half_ints(rng, hidden),
        _half_ints(rng, d_out, hidden),
        _half_ints(rng, d_out),
    )


def _set_mlp(mlp, p) -> None:
    """Linear → ReLU → Dropout → Linear (the MAV paper's Φ, §III-C2)."""
    _set_linear(mlp[0], p[0], p[1])
    _set_linear(mlp[3], p[2], p[3])


def _np_mlp(x, p) -> np.ndarray:
    return np.maximum(x @ p[0].T + p[1], 0) @ p[2].T + p[3]


def _sigmoid(x):
    return 1 / (1 + np.exp(-x))


def test_micro_adjacency_and_scaled_laplacian():
    """The micro graph and Chebyshev's rescaled Laplacian of graph A, written out by hand."""
    g = _graphs()[0]
    assert micro_adjacency_scipy(g).toarray() == pytest.approx(ADJ_A)
    lap = scaled_laplacian_scipy(g).toarray()
    assert lap == pytest.approx(LAP_A, abs=1e-6)
    assert np.linalg.eigvalsh(lap).min() >= -1 - 1e-6  # spectrum of L − I lies in [−1, 1]


def test_every_graph_operator_is_a_float32_sparse_n_micro_square():
    """float32 throughout (half the memory of float64 at building scale), and a lift that
    does not know how to relate a place's own views says so."""
    from topocli.methods.layers.graph import OPERATORS, _lift

    g = _graphs()[0]
    for name, op in OPERATORS.items():
        m = op(g)
        assert m.dtype == np.float32 and m.shape == (g.n_micro,) * 2 and m.format == "csr", name
    with pytest.raises(ValueError, match="same_place must be 'self' or 'others', not 'other'"):
        _lift(g, micro_adjacency_scipy(g)[: g.n_macro, : g.n_macro].tocsr(), "other")


def test_the_micro_graph_is_symmetric_where_nearest_headings_are_not():
    """Place 0 has views at yaw 0 and π, place 1 one view at yaw 0.1. From place 0 both views'
    nearest heading at place 1 is its one view; from place 1, the nearest heading at place 0 is
    the view at 0. The edge (0 at π, 1) exists one way only, and the micro graph keeps it."""
    import math

    from topocli.graph.model import Edge, MacroNode, MicroNode, TopoGraph

    g = TopoGraph(
        [
            MacroNode(id=0, position=(0.0, 0.0, 0.0), kind="keyframe",
                      views=[MicroNode(id=0, macro=0, yaw=0.0),
                             MicroNode(id=1, macro=0, yaw=math.pi)]),
            MacroNode(id=1, position=(1.0, 0.0, 0.0), kind="keyframe",
                      views=[MicroNode(id=2, macro=1, yaw=0.1)]),
        ],
        [Edge(0, 1, 1.0)],
    )  # fmt: skip
    # views 0 and 1 of one place are joined; both join view 2; symmetric, binary
    assert micro_adjacency_scipy(g).toarray().tolist() == [[0, 1, 1], [1, 0, 1], [1, 1, 0]]


def _batch(graphs, ops):
    return GraphBatch.of(graphs, ops=ops)


def test_chebyshev_convolution_matches_the_polynomials():
    """Defferrard et al.: y = Σ_k T_k(L̃) x W_k + b, T_0 = I, T_1 = L̃, T_2 = 2L̃² − I. With
    W_k = c_k·I for c = (1, 2, 3): y = x + 2 L̃x + 3(2L̃²x − x) + b = −2x + 2L̃x + 6L̃²x + b.
    Hand check on node 0 of graph A with x = e_0 (first coordinate 1 on node 0 only): L̃x has
    −1/2 on node 1 and −1/√6 on node 2, L̃²x on node 0 is 1/4 + 1/6 = 5/12, so y[0] =
    −2 + 6·5/12 + b = 0.5 + b."""
    conv = ChebConv(2, 2, k=3)
    for c, lin in zip((1, 2, 3), conv.lins, strict=True):
        _set_linear(lin, c * np.eye(2))
    with torch.no_grad():
        conv.bias.copy_(_t([0.25, -1.0]))
    x = np.zeros((6, 2))
    x[0, 0] = 1
    x[:, 1] = [1, -2, 0, 3, 1, -1]
    with torch.no_grad():
        got = conv(_t(x), _csr(LAP_A)).numpy()
    want = -2 * x + 2 * LAP_A @ x + 6 * LAP_A @ LAP_A @ x + [0.25, -1.0]
    assert got == pytest.approx(want, abs=1e-5)
    assert got[0, 0] == pytest.approx(0.5 + 0.25, abs=1e-6)


def _np_cheb(x, lap, ws, b=None):
    t = [x, lap @ x]
    for _ in range(2, len(ws)):
        t.append(2 * lap @ t[-1] - t[-2])
    y = sum(tk @ w.T for tk, w in zip(t, ws, strict=True))
    return y if b is None else y + b


def _np_gclstm(gx, state, lap, wh, peep, hidden):
    """Seo et al.'s GCLSTM (ICONIP 2018, model 2) from the input's gate pre-activations."""
    h, c = state if state is not None else (np.zeros((len(gx), hidden)),) * 2
    g = gx + _np_cheb(h, lap, wh)
    gi, gf, gc, go = (g[:, k * hidden : (k + 1) * hidden] for k in range(4))
    i = _sigmoid(gi + peep[0] * c)
    f = _sigmoid(gf + peep[1] * c)
    c1 = f * c + i * np.tanh(gc)
    o = _sigmoid(go + peep[2] * c1)
    return o * np.tanh(c1), c1


def _set_gclstm(cell, wx, bx, wh, peep) -> None:
    for lin, w in zip(cell.conv_x.lins, wx, strict=True):
        _set_linear(lin, w)
    for lin, w in zip(cell.conv_h.lins, wh, strict=True):
        _set_linear(lin, w)
    with torch.no_grad():
        cell.conv_x.bias.copy_(_t(bx))
        cell.peep.copy_(_t(peep))


def test_gconvlstm_follows_seo_et_al():
    """ST-GLN's GCLSTM (Seo et al.): i = σ(W_xi∗x + W_hi∗h + w_ci⊙c + b_i), f likewise with
    w_cf, c' = f⊙c + i⊙tanh(W_xc∗x + W_hc∗h + b_c), o = σ(W_xo∗x + W_ho∗h + w_co⊙c' + b_o),
    h' = o⊙tanh(c'), ∗ the Chebyshev convolution of order K = 2 on graph A's L̃ (hand matrix).
    Weights are multiples of ½ set here; the reference is numpy. The zero state of a new
    sequence gives i⊙tanh(·) for c'. By hand for a check: with every weight and peephole 0 and
    b = (0, 0, 1, 0) per gate, c' = σ(0)·tanh(1) = 0.3808, h' = σ(0)·tanh(0.3808) = 0.1817."""
    rng = np.random.default_rng(11)
    cell = GConvLSTM(2, 2, k=2)
    wx = [_half_ints(rng, 8, 2) for _ in range(2)]
    wh = [_half_ints(rng, 8, 2) for _ in range(2)]
    bx, peep = _half_ints(rng, 8), _half_ints(rng, 3, 2)
    _set_gclstm(cell, wx, bx, wh, peep)
    x = _half_ints(rng, 6, 2)
    h0, c0 = _half_ints(rng, 6, 2), _half_ints(rng, 6, 2)
    lap = _csr(LAP_A)
    gx = _np_cheb(x, LAP_A, wx, bx)
    with torch.no_grad():
        h, c = cell(_t(x), lap, (_t(h0), _t(c0)))
        h_new, c_new = cell(_t(x), lap)
    h_ref, c_ref = _np_gclstm(gx, (h0, c0), LAP_A, wh, peep, 2)
    assert c.numpy() == pytest.approx(c_ref, abs=1e-5)
    assert h.numpy() == pytest.approx(h_ref, abs=1e-5)
    h_ref, c_ref = _np_gclstm(gx, None, LAP_A, wh, peep, 2)
    assert c_new.numpy() == pytest.approx(c_ref, abs=1e-5)
    assert h_new.numpy() == pytest.approx(h_ref, abs=1e-5)
    zero = [np.zeros((8, 2))] * 2
    _set_gclstm(cell, zero, np.repeat([0.0, 0, 1, 0], 2), zero, np.zeros((3, 2)))
    with torch.no_grad():
        h, c = cell(_t(x), lap, (_t(np.zeros((6, 2))), _t(np.zeros((6, 2)))))
    assert c.numpy() == pytest.approx(np.full((6, 2), 0.5 * math.tanh(1)), abs=1e-6)
    assert h.numpy() == pytest.approx(np.full((6, 2), 0.5 * math.tanh(0.5 * math.tanh(1))))


def test_stgln_step_is_the_gclstm_on_node_frame_and_product_inputs():
    """ST-GLN as run here: per micro node the GCLSTM input [x_i; u; x_i ⊙ u], the hidden state
    through a linear layer to one logit, softmax over each graph; the state (h, c) carried from
    frame to frame. Reference in numpy (weights set here, hand L̃ of graphs A and B), two
    frames, for the batched network and the precomputed single-graph step."""
    rng = np.random.default_rng(12)
    d, hid = 2, 2
    model = STGLN(d, hidden=hid, k=2, dropout=0.0).eval()
    wx = [_half_ints(rng, 4 * hid, 3 * d) for _ in range(2)]
    wh = [_half_ints(rng, 4 * hid, hid) for _ in range(2)]
    bx, peep = _half_ints(rng, 4 * hid), _half_ints(rng, 3, hid)
    _set_gclstm(model.lstm, wx, bx, wh, peep)
    wo, bo = _half_ints(rng, 1, hid), _half_ints(rng, 1)
    _set_linear(model.out, wo, bo)
    x = _half_ints(rng, 8, d)
    frames = [_half_ints(rng, 2, d), _half_ints(rng, 2, d)]
    lap = _block_diag(LAP_A, LAP_B)
    batch = _batch(list(_graphs()), ("cheb",))

    def reference(x, u, state, lap, seg):
        ub = u[seg]
        gx = _np_cheb(np.hstack([x, ub, x * ub]), lap, wx, bx)
        h, c = _np_gclstm(gx, state, lap, wh, peep, hid)
        return log_softmax_per_graph((h @ wo.T + bo)[:, 0], seg), (h, c)

    ref_state = state = None
    for u in frames:
        lp_ref, ref_state = reference(x, u, ref_state, lap, SEG_AB)
        with torch.no_grad():
            lp, state = model(_t(x), _t(u), batch, state)
        assert lp.numpy() == pytest.approx(lp_ref, abs=1e-5)
        assert state[1].numpy() == pytest.approx(ref_state[1], abs=1e-5)
    prepared = model.prepare(_t(x[:6]), _batch([_graphs()[0]], ("cheb",)))
    ref_state = state = None
    for u in frames:
        lp_ref, ref_state = reference(x[:6], u[:1], ref_state, LAP_A, SEG_AB[:6])
        lp, state = prepared.step(_t(u[:1]), state)
        assert lp.numpy() == pytest.approx(lp_ref, abs=1e-5)


def _np_edge_geometry(pos, yaw, edges):
    """GOLN's edge attributes (topocli_goln.model.edge_geometry's definition) in numpy."""
    out = []
    for r, s in edges:
        d = pos[s] - pos[r]
        c, sn = math.cos(yaw[r]), math.sin(yaw[r])
        dy = yaw[s] - yaw[r]
        same = float(np.hypot(d[0], d[1]) < 1e-6)
        row = [d[0] * c + d[1] * sn, -d[0] * sn + d[1] * c, d[2], np.linalg.norm(d)]
        out.append(row + [math.cos(dy), math.sin(dy), same])
    return np.array(out)


def test_a_view_without_edges_keeps_its_row_in_the_edge_mean():
    """A single-view place with no neighbour has no edges: the per-receiver edge mean still has
    a row for every node (the last node's is empty), so its aggregate is zero, not a
    shorter matrix."""
    g = make_graph(3, [(0, 1)], views=1)  # place 2 (the last node) is isolated
    edges = EdgeSet.of(_batch([g], ("adj",)))
    mean = edges.to_node_mean.to_dense()
    assert tuple(mean.shape) == (3, len(edges.send)) and 2 not in edges.recv.tolist()
    assert float(mean[2].abs().sum()) == 0.0


def test_edge_geometry_by_hand():
    """GOLN's edge attributes: the sender's place in the receiver view's frame (forward, left,
    up), the distance, cos / sin of the heading difference (sender − receiver), 1 for two
    views of one place. Places (0, 0, 0) and (2, 1, 1), views at yaw 0, π/2, π, 3π/2 (micro
    4·i + j). Into view 0 from place 1's view 0: (2, 1, 1, √6, 1, 0, 0); into place 0's view 1
    (facing +y) from place 1's view 1: forward 1, left −2: (1, −2, 1, √6, 1, 0, 0); into place
    1's view 2 (facing −x) from place 0's view 2: (2, 1, −1, √6, 1, 0, 0); between views 0 and 1
    of place 0: (0, 0, 0, 0, 0, +1, 1) into view 0 and (0, 0, 0, 0, 0, −1, 1) into view 1."""
    g = make_graph(2, [(0, 1)], views=4, positions=[(0, 0, 0), (2, 1, 1)])
    batch = _batch([g], ("adj",))
    edges = EdgeSet.of(batch)
    pairs = list(zip(edges.recv.tolist(), edges.send.tolist(), strict=True))
    assert len(pairs) == 2 * 4 * 3 + 2 * 4  # views of a place all linked; one per heading across
    geo = edge_geometry(batch, edges).numpy()
    r6 = math.sqrt(6)
    want = {
        (0, 4): [2, 1, 1, r6, 1, 0, 0],
        (1, 5): [1, -2, 1, r6, 1, 0, 0],
        (6, 2): [2, 1, -1, r6, 1, 0, 0],
        (0, 1): [0, 0, 0, 0, 0, 1, 1],
        (1, 0): [0, 0, 0, 0, 0, -1, 1],
    }
    for pair, row in want.items():
        assert geo[pairs.index(pair)] == pytest.approx(row, abs=1e-5), pair
    assert geo[:, 6].sum() == 24


def _np_gn_block(p, v, e, u, edges, seg):
    """Battaglia et al. 2018, Alg. 1 (mean aggregators) with a residual on each output."""
    r = np.array([k[0] for k in edges])
    s = np.array([k[1] for k in edges])
    e1 = _np_mlp(np.hstack([e, v[r], v[s], u[seg[r]]]), p["e"])
    agg = np.stack([e1[r == i].mean(0) if (r == i).any() else 0 * e1[0] for i in range(len(v))])
    v1 = _np_mlp(np.hstack([agg, v, u[seg]]), p["v"])
    g = [np.hstack([e1[seg[r] == k].mean(0), v1[seg == k].mean(0)]) for k in range(len(u))]
    u1 = _np_mlp(np.hstack([np.stack(g), u]), p["u"])
    return v + v1, e + e1, u + u1


def test_goln_network_is_encode_gn_blocks_decode_against_numpy():
    """GOLN (the ``goln:gn`` network): encoders (one MLP each) of the node features, the edge
    geometry and the frame's features, two graph-network blocks (Battaglia et al., Alg. 1:
    e' = φ^e([e; v_r; v_s; u]), v' = φ^v([mean of e' into v; v; u]), u' = φ^u([ē'; v̄'; u]),
    each with a residual), a node decoder to one logit, softmax over each graph. Weights are
    multiples of ½ set here; geometry and every block are recomputed in numpy on [A, B]."""
    rng = np.random.default_rng(13)
    d, lat, hid = 2, 2, 3
    model = GOLN(d, latent=lat, hidden=hid, blocks=2, dropout=0.0).eval()
    p = {
        "enc_v": _mlp_params(rng, d, hid, lat),
        "enc_e": _mlp_params(rng, 7, hid, lat),
        "enc_u": _mlp_params(rng, d, hid, lat),
        "dec": _mlp_params(rng, lat, hid, 1),
    }
    blocks = [
        {
            "e": _mlp_params(rng, 4 * lat, hid, lat),
            "v": _mlp_params(rng, 3 * lat, hid, lat),
            "u": _mlp_params(rng, 3 * lat, hid, lat),
        }
        for _ in range(2)
    ]
    for name in ("enc_v", "enc_e", "enc_u", "dec"):
        _set_mlp(getattr(model, name), p[name])
    for blk, bp in zip(model.blocks, blocks, strict=True):
        _set_mlp(blk.phi_e, bp["e"])
        _set_mlp(blk.phi_v, bp["v"])
        _set_mlp(blk.phi_u, bp["u"])
    batch = _batch(list(_graphs()), ("adj",))
    edges = EdgeSet.of(batch)
    assert list(zip(edges.recv.tolist(), edges.send.tolist(), strict=True)) == EDGES_AB
    pos = np.array([[i // 2, 0, 0] for i in range(6)] + [[0, 0, 0], [1, 0, 0]], dtype=float)
    yaw = np.array([0, math.pi] * 3 + [0, 0])
    x, u = _half_ints(rng, 8, d), _half_ints(rng, 2, d)
    v = _np_mlp(x, p["enc_v"])
    e = _np_mlp(_np_edge_geometry(pos, yaw, EDGES_AB), p["enc_e"])
    g = _np_mlp(u, p["enc_u"])
    for bp in blocks:
        v, e, g = _np_gn_block(bp, v, e, g, EDGES_AB, SEG_AB)
    want = log_softmax_per_graph(_np_mlp(v, p["dec"])[:, 0], SEG_AB)
    with torch.no_grad():
        got, state = model(_t(x), _t(u), batch)
    assert state is None
    assert got.numpy() == pytest.approx(want, abs=1e-4)
    assert np.ptp(want) > 0.1  # the scores differ: not a degenerate check
    prepared = model.prepare(_t(x[:6]), _batch([_graphs()[0]], ("adj",)))
    v = _np_mlp(x[:6], p["enc_v"])
    e = _np_mlp(_np_edge_geometry(pos[:6], yaw[:6], EDGES_AB[:14]), p["enc_e"])
    g = _np_mlp(u[:1], p["enc_u"])
    for bp in blocks:
        v, e, g = _np_gn_block(bp, v, e, g, EDGES_AB[:14], SEG_AB[:6])
    got, _ = prepared.step(_t(u[:1]), None)
    want = log_softmax_per_graph(_np_mlp(v, p["dec"])[:, 0], SEG_AB[:6])
    assert got.numpy() == pytest.approx(want, abs=1e-4)


def _moved(graph: TopoGraph, angle: float, shift) -> TopoGraph:
    """The same map rotated by ``angle`` about z and shifted."""
    c, s = math.cos(angle), math.sin(angle)
    macros = []
    for m in graph.macro_nodes:
        x, y, z = m.position
        views = [MicroNode(v.id, v.macro, v.yaw + angle, v.image) for v in m.views]
        pos = (c * x - s * y + shift[0], s * x + c * y + shift[1], z + shift[2])
        macros.append(MacroNode(m.id, pos, m.kind, views))
    return TopoGraph(macros, graph.edges, graph.meta)


def test_edge_geometry_ignores_where_the_map_is():
    g = make_graph(
        4, [(0, 1), (1, 2), (2, 3)], views=4, positions=[(0, 0, 0), (2, 0, 0), (2, 3, 1), (0, 3, 0)]
    )
    a = _batch([g], ("adj",))
    b = _batch([_moved(g, 0.7, (5.0, -2.0, 1.0))], ("adj",))
    ga, gb = edge_geometry(a, EdgeSet.of(a)), edge_geometry(b, EdgeSet.of(b))
    assert torch.allclose(ga, gb, atol=1e-5)
    assert ga[:, 6].sum() == 4 * 4 * 3  # same-place edges: 4 places × 4 views × 3 others


def _permuted(batch: GraphBatch, perm: np.ndarray) -> GraphBatch:
    def p(op):
        if op is None:
            return None
        return sparse_to_torch(sparse.csr_matrix(op.to_dense().numpy()[np.ix_(perm, perm)]))

    return GraphBatch(
        p(batch.mean_op),
        p(batch.gcn_op),
        batch.segment,
        batch.offsets,
        batch.macro_of[perm],
        p(batch.adj_op),
        p(batch.cheb_op),
        batch.position[perm],
        batch.yaw[perm],
    )


@pytest.mark.parametrize(
    "make,ops",
    [
        (lambda: GOLN(16, latent=8, hidden=16, dropout=0.0), ("adj",)),
        (lambda: STGLN(16, hidden=8, k=3, dropout=0.0), ("cheb",)),
    ],
    ids=["goln", "stgln"],
)
def test_networks_are_per_graph_and_permutation_equivariant(make, ops):
    torch.manual_seed(3)
    model = make().eval()
    g1, g2 = _ring(), make_graph(3, [(0, 1), (1, 2)], views=4)
    batch = _batch([g1, g2], ops)
    x, u = torch.randn(batch.n_nodes, 16), torch.randn(2, 16)
    with torch.no_grad():
        logp, state = model(x, u, batch)
        assert logp.shape == (36,)
        assert torch.allclose(logp[:24].exp().sum(), torch.tensor(1.0), atol=1e-5)
        assert torch.allclose(logp[24:].exp().sum(), torch.tensor(1.0), atol=1e-5)
        # the first graph alone gives the same answer: graphs of a batch do not mix
        alone, _ = model(x[:24], u[:1], _batch([g1], ops))
        assert torch.allclose(alone, logp[:24], atol=1e-5)
        single = _batch([g1], ops)
        perm = np.random.default_rng(0).permutation(24)
        a1, s1 = model(x[:24], u[:1], single)
        a2, _ = model(x[:24], u[:1], single, s1)
        b1, t1 = model(x[:24][perm], u[:1], _permuted(single, perm))
        b2, _ = model(x[:24][perm], u[:1], _permuted(single, perm), t1)
    assert torch.allclose(a1[perm], b1, atol=1e-5)
    assert torch.allclose(a2[perm], b2, atol=1e-5)  # the recurrent state too


@pytest.mark.parametrize(
    "model",
    [GOLN(16, latent=8, hidden=16, dropout=0.0), STGLN(16, hidden=8, k=3, dropout=0.0)],
    ids=["goln", "stgln"],
)
def test_prepared_step_equals_the_network_and_counts_flops(model):
    torch.manual_seed(5)
    ops = ("adj",) if isinstance(model, GOLN) else ("cheb",)
    small, big = _ring(), make_graph(24, [(i, i + 1) for i in range(23)], views=4)
    batch = _batch([small], ops)
    x = torch.randn(small.n_micro, 16)
    calls = []
    own = model.precompute
    model.precompute = lambda *a: calls.append(1) or own(*a)  # counted on this instance
    prep = model.prepare(x, batch)
    del model.precompute
    state_ref = state = None
    for _ in range(3):
        u = torch.randn(1, 16)
        with torch.no_grad():
            ref, state_ref = model.eval()(x, u, batch, state_ref)
        got, state = prep.step(u, state)
        assert torch.allclose(ref, got, atol=1e-5)
    assert len(calls) == 1  # the frame-independent terms: once per graph, not per step
    f_small = prep.flops_per_step()
    f_big = model.prepare(torch.randn(big.n_micro, 16), _batch([big], ops)).flops_per_step()
    assert 0 < f_small < f_big  # work grows with the graph
    # a step from a state: ST-GLN's first step (no state) skips its state's products
    from topocli.methods.graph_localizer import count_flops

    first = count_flops(prep.step, torch.zeros(1, 16), None)
    assert (f_small > first) if isinstance(model, STGLN) else (f_small == first)


def test_stgln_state_matters_and_reset_clears_it_goln_has_none(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    st = STGLNLocalizer(STGLNConfig(**STGLN_SMALL, epochs=2))
    st.fit(ds, ["train"])
    assert_history_matters(st, ds, temporal=True)
    go = GOLNLocalizer(GOLNConfig(**GOLN_SMALL, epochs=1))
    go.fit(ds, ["train"])
    assert_history_matters(go, ds, temporal=False)  # per frame: history is irrelevant
    seq = ds.sequences(["test"])[0]
    for loc in (st, go):  # each step says what its stages took
        loc.prepare(ds.environments[seq.env_id].graph)
        pred = loc.step(seq.frame(0))
        assert set(pred.timings) == {"extract", "localize"} and min(pred.timings.values()) > 0


@pytest.mark.parametrize(
    "cls,cfg",
    [
        (
            GRNNLocalizer,
            GRNNConfig(
                **GRNN_SMALL, epochs=40, lr=3e-3, lr_step=20, batch_sequences=4, validation=0.0
            ),
        ),
        (
            GOLNLocalizer,
            GOLNConfig(
                **GOLN_SMALL, epochs=40, lr=3e-3, lr_step=20, batch_sequences=4, validation=0.0
            ),
        ),
        (
            STGLNLocalizer,
            STGLNConfig(
                **STGLN_SMALL, epochs=40, lr=3e-3, lr_step=20, batch_sequences=4, validation=0.0
            ),
        ),
    ],
    ids=["grnn", "goln", "stgln"],
)
def test_tiny_graph_localizer_overfits_two_environments(tiny_dataset, cls, cfg):
    ds = load_dataset(tiny_dataset)
    sets = ["train", "tr-a"]
    assert len({s.env_id for s in ds.sequences(sets)}) == 2
    loc = cls(cfg)
    report = loc.fit(ds, sets)
    assert report.history[-1]["loss"] < 0.1 < report.history[0]["loss"]
    res = evaluate(ds, run_backend(loc, ds, ds.sequences(sets)), sets)
    for split in sets:
        assert res[split]["metrics"]["mna"]["mean"] == 1.0


@pytest.mark.parametrize(
    "loc",
    [
        GOLNLocalizer(GOLNConfig(**GOLN_SMALL, epochs=1)),
        STGLNLocalizer(STGLNConfig(**STGLN_SMALL, epochs=1)),
    ],
    ids=["goln", "stgln"],
)
def test_checkpoint_round_trip(tiny_dataset, tmp_path, loc):
    ds = load_dataset(tiny_dataset)
    loc.fit(ds, ["train"])
    assert_checkpoint_reproduces(loc, ds, tmp_path / "ckpt")


# Alg. 2 of the MAV paper: micro node (i, j) averages itself and every view of each adjacent place
NEIGH_AB = {0: (0, 2, 3), 1: (1, 2, 3), 2: (2, 0, 1, 4, 5), 3: (3, 0, 1, 4, 5), 4: (4, 2, 3)}
NEIGH_AB.update({5: (5, 2, 3), 6: (6, 7), 7: (7, 6)})


def _np_grnn_spatial(p, x, u, seg):
    """The MAV paper's Alg. 1-3 in numpy: X' = NodeModel(X, u), u' = GlobalModel(X', u),
    X'' = NodeModel(X', u'); NodeModel = Φ^{v,u}([X; mean over self and N_i of Φ^v; u])."""
    mean = np.zeros((len(x), len(x)))
    for a in range(len(x)):
        mean[a, list(NEIGH_AB[a])] = 1 / len(NEIGH_AB[a])

    def node_model(x, u, pv, pvu):
        return _np_mlp(np.hstack([x, mean @ _np_mlp(x, pv), u[seg]]), pvu)

    x1 = node_model(x, u, p["v1"], p["vu1"])
    u1 = _np_mlp(np.hstack([u, np.stack([x1[seg == g].mean(0) for g in range(len(u))])]), p["u"])
    return node_model(x1, u1, p["v2"], p["vu2"])


def test_goln_default_is_the_papers_goln_row_the_spatial_network_without_tc():
    """The MAV paper's Table I GOLN row equals, value for value, its Table II row without MLF,
    TC and GC (MNA / OHA 0.64 / 0.84, 0.49 / 0.72, 0.38 / 0.62, 0.43 / 0.72 on Tr-T, Tr-A,
    Test, Test-Ph): the default ``goln`` is that network. Last-block features pooled 4 × 4,
    the spatial module of Alg. 1-3 with §III-C2's sizes (hidden 512, Φ^v → 256), Eq. (3) read
    on Z = X'' (no temporal module: no GCN, no ReLU, no state), no re-ranking. Reference in
    numpy with weights set here (sparse multiples of ½), on graph A."""
    from topocli.backends import create_backend

    loc = GOLNLocalizer(GOLNConfig(feature_dim=2))
    spec = loc.feature_spec()
    assert spec.layers == ("last",) and spec.pool == 4 and not loc.card.temporal
    model = loc.model.eval()
    rng = np.random.default_rng(14)

    def mlp(d_in, d_out):  # sparse: a hidden unit reads ~3 inputs, an output ~16 hidden units
        w1, b1, w2, b2 = _mlp_params(rng, d_in, 512, d_out)
        w1 = w1 * (rng.random(w1.shape) < 3 / d_in) if d_in > 4 else w1
        return w1, b1, w2 * (rng.random(w2.shape) < 16 / 512), b2

    p = {"v1": mlp(2, 256), "vu1": mlp(260, 2), "u": mlp(4, 2), "v2": mlp(2, 256)}
    p["vu2"] = mlp(260, 2)
    for k, node in (("1", model.node1), ("2", model.node2)):
        _set_mlp(node.phi_v, p["v" + k])
        _set_mlp(node.phi_vu, p["vu" + k])
    _set_mlp(model.glob.phi_u, p["u"])
    wo, bo = np.array([[1.0, -1.0]]), np.array([0.5])
    _set_linear(model.out, wo, bo)
    ga = _graphs()[0]
    x, frames = 4 * _half_ints(rng, 6, 2), [_half_ints(rng, 1, 2), _half_ints(rng, 1, 2)]
    prepared = model.prepare(_t(x), _batch([ga], loc.graph_ops))
    state = None
    for u in frames:
        x2 = _np_grnn_spatial(p, x, u, SEG_AB[:6])
        want = log_softmax_per_graph((x2 @ wo.T + bo)[:, 0], SEG_AB[:6])
        lp, state = prepared.step(_t(u), state)
        assert state.numpy() == pytest.approx(x2, abs=1e-4)  # Z = X'', negatives kept
        assert lp.numpy() == pytest.approx(want, abs=1e-4)
        with torch.no_grad():
            lp_net, _ = model(_t(x), _t(u), _batch([ga], loc.graph_ops), None)
        assert lp_net.numpy() == pytest.approx(want, abs=1e-4)
    assert (x2 < 0).any() and np.ptp(want) > 0.1
    gn = create_backend("goln:gn")
    assert gn.feature_spec().layers == ("mlf",) and isinstance(gn.model, GOLN)


@pytest.mark.parametrize("dtype", [torch.float64, torch.bfloat16], ids=["float64", "bfloat16"])
def test_each_graph_s_mean_keeps_the_features_dtype(dtype):
    """G × D means of each graph's rows, in the features' own dtype (bf16 under mixed
    precision, float64 in a reference run)."""
    from topocli.methods.layers.graph import GraphBatch

    ga, gb = _graphs()
    batch = GraphBatch.of([ga, gb])
    x = torch.arange(ga.n_micro + gb.n_micro, dtype=torch.float64)[:, None] * torch.tensor(
        [[1.0, -2.0]], dtype=torch.float64
    )
    got = batch.segment_mean(x.to(dtype))
    assert got.dtype == dtype and got.shape == (2, 2)
    want = torch.stack([x[: ga.n_micro].mean(0), x[ga.n_micro :].mean(0)])
    assert torch.allclose(got.double(), want, atol=0.05 if dtype == torch.bfloat16 else 1e-12)


@pytest.mark.parametrize("name", ["grnn", "goln", "stgln"])
def test_a_graph_localizer_extracts_at_the_image_size_it_is_given(name):
    """``image_size`` reaches the backbone's feature spec (the images' own size by default)."""
    from topocli.backends import create_backend

    assert create_backend(name).feature_spec().image_size is None
    assert create_backend(name, params={name: {"image_size": 96}}).feature_spec().image_size == 96


def test_grnn_reads_the_last_stage_when_not_given_mlf():
    """GRNN's node features: MLF's multi-layer features by default, the backbone's last stage
    (pooled) with ``mlf=false``."""
    from topocli.backends import create_backend

    assert create_backend("grnn").feature_spec().layers == ("mlf",)
    plain = create_backend("grnn", params={"grnn": {"mlf": False}})
    assert plain.feature_spec().layers == ("last",)


def test_grnn_extracts_with_the_backbone_weights_it_is_given(tmp_path):
    """A local backbone checkpoint (``weights``) is the one the node features come from."""
    from topocli.backends import create_backend
    from topocli.features.backbones import create_backbone

    path = tmp_path / "lite0.pth"
    torch.save(create_backbone("efficientnet-lite0").state_dict(), path)
    b = create_backend("grnn", params={"grnn": {"weights": str(path)}})
    assert str(b.feature_spec().weights) == str(path)
    assert create_backend("grnn").feature_spec().weights is None
