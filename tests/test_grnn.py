"""GRNN (Felicioni et al., "Vision-based Topological Localization for MAVs", §III): modules,
precomputed inference, training, checkpoints."""

import numpy as np
import pytest
import torch
from helpers import SMALL_GRNN, assert_checkpoint_reproduces, assert_history_matters, make_graph
from scipy import sparse
from topocli_grnn import GRNNConfig, GRNNLocalizer

from topocli.api import Localizer
from topocli.backends import register, unregister
from topocli.data.native import load_dataset
from topocli.eval.compare import compare
from topocli.methods.layers.graph import (
    GraphBatch,
    gcn_operator_scipy,
    neighbourhood_mean_scipy,
    sparse_to_torch,
)
from topocli.methods.layers.grnn import GRNN, PreparedGraph

SMALL = SMALL_GRNN


def test_graph_operators_follow_the_paper():
    # path 0-1-2, two views each (yaw 0 and pi)
    g = make_graph(3, [(0, 1), (1, 2)], views=2)
    mean = neighbourhood_mean_scipy(g).toarray()
    # micro 0 (macro 0): itself and both views of macro 1
    assert np.allclose(mean[0], [1 / 3, 0, 1 / 3, 1 / 3, 0, 0])
    # micro 2 (macro 1): itself and the views of macros 0 and 2
    assert np.allclose(mean[2], [0.2, 0.2, 0.2, 0, 0.2, 0.2])
    assert np.allclose(mean.sum(axis=1), 1)
    gcn = gcn_operator_scipy(g).toarray()
    deg = np.array([2, 3, 2])  # with self loops
    assert gcn[0, 0] == pytest.approx(1 / 2)
    assert gcn[0, 2] == pytest.approx(1 / np.sqrt(2 * 3))  # same heading of the neighbour
    assert gcn[0, 3] == 0  # the opposite heading does not exchange state
    assert np.allclose(gcn, gcn.T) and deg.sum() == 7
    # tc_views="place": every view of a place and of its neighbours, averaged per place
    from topocli.methods.layers.graph import gcn_place_operator_scipy

    place = gcn_place_operator_scipy(g).toarray()
    assert place[0, 0] == place[0, 1] == pytest.approx(1 / 2 / 2)  # both views of macro 0
    assert place[0, 2] == place[0, 3] == pytest.approx(1 / np.sqrt(2 * 3) / 2)
    assert place[0, 4] == 0  # macro 2 is not adjacent to macro 0
    # rows sum to those of the heading lift: the same Â, spread over the views
    assert np.allclose(place.sum(axis=1), gcn.sum(axis=1))


def test_batch_softmax_is_per_graph_and_shapes_hold():
    torch.manual_seed(0)
    g1, g2 = make_graph(3, [(0, 1), (1, 2)], views=4), make_graph(5, [(0, 1), (1, 2), (3, 4)], 4)
    batch = GraphBatch.of([g1, g2])
    model = GRNN(d=16, hidden=32, phi_v_out=8).eval()
    x = torch.randn(g1.n_micro + g2.n_micro, 16)
    u = torch.randn(2, 16)
    logp, z = model(x, u, batch)
    assert logp.shape == (32,) and z.shape == (32, 16)
    assert torch.allclose(logp[:12].exp().sum(), torch.tensor(1.0), atol=1e-5)
    assert torch.allclose(logp[12:].exp().sum(), torch.tensor(1.0), atol=1e-5)


def _permuted_batch(batch: GraphBatch, perm: np.ndarray) -> GraphBatch:
    def p(op):
        return sparse_to_torch(sparse.csr_matrix(op.to_dense().numpy()[np.ix_(perm, perm)]))

    return GraphBatch(
        p(batch.mean_op), p(batch.gcn_op), batch.segment, batch.offsets, batch.macro_of[perm]
    )


