"""Large maps: approximate descriptor search, hop counts without the M × M matrix,
k-hop subgraph windows for the graph localizers."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from helpers import make_graph

from topocli.api import Prediction
from topocli.data.native import load_dataset
from topocli.search.index import MapIndex, SearchConfig, auto_nlist
from topocli.sim.large import LatentMap, grid_graph


@pytest.fixture(scope="module")
def clustered():
    lm = LatentMap(20_000, dim=64, latent=16, seed=0)
    q, truth = lm.queries(300, noise=0.5, seed=1)
    return lm.db, q, truth


def _r1(index, q, truth):
    return float(np.mean([index.search(q[j], 1)[0][0] == truth[j] for j in range(len(q))]))


def test_auto_search_is_exact_on_small_maps_and_approximate_above_the_threshold(clustered):
    db, _, _ = clustered
    small = MapIndex(db[:5000], SearchConfig(index_above=10_000))
    assert small.kind == "exact" and not small.approximate
    assert small.info() == {"index": "exact", "micro_nodes": 5000}
    big = MapIndex(db, SearchConfig(index_above=10_000))
    info = big.info()
    assert big.kind == "pq" and info["shortlist"] == 256 and info["build_s"] >= 0
    assert info["codes"] == "PQ8x4fs"  # every code read, 8 dims a code
    ivf = MapIndex(db, SearchConfig(index="ivfpq")).info()
    assert ivf["nlist"] == auto_nlist(20_000) == 512 and ivf["nprobe"] == 256
    assert ivf["codes"] == "PQ16x4fs" and ivf["pca"] == 0  # 4 dims a code, no PCA
    # too few points to train the lists or codes: searched exactly whatever was asked
    assert MapIndex(db[:1000], SearchConfig(index="ivfpq", nlist=512)).kind == "exact"
    assert MapIndex(db[:600], SearchConfig(index="pq")).kind == "exact"
    assert MapIndex(db[:700], SearchConfig(index="pq")).kind == "pq"


@pytest.mark.parametrize("kind", ["pq", "ivfpq", "hnsw"])
def test_approximate_search_keeps_exact_recall_and_exact_scores(clustered, kind):
    db, q, truth = clustered
    exact = MapIndex(db, SearchConfig(index="exact"))
    approx = MapIndex(db, SearchConfig(index=kind, nprobe=32))
    r_exact, r_approx = _r1(exact, q, truth), _r1(approx, q, truth)
    assert 0.8 < r_exact < 1.0  # not a trivial set
    assert r_approx >= 0.98 * r_exact
    ids, sims = approx.search(q[0], 10)
    assert np.allclose(sims, db[ids] @ q[0], atol=1e-5)  # re-scored exactly
    assert np.all(np.diff(sims) <= 0)
    dense = approx.scores(q[0])
    assert dense.shape == (len(db),) and np.isneginf(dense).sum() == len(db) - 256


@pytest.mark.parametrize("kind", ["exact", "pq", "ivfpq"])
def test_batched_search_answers_each_query_as_a_single_search(clustered, kind):
    db, q, _ = clustered
    index = MapIndex(db, SearchConfig(index=kind, nprobe=32))
    ids, sims = index.search_batch(q[:40], 5)
    assert ids.shape == sims.shape == (40, 5)
    for j in range(40):
        one_ids, one_sims = index.search(q[j], 5)
        assert np.array_equal(ids[j], one_ids) and np.allclose(sims[j], one_sims, atol=1e-6)


def test_calibrated_latent_map_has_the_measured_spectrum_and_shared_mean():
    ev = 1.0 / np.arange(1, 65) ** 0.7  # a decaying spectrum, like real NetVLAD's
    lm = LatentMap(16_000, dim=64, latent=64, seed=0, spectrum=ev, offset=0.3)
    x = lm.db - lm.db.mean(0)
    got = np.linalg.svd(x, compute_uv=False) ** 2
    pr = lambda e: e.sum() ** 2 / np.sum(e**2)  # noqa: E731 — participation ratio
    assert abs(pr(got) - pr(ev)) < 0.15 * pr(ev)
    assert abs(np.linalg.norm(lm.db.mean(0)) - 0.3) < 0.03
    flat = LatentMap(16_000, dim=64, latent=64, seed=0)
    assert pr(np.linalg.svd(flat.db - flat.db.mean(0), compute_uv=False) ** 2) > 1.5 * pr(ev)
    with pytest.raises(ValueError, match="spectrum needs 64"):
        LatentMap(800, dim=64, latent=64, spectrum=ev[:10])


def test_approximate_index_builds_are_deterministic(clustered):
    db, q, _ = clustered
    for kind in ("pq", "ivfpq"):
        a = MapIndex(db, SearchConfig(index=kind), seed=3)
        b = MapIndex(db, SearchConfig(index=kind), seed=3)
        for j in range(20):
            assert np.array_equal(a.search(q[j], 20)[0], b.search(q[j], 20)[0])


def test_prediction_from_candidates_ranks_like_from_scores():
    rng = np.random.default_rng(0)
    scores = rng.integers(0, 5, 50).astype(np.float32)  # many ties: to the lower id
    full = Prediction.from_scores(scores)
    ids = rng.permutation(50)
    part = Prediction.from_candidates(ids, scores[ids], 50)
    assert np.array_equal(full.ranking, part.ranking)
    assert np.array_equal(full.scores, part.scores)
    some = Prediction.from_candidates(ids[:10], scores[ids[:10]], 50)
    assert np.isneginf(some.scores).sum() == 40 and set(some.ranking) == set(ids[:10])


def test_search_config_validation():
    for bad in ({"index": "lsh"}, {"nprobe": -1}, {"shortlist": 0}, {"hnsw_m": 2}):
        with pytest.raises(ValueError):
            SearchConfig(**bad)


def test_a_retrieval_backend_searches_through_the_index_and_says_which(tmp_path):
    from topocli_hog import HogConfig, HogLocalizer

    from topocli.data.model import Frame

    g = make_graph(40, [(k, k + 1) for k in range(39)], views=4, root=tmp_path)
    small = dict(width=32, height=32, pixels_per_cell=8)
    exact, approx = (
        HogLocalizer(HogConfig(**small)),
        HogLocalizer(HogConfig(**small, index="hnsw", shortlist=32)),
    )
    for b in (exact, approx):
        b.prepare(g)
    assert exact.search_info()["index"] == "exact" and approx.search_info()["index"] == "hnsw"
    for k in range(0, g.n_micro, 7):
        frame = Frame(rgb=g.load_view(k))
        pe, pa = exact.step(frame), approx.step(frame)
        assert pa.ranking[0] == pe.ranking[0] == k
        assert np.isneginf(pa.scores).sum() == g.n_micro - 32


def test_hops_between_searches_instead_of_the_matrix_on_large_graphs(monkeypatch):
    rng = np.random.default_rng(0)
    edges = [(k, k + 1) for k in range(59)] + [(0, 30), (10, 50)]
    g = make_graph(61, edges)  # node 60 is unreachable
    a, b = rng.integers(0, 61, (200, 5)), rng.integers(0, 61, (200, 1))
    dense = g.hop_distances[a, b]
    monkeypatch.setattr(type(g), "DENSE_HOPS_MAX", 8)
    fresh = make_graph(61, edges)
    assert np.array_equal(fresh.hops_between(a, b), dense)
    assert np.isinf(fresh.hops_between(np.array([60]), np.array([0]))).all()
    assert fresh.hops_between(np.int64(3), np.int64(0)) == 3.0
    for limit in (0, 1, 2, 5):  # counts above the limit are inf, on both paths
        clipped = np.where(dense <= limit, dense, np.inf)
        assert np.array_equal(fresh.hops_between(a, b, limit=limit), clipped)
        assert np.array_equal(g.hops_between(a, b, limit=limit), clipped)
    assert "hop_distances" not in fresh.__dict__  # the matrix was never built


def test_subgraph_renumbers_nodes_and_keeps_the_edges_inside():
    g = make_graph(6, [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (0, 5)], views=2)
    keep, hops = g.within_hops(0, 1)
    assert keep.tolist() == [0, 1, 5] and hops.tolist() == [0, 1, 1]
    sub, micro = g.subgraph(keep)
    assert sub.n_macro == 3 and micro.tolist() == [0, 1, 2, 3, 10, 11]
    assert {(e.source, e.target) for e in sub.edges} == {(0, 1), (0, 2)}
    assert np.array_equal(sub.macro_of, [0, 0, 1, 1, 2, 2])
    assert np.allclose(sub.micro_yaw, g.micro_yaw[micro])


SMALL_GRNN = dict(
    feature_dim=16, hidden=32, phi_v_out=8, rerank="none", gc_train=False, dropout=0.0
)


def test_a_window_as_large_as_the_graph_steps_exactly_like_the_full_graph(tiny_dataset):
    from topocli_grnn import GRNNConfig, GRNNLocalizer

    ds = load_dataset(tiny_dataset)
    full = GRNNLocalizer(GRNNConfig(**SMALL_GRNN, epochs=1))
    full.fit(ds, ["train"])
    windowed = GRNNLocalizer(
        dataclasses.replace(full.config, subgraph_above=0, subgraph_hops=1000, lost_below=0.0)
    )
    windowed.load_state_dict(full.state_dict())
    seq = ds.sequences(["test"])[0]
    graph = ds.environments[seq.env_id].graph
    for b in (full, windowed):
        b.prepare(graph)
        b.reset()
    assert full.search_info() is None and windowed.windows is not None
    for frame in list(seq.frames(full.modalities))[:8]:
        a, w = full.step(frame), windowed.step(frame)
        assert np.array_equal(a.ranking, w.ranking)
        assert np.allclose(a.scores, w.scores, atol=1e-6)
    info = windowed.search_info()
    assert info == {
        "subgraph_hops": 1000,
        "macro_nodes": graph.n_macro,
        "relocalisations": 1,
        "steps": 8,
    }  # re-localised on the first frame only
    assert set(w.timings) >= {"extract", "localize"} and set(a.timings) >= {"extract", "localize"}
    # the window starts above subgraph_above macro nodes, not at it
    for above, windowed_ in ((graph.n_macro, False), (graph.n_macro - 1, True)):
        edge = GRNNLocalizer(dataclasses.replace(full.config, subgraph_above=above))
        edge.load_state_dict(full.state_dict())
        edge.prepare(graph)
        assert (edge.windows is not None) == windowed_, above
    # a frame held in memory (no file to key a cache by) is localized as from its file
    frame = list(seq.frames(full.modalities))[8]
    full.reset()
    from_file = full.step(frame).scores
    full.reset()
    in_memory = full.step(dataclasses.replace(frame, path=None)).scores
    assert np.allclose(in_memory, from_file, atol=1e-5)  # a batch of one against the cache's


def test_a_small_window_scores_only_its_nodes_and_relocalises_when_lost(tiny_dataset):
    from topocli_grnn import GRNNConfig, GRNNLocalizer

    ds = load_dataset(tiny_dataset)
    b = GRNNLocalizer(GRNNConfig(**SMALL_GRNN, epochs=1, subgraph_above=0, subgraph_hops=1))
    b.fit(ds, ["train"])
    seq = ds.sequences(["test"])[0]
    graph = ds.environments[seq.env_id].graph
    b.prepare(graph)
    frames = list(seq.frames(b.modalities))[:6]
    for frame in frames:
        prev, lost = b.windows.centre, b.windows.relocalisations
        pred = b.step(frame)
        scored = set(graph.macro_of[np.flatnonzero(np.isfinite(pred.scores))].tolist())
        assert 0 < len(scored) < graph.n_macro  # a window, not the graph
        if prev is not None and b.windows.relocalisations == lost:
            assert scored == set(graph.within_hops(prev, 1)[0].tolist())
        # the next window is centred on the estimate
        assert graph.macro_of[pred.ranking[0]] == b.windows.centre
    # lost at every frame: a probability threshold no window reaches
    b.windows.lost_below = 0.999
    b.reset()
    before = b.windows.relocalisations
    for frame in frames:
        b.step(frame)
    # the first frame: no estimate, then lost; every later frame: lost once
    assert b.windows.relocalisations - before == len(frames) + 1


def test_compare_states_how_each_map_was_searched(tiny_dataset, tmp_path, cli):
    out = tmp_path / "cmp"
    res = cli(
        "compare",
        str(tiny_dataset),
        "--backends",
        "hog,hog@ann",
        "--param",
        "hog.width=32",
        "--param",
        "hog.height=32",
        "--param",
        "hog@ann.index=hnsw",
        "--set",
        "test",
        "--out",
        str(out),
    )
    assert res.code == 0, res.err
    doc = json.loads((out / "results.json").read_text())
    rows = {e["spec"]: e for e in doc["backends"]}
    assert {i["index"] for i in rows["hog"]["search"].values()} == {"exact"}
    assert {i["index"] for i in rows["hog@ann"]["search"].values()} == {"hnsw"}
    assert rows["hog@ann"]["config"]["index"] == "hnsw"
    # an HNSW search as deep as these maps are large finds what the exact search finds
    for name in ("mna", "oha"):
        assert (
            rows["hog"]["sets"]["test"]["metrics"][name]["mean"]
            == rows["hog@ann"]["sets"]["test"]["metrics"][name]["mean"]
        )


def test_latent_map_is_deterministic_and_structured():
    a, b = LatentMap(800, dim=32, latent=8, seed=4), LatentMap(800, dim=32, latent=8, seed=4)
    assert np.array_equal(a.db, b.db)
    assert np.allclose(np.linalg.norm(a.db, axis=1), 1.0, atol=1e-5)
    sib = np.mean(np.sum(a.db[0::8] * a.db[1::8], axis=1))  # two views of one place
    other = np.mean(np.sum(a.db[0:-8:8] * a.db[8::8], axis=1))  # two places
    assert 0.5 < sib < 0.8 and abs(other) < 0.1
    q, truth = a.queries(50, noise=0.3)
    assert np.array_equal(q, a.queries(50, noise=0.3)[0]) and len(set(truth)) == 50


def test_grid_graph_has_the_grid_s_size_and_degree():
    g = grid_graph(5, 4, views=2)
    assert g.n_macro == 20 and g.n_micro == 40 and len(g.edges) == 5 * 3 + 4 * 4
    assert g.hops_between(np.array([0]), np.array([19])).tolist() == [7.0]


def test_unit_descriptors_are_searched_on_a_pca_and_keep_exact_cosines():
    lm = LatentMap(16_000, dim=256, latent=16, seed=2)
    q, truth = lm.queries(200, noise=0.5, seed=3)
    exact = MapIndex(lm.db, SearchConfig(index="exact"))
    approx = MapIndex(lm.db, SearchConfig(index="ivfpq", pca=32, nlist=128, nprobe=32))
    assert approx.info()["pca"] == 32 and approx.unit
    assert _r1(approx, q, truth) >= 0.98 * _r1(exact, q, truth)
    ids, sims = approx.search(q[0], 5)
    assert np.allclose(sims, lm.db[ids] @ q[0], atol=1e-4)  # 1 - ‖q - x‖²/2 is the cosine
    # descriptors that are not unit vectors: no PCA, the inner product itself
    scaled = MapIndex(lm.db * 2.0, SearchConfig(index="ivfpq", pca=32, nlist=128, nprobe=32))
    assert not scaled.unit and scaled.info()["pca"] == 0
    ids, sims = scaled.search(q[0], 5)
    assert np.allclose(sims, 2.0 * (lm.db[ids] @ q[0]), atol=1e-4)


class _Peaked:
    """A stand-in network: probabilities peaked on the window's node most like the frame."""

    def __init__(self, rows):
        self.rows = rows

    def step(self, u, state):
        return torch.log_softmax(10.0 * (self.rows @ u[0]), dim=0), None


