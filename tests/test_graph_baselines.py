"""GOLN and ST-GLN: their graph layers (topocli.nn.gn, topocli.nn.recurrent), the networks and
the localizers; the toy overfit of all three graph localizers (GRNN too)."""

import math

import numpy as np
import pytest
import torch
from conftest import assert_checkpoint_reproduces, assert_history_matters, make_graph
from scipy import sparse
from topocli_goln import GOLN, GOLNConfig, GOLNLocalizer
from topocli_grnn import GRNNConfig, GRNNLocalizer
from topocli_stgln import STGLN, STGLNConfig, STGLNLocalizer

from topocli.data.native import load_dataset
from topocli.eval.runner import evaluate, run_backend
from topocli.graph.model import MacroNode, MicroNode, TopoGraph
from topocli.nn.gn import EdgeSet, GNBlock, edge_geometry
from topocli.nn.graph import (
    GraphBatch,
    _to_torch,
    micro_adjacency_scipy,
    scaled_laplacian_scipy,
)
from topocli.nn.recurrent import ChebConv, GConvLSTM

GOLN_SMALL = dict(network="gn", feature_dim=16, latent=16, hidden=32, dropout=0.0)
GRNN_SMALL = dict(
    feature_dim=16, hidden=32, phi_v_out=8, rerank="none", gc_train=False, dropout=0.0
)
STGLN_SMALL = dict(feature_dim=16, hidden=32, dropout=0.0)


def _ring():
    return make_graph(6, [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 0), (1, 4)], views=4)


def test_micro_adjacency_and_scaled_laplacian():
    g = make_graph(3, [(0, 1), (1, 2)], views=2)  # views yaw 0 and pi
    a = micro_adjacency_scipy(g).toarray()
    # micro 0 (macro 0, yaw 0): the other view of its place and the yaw-0 view of macro 1
    assert a[0].tolist() == [0, 1, 1, 0, 0, 0]
    assert a[2].tolist() == [1, 0, 0, 1, 1, 0]  # macro 1 yaw 0: macro 0 and 2 yaw 0 views
    assert np.array_equal(a, a.T) and np.all(np.diag(a) == 0)
    lap = scaled_laplacian_scipy(g).toarray()
    d = a.sum(axis=1)
    assert np.allclose(lap, -a / np.sqrt(np.outer(d, d)))
    assert np.linalg.eigvalsh(lap).min() >= -1 - 1e-6  # spectrum of L - I lies in [-1, 1]


def _batch(graphs, ops):
    return GraphBatch.of(graphs, ops=ops)


def test_chebyshev_convolution_matches_the_polynomials():
    torch.manual_seed(0)
    g = _ring()
    lap = scaled_laplacian_scipy(g).toarray()
    conv = ChebConv(5, 3, k=3)
    x = torch.randn(g.n_micro, 5)
    got = conv(x, _to_torch(sparse.csr_matrix(lap))).detach().numpy()
    t = [np.eye(len(lap)), lap, 2 * lap @ lap - np.eye(len(lap))]
    want = sum(
        tk @ x.numpy() @ lin.weight.detach().numpy().T for tk, lin in zip(t, conv.lins, strict=True)
    )
    assert np.allclose(got, want + conv.bias.detach().numpy(), atol=1e-5)


def test_gconvlstm_follows_seo_et_al():
    torch.manual_seed(1)
    g = _ring()
    lap = _to_torch(scaled_laplacian_scipy(g))
    cell = GConvLSTM(5, 4, k=2)
    x = torch.randn(g.n_micro, 5)
    h0, c0 = torch.randn(g.n_micro, 4), torch.randn(g.n_micro, 4)
    with torch.no_grad():
        h, c = cell(x, lap, (h0, c0))
        gx, gh = cell.conv_x(x, lap), cell.conv_h(h0, lap)
        i, f, cc, o = (gx + gh).split(4, dim=1)
        i = torch.sigmoid(i + cell.peep[0] * c0)
        f = torch.sigmoid(f + cell.peep[1] * c0)
        c_want = f * c0 + i * torch.tanh(cc)
        o = torch.sigmoid(o + cell.peep[2] * c_want)
        assert torch.allclose(c, c_want, atol=1e-6)
        assert torch.allclose(h, o * torch.tanh(c_want), atol=1e-6)
        # the zero state of a new sequence is the all-zero (h, c)
        zeros = torch.zeros(g.n_micro, 4)
        assert torch.allclose(cell(x, lap)[0], cell(x, lap, (zeros, zeros))[0], atol=1e-6)