def test_grnn_is_permutation_equivariant_over_nodes():
    torch.manual_seed(1)
    g = make_graph(6, [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 0), (1, 4)], views=4)
    batch = GraphBatch.of([g])
    model = GRNN(d=16, hidden=32, phi_v_out=8).eval()
    x, u = torch.randn(g.n_micro, 16), torch.randn(1, 16)
    perm = np.random.default_rng(0).permutation(g.n_micro)
    pb = _permuted_batch(batch, perm)
    with torch.no_grad():
        a1, z1 = model(x, u, batch)
        a2, z2 = model(x, u, batch, z1)
        b1, w1 = model(x[perm], u, pb)
        b2, _ = model(x[perm], u, pb, w1)
    assert torch.allclose(a1[perm], b1, atol=1e-5)
    assert torch.allclose(a2[perm], b2, atol=1e-5)  # the temporal GCN too


@pytest.mark.parametrize("product", [False, True], ids=["paper", "xu"])
def test_precomputed_step_equals_the_network_and_counts_its_flops(product):
    torch.manual_seed(2)
    g = make_graph(5, [(0, 1), (1, 2), (2, 3), (3, 4)], views=4)
    batch = GraphBatch.of([g])
    model = GRNN(d=16, hidden=32, phi_v_out=8, product=product).eval()
    x = torch.randn(g.n_micro, 16)
    prep = PreparedGraph(model, x, batch)
    z_ref = z = None
    for _ in range(3):
        u = torch.randn(1, 16)
        with torch.no_grad():
            ref, z_ref = model(x, u, batch, z_ref)
        got, z = prep.step(u, z)
        assert torch.allclose(ref, got, atol=1e-5)
    d, h, hv, dv = 16, 32, 32, 8
    per_node = (
        h * d + d * (hv + h) + hv * dv + dv * h + h * d + d * d + d + (d * h if product else 0)
    )
    assert prep.flops_per_step() == 2 * g.n_micro * per_node
    if product:  # the X ⊙ u input is used: zeroing its weights changes the output
        before = PreparedGraph(model, x, batch).step(u, None)[0]
        with torch.no_grad():
            model.node1.phi_vu[0].weight[:, 2 * d + dv :] = 0
        after = PreparedGraph(model, x, batch).step(u, None)[0]
        assert not torch.allclose(before, after, atol=1e-4)