def test_the_window_relocalises_when_a_place_outside_it_is_much_more_like_the_frame():
    from types import SimpleNamespace

    from topocli.methods.subgraph import SubgraphStepper

    g = grid_graph(10, 1, views=1)  # a corridor of 10 places
    x = np.eye(10, dtype=np.float32)  # each place's feature points its own way
    cfg = SimpleNamespace(subgraph_hops=1, lost_below=0.0, lost_margin=0.1)
    w = SubgraphStepper(g, x, lambda sub, rows: _Peaked(rows), cfg)
    ids, p = w.step(torch.from_numpy(x[[2]]))
    assert w.centre == 2 and sorted(ids.tolist()) == [1, 2, 3] and w.relocalisations == 1
    ids, _ = w.step(torch.from_numpy(x[[8]]))  # the camera is now at place 8, far outside
    assert w.relocalisations == 2 and sorted(ids.tolist()) == [7, 8, 9]
    w.step(torch.from_numpy(x[[7]]))  # inside the window: no re-localisation
    assert w.relocalisations == 2
    off = SubgraphStepper(
        g,
        x,
        lambda sub, rows: _Peaked(rows),
        SimpleNamespace(**{**vars(cfg), "lost_margin": -1.0}),
    )
    off.step(torch.from_numpy(x[[2]]))
    ids, _ = off.step(torch.from_numpy(x[[8]]))
    assert off.relocalisations == 1 and 8 not in ids.tolist()  # the test turned off: stuck