def test_graph_network_block_equals_the_concatenated_form():
    torch.manual_seed(2)
    g1, g2 = _ring(), make_graph(3, [(0, 1), (1, 2)], views=4)
    batch = _batch([g1, g2], ("adj",))
    edges = EdgeSet.of(batch)
    blk = GNBlock(6, 10, dropout=0.0).eval()
    v, e, u = torch.randn(batch.n_nodes, 6), torch.randn(len(edges.recv), 6), torch.randn(2, 6)
    with torch.no_grad():
        v1, e1, u1 = blk(v, e, u, batch, edges)
        r, s = edges.recv, edges.send
        ue = u[batch.segment[r]]
        e_want = e + blk.phi_e(torch.cat([e, v[r], v[s], ue], dim=1))
        delta = e_want - e
        agg = torch.zeros_like(v).index_add_(0, r, delta)
        agg = agg / torch.bincount(r, minlength=len(v)).clamp(min=1)[:, None]
        v_want = v + blk.phi_v(torch.cat([agg, v, u[batch.segment]], dim=1))
        means = [
            torch.cat(
                [delta[batch.segment[r] == k].mean(0), (v_want - v)[batch.segment == k].mean(0)]
            )
            for k in range(2)
        ]
        u_want = u + blk.phi_u(torch.cat([torch.stack(means), u], dim=1))
    assert torch.allclose(e1, e_want, atol=1e-5)
    assert torch.allclose(v1, v_want, atol=1e-5)
    assert torch.allclose(u1, u_want, atol=1e-5)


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
        return _to_torch(sparse.csr_matrix(op.to_dense().numpy()[np.ix_(perm, perm)]))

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


def test_stgln_split_input_convolution_equals_the_concatenation():
    torch.manual_seed(4)
    model = STGLN(16, hidden=8, k=3, dropout=0.0).eval()
    g1, g2 = _ring(), make_graph(3, [(0, 1), (1, 2)], views=4)
    batch = _batch([g1, g2], ("cheb",))
    x, u = torch.randn(batch.n_nodes, 16), torch.randn(2, 16)
    with torch.no_grad():
        ub = u[batch.segment]
        want = model.lstm.conv_x(torch.cat([x, ub, x * ub], dim=1), batch.cheb_op)
        got = model.input_gates(u, batch, model.precompute(x, batch))
    assert torch.allclose(got, want, atol=1e-5)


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
    prep = model.prepare(x, batch)
    state_ref = state = None
    for _ in range(3):
        u = torch.randn(1, 16)
        with torch.no_grad():
            ref, state_ref = model.eval()(x, u, batch, state_ref)
        got, state = prep.step(u, state)
        assert torch.allclose(ref, got, atol=1e-5)
    f_small = prep.flops_per_step()
    f_big = model.prepare(torch.randn(big.n_micro, 16), _batch([big], ops)).flops_per_step()
    assert 0 < f_small < f_big  # work grows with the graph


def test_stgln_state_matters_and_reset_clears_it_goln_has_none(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    st = STGLNLocalizer(STGLNConfig(**STGLN_SMALL, epochs=2))
    st.fit(ds, ["train"])
    assert_history_matters(st, ds, temporal=True)
    go = GOLNLocalizer(GOLNConfig(**GOLN_SMALL, epochs=1))
    go.fit(ds, ["train"])
    assert_history_matters(go, ds, temporal=False)  # per frame: history is irrelevant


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


def test_goln_default_is_the_papers_goln_row_grnn_without_mlf_tc_gc(tiny_dataset):
    """The MAV paper's GOLN row equals its Table II row without MLF, TC and GC; `goln` is that
    network, so trained alike it predicts exactly what `grnn:base` predicts."""
    from topocli.backend import create_backend

    ds = load_dataset(tiny_dataset)
    goln = create_backend("goln", params={"goln": {"feature_dim": 16, "epochs": 2}})
    base = create_backend("grnn:base", params={"grnn": {"feature_dim": 16, "epochs": 2}})
    assert goln.feature_spec().layers == ("last",) == base.feature_spec().layers
    assert not goln.model.temporal
    assert {k: v.shape for k, v in goln.model.state_dict().items()} == {
        k: v.shape for k, v in base.model.state_dict().items()
    }
    goln.fit(ds, ["train"])
    base.fit(ds, ["train"])
    seq = ds.sequences(["test"])[0]
    g = ds.environments[seq.env_id].graph
    goln.prepare(g)
    base.prepare(g)
    for a, b in zip(goln.localize(seq), base.localize(seq), strict=True):
        assert np.allclose(a.scores, b.scores, atol=1e-6)
    gn = create_backend("goln:gn")
    assert gn.feature_spec().layers == ("mlf",) and isinstance(gn.model, GOLN)