def test_temporal_state_matters_and_reset_clears_it(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    loc = GRNNLocalizer(GRNNConfig(**SMALL, epochs=2))
    loc.fit(ds, ["train"])
    assert_history_matters(loc, ds, temporal=True)
    notc = GRNNLocalizer(GRNNConfig(**{**SMALL, "temporal": False}, epochs=1))
    notc.fit(ds, ["train"])
    assert_history_matters(notc, ds, temporal=False)  # without TC, history is irrelevant


def test_checkpoint_round_trip_and_resumed_training(tiny_dataset, tmp_path):
    ds = load_dataset(tiny_dataset)
    straight = GRNNLocalizer(GRNNConfig(**SMALL, epochs=3))
    straight.fit(ds, ["train"])
    part = GRNNLocalizer(GRNNConfig(**SMALL, epochs=2))
    part.work_dir = tmp_path / "work"
    part.fit(ds, ["train"])
    resumed = GRNNLocalizer(GRNNConfig(**SMALL, epochs=3))
    resumed.work_dir = tmp_path / "work"
    report = resumed.fit(ds, ["train"])
    assert [h["epoch"] for h in report.history] == [1, 2, 3]
    for k, v in straight.model.state_dict().items():
        assert torch.allclose(v, resumed.model.state_dict()[k], atol=1e-6), k
    assert_checkpoint_reproduces(resumed, ds, tmp_path / "ckpt")


class _Counting(Localizer):
    name = "counting-test"
    trainable = True
    fits = 0

    from dataclasses import dataclass as _dc

    @_dc
    class Config:
        weight: float = 1.0
        flip: bool = False  # inference only

    inference_fields = frozenset({"flip"})
    variants = {"flip": {"flip": True}, "heavy": {"weight": 2.0}}

    def fit(self, data, sets=("train",), progress=None):
        from topocli.api import FitReport

        type(self).fits += 1
        self.w = np.array([self.config.weight * 10], np.float32)
        return FitReport(epochs=1)

    def state_dict(self):
        return {"w": self.w}

    def load_state_dict(self, state):
        self.w = state["w"]

    def prepare(self, graph):
        self.n = graph.n_micro

    def step(self, frame):
        from topocli.api import Prediction

        s = np.arange(self.n, dtype=np.float64) * float(self.w[0])
        return Prediction.from_scores(-s if self.config.flip else s)


def test_compare_trains_variants_that_share_weights_once(tiny_dataset):
    _Counting.fits = 0  # counted by this test alone, whichever test used the class before
    register(_Counting)
    try:
        ds = load_dataset(tiny_dataset)
        doc = compare(ds, ["counting-test", "counting-test:flip", "counting-test:heavy"], ["test"])
        trained = [e["trained"] for e in doc["backends"]]
        assert _Counting.fits == 2
        assert trained[1]["shared_with"] == "counting-test" and "shared_with" not in trained[2]
    finally:
        unregister("counting-test")


def test_a_variant_that_changes_learned_settings_cannot_reuse_a_checkpoint(tmp_path, tiny_dataset):
    from topocli.backends import create_backend
    from topocli.core.errors import BackendError

    register(_Counting)
    try:
        b = create_backend("counting-test")
        b.fit(load_dataset(tiny_dataset))
        b.save(tmp_path / "ck")
        flipped = create_backend("counting-test:flip", checkpoint=tmp_path / "ck")
        assert flipped.config.flip and flipped.w[0] == 10
        with pytest.raises(BackendError, match="changes what training learns"):
            create_backend("counting-test:heavy", checkpoint=tmp_path / "ck")
    finally:
        unregister("counting-test")


def test_train_cli_applies_overrides_and_rejects_bad_ones(cli, tiny_dataset, tmp_path):
    import json

    out = tmp_path / "ck"
    r = cli(
        "train", "--backend", "grnn:nogc", tiny_dataset, "--out", out,
        "--param", "grnn.epochs=1", "--param", "grnn.feature_dim=16", "--param", "grnn.hidden=32",
        "--param", "grnn:nogc.gc_train=false",
    )  # fmt: skip
    assert r.code == 0, r.err
    cfg = json.loads((out / "config.json").read_text())["config"]
    assert cfg["epochs"] == 1 and cfg["feature_dim"] == 16 and cfg["rerank"] == "none"
    assert not (tmp_path / ".ck.training").exists()  # the resumable state is gone once saved
    bad = cli("train", "--backend", "grnn", tiny_dataset, "--out", out, "--param", "grnn.nosuch=1")
    assert bad.code != 0 and "nosuch" in bad.err and "Traceback" not in bad.err


def test_bench_reports_flops_against_a_matmul_peak():
    from topocli.eval.bench import bench_backend

    doc = bench_backend("grnn:nogc", [4, 8], repeats=1, frames=2, prepare_repeats=1)
    assert doc["matmul_peak_gflops"] > 1
    small, big = doc["sizes"]
    assert big["gflop_per_step"] == pytest.approx(2 * small["gflop_per_step"])  # linear in N
    # the fraction is the step's achieved rate over the peak measured in the same run (both
    # timings, so no bound on it here: a loaded machine moves either)
    for e in (small, big):
        sec = e["step_ms"]["localize"]["median"] / 1e3
        assert e["localize_gflops"] == pytest.approx(e["gflop_per_step"] / sec)
        assert e["roofline_fraction"] == pytest.approx(
            e["localize_gflops"] / doc["matmul_peak_gflops"]
        )
        assert e["roofline_fraction"] > 0
    assert set(big["step_ms"]) >= {"extract", "localize", "total"}


def test_a_map_smaller_than_the_pca_shrinks_it_and_says_so(tiny_dataset, tmp_path):
    ds = load_dataset(tiny_dataset)
    said = []
    loc = GRNNLocalizer(GRNNConfig(**{**SMALL, "feature_dim": 2_000}, epochs=1))
    loc.fit(ds, ["train"], progress=said.append)
    n_nodes = ds.environments[ds.sequences(["train"])[0].env_id].graph.n_micro
    assert loc.config.feature_dim == n_nodes
    assert any(f"PCA to {n_nodes} dimensions instead of 2000" in m for m in said)
    loc.save(tmp_path / "ck")
    back = GRNNLocalizer.load(tmp_path / "ck")
    assert back.config.feature_dim == n_nodes
    other = GRNNLocalizer(GRNNConfig(**{**SMALL, "feature_dim": 2_000}))
    other.load_state_dict(loc.state_dict())  # compare's shared training path
    assert other.config.feature_dim == n_nodes


def test_gc_is_a_component_grnn_owns_and_reranks_only_the_top_five(tiny_dataset, tmp_path):
    """§III-B5: the top-5 micro nodes re-ordered by probability × consistency; the module is a
    GeometricConsistency (not a Localizer) whose weights travel in GRNN's checkpoint."""
    from topocli.api import Localizer
    from topocli.methods.rerank.consistency import GeometricConsistency

    ds = load_dataset(tiny_dataset)
    cfg = {**SMALL, "rerank": "gc", "gc_pca_dim": 0, "epochs": 1}
    loc = GRNNLocalizer(GRNNConfig(**cfg))
    assert isinstance(loc.gc, GeometricConsistency) and not isinstance(loc.gc, Localizer)
    loc.fit(ds, ["train"])
    assert loc.train_info["gc_seconds"] == 0.0  # fitted on each map, not trained
    plain = GRNNLocalizer(GRNNConfig(**{**cfg, "rerank": "none"}))
    plain.load_state_dict(loc.state_dict())
    seq = ds.sequences(["test"])[0]
    g = ds.environments[seq.env_id].graph
    loc.prepare(g)
    plain.prepare(g)
    assert plain.gc.verifier is None and loc.gc.verifier is not None  # no GC work without it
    for a, b in zip(loc.localize(seq), plain.localize(seq), strict=True):
        top = np.argsort(-b.scores, kind="stable")[:5]
        assert set(np.argsort(-a.scores, kind="stable")[:5]) == set(top)
        rest_a = np.argsort(-a.scores, kind="stable")[5:]
        rest_b = np.argsort(-b.scores, kind="stable")[5:]
        assert np.array_equal(rest_a, rest_b)
        assert "rerank" in a.timings
    # the order of the five: consistency × probability, highest first, ties by probability
    g5 = np.array([0.2, 1.0, 0.6, 0.4, 0.8])
    loc.gc.consistency = lambda frame, cand: g5[: len(cand)]
    for a, b in zip(loc.localize(seq), plain.localize(seq), strict=True):
        cand = np.argsort(-b.scores, kind="stable")[:5]
        pc = b.scores[cand]
        want = cand[np.lexsort((-pc, -(pc * g5)))]
        assert np.array_equal(np.argsort(-a.scores, kind="stable")[:5], want)
    del loc.gc.consistency  # the module's own again
    assert any(k.startswith("gc.netvlad.") for k in loc.state_dict())
    assert_checkpoint_reproduces(loc, ds, tmp_path / "ckpt")


def test_place_variant_moves_state_between_the_views_of_a_place(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    loc = GRNNLocalizer(GRNNConfig(**SMALL, tc_views="place", epochs=1))
    assert loc.graph_ops == ("mean", "gcn_place")
    loc.fit(ds, ["train"])
    assert_history_matters(loc, ds, temporal=True)
    g = ds.environments[ds.sequences(["test"])[0].env_id].graph
    batch = loc._batch([g])
    op = batch.gcn_op.to_dense().numpy()
    same_place = g.macro_of[:, None] == g.macro_of[None, :]
    assert (op[same_place] > 0).all()  # every view of a place exchanges state
    with pytest.raises(ValueError, match="tc_views"):
        GRNNConfig(tc_views="all")


def test_a_variant_applied_to_a_checkpoint_changes_the_gc_scorer(tiny_dataset, tmp_path):
    """grnn:sgc loaded from a grnn (GC) checkpoint re-ranks with rapid spatial scoring: the
    scorer was fixed at construction, so every grnn:sgc row from a checkpoint ran RANSAC."""
    from topocli.backends import create_backend

    ds = load_dataset(tiny_dataset)
    cfg = {**SMALL, "rerank": "gc", "gc_pca_dim": 0, "epochs": 1}
    loc = GRNNLocalizer(GRNNConfig(**cfg))
    loc.fit(ds, ["train"])
    loc.save(tmp_path / "ckpt")
    seq = ds.sequences(["test"])[0]
    g = ds.environments[seq.env_id].graph
    runs = {}
    for spec in ("grnn", "grnn:sgc"):
        b = create_backend(spec, checkpoint=tmp_path / "ckpt")
        b.prepare(g)
        assert b.gc.verifier.cfg.scorer == ("rapid" if spec == "grnn:sgc" else "ransac")
        runs[spec] = [p.scores for p in b.localize(seq)]
    fresh = GRNNLocalizer(GRNNConfig(**{**cfg, "rerank": "sgc"}))
    fresh.load_state_dict(loc.state_dict())
    fresh.prepare(g)
    for a, b in zip(runs["grnn:sgc"], fresh.localize(seq), strict=True):
        assert np.array_equal(a, b.scores)


def test_a_grnn_without_the_temporal_gcn_counts_no_state_product():
    """Without TC (Table II's rows without it) a step has no GCN over the previous state: the
    d² product per node drops out of the FLOP count."""
    from helpers import make_graph

    from topocli.methods.layers.graph import GraphBatch
    from topocli.methods.layers.grnn import GRNN, PreparedGraph

    g = make_graph(3, [(0, 1), (1, 2)], views=2)
    x = torch.randn(g.n_micro, 16)
    counts = {}
    for temporal in (True, False):
        model = GRNN(d=16, hidden=32, phi_v_out=8, temporal=temporal).eval()
        counts[temporal] = PreparedGraph(model, x, GraphBatch.of([g])).flops_per_step()
    assert counts[True] - counts[False] == 2 * g.n_micro * 16 * 16


def test_an_untrained_localizer_s_projection_is_seeded_orthonormal_and_flat():
    """The benchmarks' stand-in for the PCA: orthonormal rows, no centring, every axis
    explaining the same share; the same for a seed, another for another seed."""
    cfg = GRNNConfig(**SMALL)
    a, b, c = GRNNLocalizer(cfg, seed=3), GRNNLocalizer(cfg, seed=3), GRNNLocalizer(cfg, seed=4)
    for loc in (a, b, c):
        loc.init_untrained()
    p, d = a.pca, cfg.feature_dim
    assert p.components.shape[0] == d and p.components.dtype == np.float32
    assert np.allclose(p.components @ p.components.T, np.eye(d), atol=1e-5)
    assert not p.mean.any() and np.array_equal(
        p.explained_variance_ratio, np.full(d, 1 / d, np.float32)
    )
    assert p.explained_variance_ratio.dtype == np.float32
    assert a.flops_per_step() is None  # nothing prepared yet
    assert np.array_equal(p.components, b.pca.components)
    assert not np.allclose(p.components, c.pca.components)
    kept = a.pca
    a.init_untrained()  # a PCA already there is kept
    assert a.pca is kept


def test_a_step_given_its_precomputed_terms_does_not_recompute_them(monkeypatch):
    """Training computes Φ^v(X) and the frame-independent terms once per sequence window and
    hands them to every frame's step; a step given them uses them."""
    from topocli.methods.layers.graph import GraphBatch
    from topocli.methods.layers.grnn import GRNN

    torch.manual_seed(0)
    g = make_graph(4, [(0, 1), (1, 2), (2, 3)], views=2)
    batch = GraphBatch.of([g])
    model = GRNN(d=8, hidden=16, phi_v_out=4).eval()
    x, u = torch.randn(g.n_micro, 8), torch.randn(1, 8)
    with torch.no_grad():
        pre = model.precompute(x, batch)
        want, _ = model(x, u, batch, None)
        calls = []
        monkeypatch.setattr(model, "precompute", lambda *a: calls.append(1))
        got, _ = model(x, u, batch, None, pre)
    assert calls == [] and torch.allclose(got, want, atol=1e-6)


def test_a_training_free_gc_fits_its_wpca_per_map_on_gc_pca_samples(tiny_dataset, tmp_path):
    """gc_pca_samples sets the per-map WPCA fit of a training-free GC module, also on a loaded
    checkpoint (make demo keeps that fit brief); a trained module's WPCA comes from training, so
    two trainings that differ only in it are not one training."""
    from topocli.backends import create_backend

    ds = load_dataset(tiny_dataset)
    cfg = {**SMALL, "rerank": "gc", "gc_train": False, "gc_pca_dim": 16, "epochs": 1}
    loc = GRNNLocalizer(GRNNConfig(**cfg))
    loc.fit(ds, ["train"])
    loc.save(tmp_path / "ckpt")
    g = ds.environments[ds.sequences(["test"])[0].env_id].graph
    samples = {}
    for n in (None, 40):
        params = {"grnn": {"gc_pca_samples": n}} if n else None
        b = create_backend("grnn", checkpoint=tmp_path / "ckpt", params=params)
        b.prepare(g)
        d = b.gc.descriptor
        assert d.config.pca_samples == (n or 20_000)
        samples[n] = d.pca_info["samples"]
        assert d.pca_info["dim"] == 16 and b.gc.verifier.pca[1].shape[1] == 16
    assert samples[40] == 40 < samples[None]
    free = [GRNNLocalizer(GRNNConfig(**{**cfg, "gc_pca_samples": n})) for n in (40, 50)]
    assert free[0].training_key() == free[1].training_key()
    trained = {**cfg, "gc_train": True}
    keys = [GRNNLocalizer(GRNNConfig(**{**trained, "gc_pca_samples": n})) for n in (40, 50)]
    assert keys[0].training_key() != keys[1].training_key()


def test_a_trained_gc_module_is_fitted_on_the_training_sets(tiny_dataset, monkeypatch):
    """With gc_train, GRNN's fit trains the GC module's NetVLAD on the data and sets the
    network trained on (the module's own training is NetVLAD's, tested there), its state
    beside the network's, and records the seconds it took."""
    from topocli.methods.rerank.consistency import GeometricConsistency

    ds = load_dataset(tiny_dataset)
    loc = GRNNLocalizer(GRNNConfig(**{**SMALL, "rerank": "gc", "gc_train": True, "epochs": 1}))
    loc.work_dir = tiny_dataset.parent / "state"
    seen = []

    def fit(self, data, sets, progress=None, work_dir=None):
        seen.append((data, list(sets), work_dir))
        return 2.5

    monkeypatch.setattr(GeometricConsistency, "fit", fit)
    loc.fit(ds, ["train"])
    assert seen == [(ds, ["train"], loc.work_dir)]
    assert loc.train_info["gc_seconds"] == 2.5


def test_an_epoch_record_is_the_mean_loss_over_the_frames_it_counted(tiny_dataset, monkeypatch):
    """A graph localizer's epoch: the loss averaged over every frame of every batch that
    counts in it, and the number of those frames."""
    from topocli.methods.graph_localizer import GraphLocalizer

    ds = load_dataset(tiny_dataset)
    loc = GRNNLocalizer(
        GRNNConfig(**{**SMALL, "epochs": 1, "batch_sequences": 1, "validation": 0.0})
    )
    batches = []
    original = GraphLocalizer._train_batch

    def spy(self, *args, **kwargs):
        out = original(self, *args, **kwargs)
        batches.append(out)
        return out

    monkeypatch.setattr(GraphLocalizer, "_train_batch", spy)
    (epoch,) = loc.fit(ds, ["train", "tr-t", "tr-a"]).history  # three sequences, one a batch
    assert len(batches) >= 2 and all(n > 0 for _, n in batches)
    assert epoch["samples"] == sum(n for _, n in batches)
    assert epoch["loss"] == pytest.approx(sum(t for t, _ in batches) / epoch["samples"])


def test_truncated_back_propagation_sums_the_loss_of_every_window(tiny_dataset):
    """With the weights held still (lr 0, no dropout) the state carried across windows makes
    the epoch's loss the same whatever the window: every window's loss is summed, not only
    the last one's."""
    ds = load_dataset(tiny_dataset)
    losses = []
    for window in (3, 1000):
        cfg = {**SMALL, "epochs": 1, "lr": 0.0, "weight_decay": 0.0, "validation": 0.0}
        loc = GRNNLocalizer(GRNNConfig(**cfg, window=window), seed=0)
        losses.append(loc.fit(ds, ["train"]).history[0]["loss"])
    assert losses[0] == pytest.approx(losses[1], rel=1e-5)