def test_top_order_is_the_full_sort_s_first_k():
    from topocli.api import top_order

    rng = np.random.default_rng(5)
    for trial in range(200):
        n = int(rng.integers(1, 60))
        s = rng.integers(0, 6, n).astype(np.float64)  # many ties
        s[rng.random(n) < 0.1] = np.nan
        s[rng.random(n) < 0.1] = -np.inf
        ids = rng.permutation(1000)[:n]
        full = np.lexsort((ids, -s))
        for k in (0, 1, 5, n, n + 3):
            assert np.array_equal(top_order(ids, s, k), full[:k]), (trial, k)


def test_a_window_state_is_gathered_and_written_back_row_by_row():
    """The state outside a window is kept as it was; rows never set are zeros; LSTM states
    (tuples) go element by element; dtype and device follow the window's state."""
    from topocli.methods.subgraph import _gather, _scatter

    rows = torch.tensor([1, 3])
    new = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=torch.float64)
    fresh = _scatter(None, new, rows, 4)
    assert fresh.dtype == torch.float64 and fresh.device == new.device
    assert fresh.tolist() == [[0, 0], [1, 2], [0, 0], [3, 4]]
    old = torch.arange(8.0, dtype=torch.float64).reshape(4, 2)
    kept = _scatter(old.clone(), new * 10, rows, 4)
    assert kept.tolist() == [[0, 1], [10, 20], [4, 5], [30, 40]]
    h, c = _scatter((old.clone(), None), (new, new * 2), rows, 4)
    assert h.tolist() == [[0, 1], [1, 2], [4, 5], [3, 4]]
    assert c.tolist() == [[0, 0], [2, 4], [0, 0], [6, 8]]
    assert _scatter(old, None, rows, 4) is None and _gather(None, rows) is None
    assert _gather(old, rows).tolist() == [[2, 3], [6, 7]]
    g = _gather((old, old + 1), torch.tensor([2]))
    assert [t.tolist() for t in g] == [[[4, 5]], [[5, 6]]]


def test_netvlad_searches_its_shortlist_through_an_approximate_index(tmp_path):
    from topocli_netvlad import NetVLADLocalizer

    from topocli.data.model import Frame
    from topocli.methods.retrieval import NetVLADConfig

    g = make_graph(40, [(k, k + 1) for k in range(39)], views=4, root=tmp_path)
    cfg = dict(train=False, image_size=64, clusters=8)
    exact = NetVLADLocalizer(NetVLADConfig(**cfg))
    approx = NetVLADLocalizer(NetVLADConfig(**cfg, index="hnsw", shortlist=32))
    for b in (exact, approx):
        b.prepare(g)
    assert approx.search_info()["index"] == "hnsw"
    for k in range(0, g.n_micro, 19):
        frame = Frame(rgb=g.load_view(k))
        pe, pa = exact.step(frame), approx.step(frame)
        assert pa.ranking[0] == pe.ranking[0] == k
        assert np.isneginf(pa.scores).sum() == g.n_micro - 32
    # a re-ranker that needs more candidates than the shortlist gets them
    from topocli.api import StageTimer

    _, ids, _ = approx.retrieve(Frame(rgb=g.load_view(0)), StageTimer(), at_least=50)
    assert len(ids) == 50 and len(set(ids.tolist())) == 50
