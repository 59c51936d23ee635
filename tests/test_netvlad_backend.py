"""The netvlad backend: training-free and trained modes, checkpoints, ranking."""

import numpy as np
import pytest
import torch
from helpers import make_graph, spy_calls

from topocli.backends import create_backend
from topocli.core.images import write_rgb
from topocli.data.native import load_dataset
from topocli.eval.compare import compare

SMALL = {
    "image_size": 64,
    "stage": "block10",
    "clusters": 8,
    "epochs": 3,
    "queries_per_epoch": 200,
    "negatives": 4,
}


@pytest.fixture
def small_netvlad():
    from topocli_netvlad import NetVLADConfig, NetVLADLocalizer

    def make(**over):
        return NetVLADLocalizer(NetVLADConfig(**{**SMALL, **over}), seed=0)

    return make


def test_node_images_retrieve_their_own_view(tiny_dataset, small_netvlad):
    ds = load_dataset(tiny_dataset)
    g = ds.environments["test-000"].graph
    b = small_netvlad(train=False)
    b.prepare(g)
    from topocli.data.model import Frame

    hits = sum(int(b.step(Frame(rgb=g.load_view(i))).ranking[0] == i) for i in range(g.n_micro))
    assert hits >= 0.9 * g.n_micro
    pred = b.step(Frame(rgb=g.load_view(0)))
    assert pred.scores.shape == (g.n_micro,) and set(pred.timings) == {"extract", "localize"}


def test_training_lowers_the_ranking_loss_and_checkpoints_round_trip(
    tiny_dataset, small_netvlad, tmp_path
):
    ds = load_dataset(tiny_dataset)
    b = small_netvlad()
    report = b.fit(ds, ["train"])
    losses = [h["loss"] for h in report.history]
    assert len(losses) == 3 and losses[-1] < losses[0]
    b.save(tmp_path / "ck")
    back = create_backend("netvlad", checkpoint=tmp_path / "ck")
    g = ds.environments["test-000"].graph
    b.prepare(g)
    back.prepare(g)
    from topocli.data.model import Frame

    f = Frame(rgb=ds.sets["test"][0].frame(0).rgb)
    assert np.allclose(b.step(f).scores, back.step(f).scores, atol=1e-5)


def test_what_a_training_and_a_training_free_fit_record(tiny_dataset, small_netvlad):
    ds = load_dataset(tiny_dataset)
    b = small_netvlad(epochs=1, lr=3e-4, pca_dim=8, pca_samples=400)
    report = b.fit(ds, ["train"])
    assert report.epochs == len(report.history) == 1 and report.seconds > 0
    assert report.history[0]["lr"] == 3e-4  # the configured rate, not Adam's default
    # every training frame is a query with negatives (24 in the tiny world's one flight)
    assert report.history[0]["samples"] == 24
    assert b.train_info == {
        "queries": 24,
        "environments": 1,
        "mode": "triplet",
        "fit_on": "train",
        "input_hw": [64, 64],
        # WPCA samples: the map's 32 views, and the one window of each 4 × 4 stage map
        "pca": {"dim": 8, "samples": 64},
    }
    assert b.pca_proj.shape == (8 * 112, 8)  # WPCA fitted on the training maps
    free = small_netvlad(train=False)
    report = free.fit(ds, ["train"])
    assert report.epochs == 0 and report.history == [] and report.seconds >= 0
    assert free.train_info == {"mode": "kmeans", "fit_on": "map", "environments": 0}
    assert free.initialised is False  # fitted on each map in prepare


def test_a_training_state_resumes_on_its_dataset_only(tiny_dataset, tmp_path, small_netvlad):
    from topocli.sim.toy_dataset import generate_toy_dataset

    ds = load_dataset(tiny_dataset)
    a = small_netvlad(epochs=2)
    a.work_dir = tmp_path / "work"
    first = a.fit(ds, ["train"]).history
    # a longer run on the same data resumes after the two epochs it finds
    b = small_netvlad(epochs=3)
    b.work_dir = tmp_path / "work"
    resumed = b.fit(ds, ["train"]).history
    assert len(resumed) == 3 and resumed[:2] == first
    # on another dataset the state is not this run's: three fresh epochs
    generate_toy_dataset(tmp_path / "other", "tiny", seed=1)
    other = load_dataset(tmp_path / "other")
    c = small_netvlad(epochs=3)
    c.work_dir = tmp_path / "work"
    history = c.fit(other, ["train"]).history
    fresh = small_netvlad(epochs=1).fit(other, ["train"]).history
    assert history[0]["loss"] == pytest.approx(fresh[0]["loss"]) != first[0]["loss"]


def test_clusters_start_at_kmeans_of_the_maps_local_descriptors():
    """Every cell of every stage map is one of four directions: k-means of the local
    descriptors (each cell's C-vector) finds them, and the layer's centroids are them."""
    from topocli_netvlad import NetVLADConfig, NetVLADLocalizer

    b = NetVLADLocalizer(NetVLADConfig(**{**SMALL, "clusters": 4, "train": False}), seed=3)
    c, h, w = b.map_shape
    rng = np.random.default_rng(0)
    dirs = np.linalg.qr(rng.standard_normal((c, 4)))[0].T.astype(np.float32)  # 4 × C
    maps = dirs[rng.integers(0, 4, (20, h, w))]  # N × H × W × C: a direction per cell
    feats = np.ascontiguousarray(maps.transpose(0, 3, 1, 2)).reshape(20, -1)
    b._init_clusters(feats)
    got = b.layer.centroids.detach().numpy()
    assert np.allclose(np.sort(np.abs(got @ dirs.T).max(1)), 1.0, atol=1e-4)
    assert sorted(np.abs(got @ dirs.T).argmax(1).tolist()) == [0, 1, 2, 3]


def test_a_checkpoint_keeps_its_wpca(tiny_dataset, small_netvlad, tmp_path):
    ds = load_dataset(tiny_dataset)
    b = small_netvlad(epochs=1, pca_dim=8, pca_samples=400)
    b.fit(ds, ["train"])
    b.save(tmp_path / "ck")
    back = create_backend("netvlad", checkpoint=tmp_path / "ck")
    assert back.pca_proj is not None and np.array_equal(back.pca_proj, b.pca_proj)
    g = ds.environments["test-000"].graph
    feats = b.provider.for_paths([g.view_path(i) for i in range(4)])
    assert back.describe(feats).shape == (4, 8)
    assert np.allclose(back.describe(feats), b.describe(feats), atol=1e-6)


def test_a_map_fitted_again_gets_its_own_clusters_back(tiny_dataset, small_netvlad):
    """The per-map fits are reused across backends of a process: the stored fit must be a
    copy, not a view of the layer that the next map's fit overwrites."""
    ds = load_dataset(tiny_dataset)
    a, other = ds.environments["test-000"].graph, ds.environments["train-000"].graph
    b = small_netvlad(train=False)
    b.prepare(a)
    first = b.layer.centroids.detach().clone()
    b.prepare(other)
    assert not torch.equal(first, b.layer.centroids)
    b.prepare(a)
    assert torch.equal(first, b.layer.centroids)


def test_the_backend_is_built_on_the_device_it_is_given():
    from topocli_netvlad import NetVLADConfig, NetVLADLocalizer

    b = NetVLADLocalizer(NetVLADConfig(**SMALL), device="meta", seed=0)
    assert b.device == "meta" and b.layer.centroids.device.type == "meta"


def test_netvlad_beats_sad_on_the_tiny_world(tiny_dataset):
    from dataclasses import dataclass

    from topocli_netvlad import NetVLADConfig, NetVLADLocalizer

    from topocli.backends import register, unregister

    @dataclass
    class SmallConfig(NetVLADConfig):
        image_size: int = 64
        stage: str = "block10"
        clusters: int = 8
        train: bool = False

    class Small(NetVLADLocalizer):
        name = "netvlad-small"
        Config = SmallConfig

    register(Small)
    try:
        res = compare(
            load_dataset(tiny_dataset),
            ["sad", "netvlad-small"],
            ["tr-t", "tr-a", "test", "test-shift"],
        )
    finally:
        unregister("netvlad-small")
    sad, nv = (
        [b["sets"][s]["metrics"]["mna"]["mean"] for s in ("tr-t", "tr-a", "test", "test-shift")]
        for b in res["backends"]
    )
    assert np.mean(nv) > np.mean(sad), (sad, nv)
    # training-free: nothing to train; k-means runs on each evaluated map in prepare
    assert res["backends"][1]["trained"] is None


def test_a_training_free_fit_per_map_is_shared_by_rows_with_the_same_fit(tmp_path, monkeypatch):
    """netvlad:kmeans-pca512, patchnetvlad:5 and its variants fit identical clusters and WPCA
    on a map: the second row takes the first's fit (the same state); other settings refit."""
    from topocli_netvlad import NetVLADLocalizer

    import topocli.methods.retrieval as retrieval
    from topocli.methods.retrieval import NetVLADConfig

    monkeypatch.setattr(retrieval, "_MAP_FITS", {})
    fits = spy_calls(
        monkeypatch,
        retrieval.NetVLADDescriptor,
        "_init_clusters",
        lambda self, *a, **kw: self.config.clusters,
    )
    g = make_graph(6, [(k, k + 1) for k in range(5)], views=2, root=tmp_path)
    cfg = dict(train=False, image_size=64, clusters=4)
    a, b = NetVLADLocalizer(NetVLADConfig(**cfg)), NetVLADLocalizer(NetVLADConfig(**cfg))
    a.prepare(g)
    b.prepare(g)
    assert fits == [4]
    for k, v in a.state_dict().items():
        assert np.array_equal(v, b.state_dict()[k]), k
    # WPCA settings of a row without a WPCA do not shape its fit: shared
    NetVLADLocalizer(NetVLADConfig(**{**cfg, "pca_samples": 7})).prepare(g)
    assert fits == [4]
    NetVLADLocalizer(NetVLADConfig(**{**cfg, "clusters": 3})).prepare(g)
    assert fits == [4, 3]
    # the oldest fits go first once the cache is full
    monkeypatch.setattr(retrieval, "MAP_FITS_KEPT", 1)
    g2 = make_graph(7, [(k, k + 1) for k in range(6)], views=2, root=tmp_path / "g2")
    a.prepare(g2)  # evicts both fits of g
    a.prepare(g2)
    assert fits == [4, 3, 4] and len(retrieval._MAP_FITS) == 1
    a.prepare(g)
    assert fits == [4, 3, 4, 4]


def test_a_training_free_checkpoint_fits_each_map_anew_a_published_one_does_not(tmp_path):
    from topocli_netvlad import NetVLADLocalizer

    from topocli.methods.retrieval import NetVLADConfig

    cfg = NetVLADConfig(train=False, image_size=64, clusters=4)
    g1 = make_graph(6, [(k, k + 1) for k in range(5)], views=2, root=tmp_path / "a")
    g2 = make_graph(6, [(k, k + 1) for k in range(5)], views=2, root=tmp_path / "b")
    for i in range(g2.n_micro):  # a map of the same size with other images
        write_rgb(g2.view_path(i), 255 - g2.load_view(i, "rgb"))
    first = NetVLADLocalizer(cfg)
    first.prepare(g1)
    loaded = NetVLADLocalizer(cfg)
    loaded.load_state_dict(first.state_dict())
    assert not loaded.initialised
    loaded.prepare(g2)
    fresh = NetVLADLocalizer(cfg)
    fresh.prepare(g2)
    c = "netvlad.centroids"
    assert np.array_equal(loaded.state_dict()[c], fresh.state_dict()[c])  # g2's own clusters
    assert not np.array_equal(loaded.state_dict()[c], first.state_dict()[c])
    # a published WPCA's bias travels with the state
    state = {**first.state_dict(), "pca.mean": np.zeros(4 * 112, np.float32),
             "pca.projection": np.eye(4 * 112, 8, dtype=np.float32),
             "pca.bias": np.arange(8, dtype=np.float32)}  # fmt: skip
    again = NetVLADLocalizer(cfg)
    again.load_state_dict(state)
    assert np.array_equal(again.state_dict()["pca.bias"], np.arange(8, dtype=np.float32))
    again.published = "file.pth.tar"  # loaded as published: its clusters are kept
    again.load_state_dict(state)
    assert again.initialised


def test_fit_records_by_mode_place_zero_frames_and_the_fp16_refusal(tiny_dataset, small_netvlad):
    import time

    from topocli.core.errors import BackendError

    ds = load_dataset(tiny_dataset)
    published = small_netvlad()
    published.published = "authors.pth.tar"  # as used from the authors' file: nothing to learn
    report = published.fit(None)
    assert (report.epochs, report.seconds, report.history) == (0, 0.0, [])
    t0 = time.perf_counter()
    report = small_netvlad(train=False).fit(ds, ["train"])  # fitted per map: nothing now
    assert report.epochs == 0 and 0 < report.seconds <= time.perf_counter() - t0
    free = small_netvlad(train=False, fit_on="train")  # clusters of the training maps
    free.fit(ds, ["train"])
    assert free.train_info["queries"] == 0 and free.train_info["mode"] == "kmeans"
    # tr-a's flight has 5 frames at place 0: every frame with ground truth is a query
    b = small_netvlad(epochs=1)
    t0 = time.perf_counter()
    report = b.fit(ds, ["tr-a"])
    assert b.train_info["queries"] == 24 and 0 < report.seconds <= time.perf_counter() - t0
    with pytest.raises(BackendError, match="^netvlad: training in fp16 needs loss scaling"):
        small_netvlad(precision="fp16").fit(ds, ["train"])


def test_training_on_sets_without_ground_truth_is_one_line(tiny_dataset, small_netvlad):
    import csv

    from topocli.core.errors import BackendError

    path = tiny_dataset / "envs" / "train-000" / "sequences" / "seq-000" / "frames.csv"
    rows = list(csv.DictReader(path.open()))
    for r in rows:
        r["gt_micro"] = r["gt_macro"] = "-1"
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with pytest.raises(BackendError) as err:
        small_netvlad(epochs=1).fit(load_dataset(tiny_dataset), ["train"])
    assert err.value.message == "netvlad: the training sets have no frames with ground truth"


def test_netvlad_rows_take_the_seed_they_are_given():
    from topocli_netvlad import NetVLADConfig, NetVLADLocalizer

    cfg = NetVLADConfig(train=False, image_size=64, clusters=4)
    assert NetVLADLocalizer(cfg).seed == 0 and NetVLADLocalizer(cfg, seed=5).seed == 5


def test_kmeans_runs_on_a_seeded_sample_of_distinct_local_descriptors(monkeypatch):
    from topocli_netvlad import NetVLADConfig, NetVLADLocalizer

    import topocli.methods.retrieval as retrieval

    seen = []

    def capture(x, k, seed=0):
        seen.append((x.copy(), k, seed))
        return x[:k]

    monkeypatch.setattr(retrieval, "kmeans_centroids", capture)
    cfg = NetVLADConfig(**{**SMALL, "clusters": 4, "train": False, "kmeans_descriptors": 50})
    b = NetVLADLocalizer(cfg, seed=3)
    c, h, w = b.map_shape
    feats = np.random.default_rng(0).standard_normal((6, c * h * w)).astype(np.float32)
    b._init_clusters(feats)
    x, k, seed = seen[-1]
    assert len(x) == 50 < 6 * h * w and k == 4 and seed == 3
    assert len({r.tobytes() for r in x}) == 50  # drawn without replacement
    local = feats.reshape(6, c, h * w).transpose(0, 2, 1).reshape(-1, c)
    rows = {r.tobytes(): i for i, r in enumerate(local)}
    want = np.sort(np.random.default_rng(3).choice(len(local), 50, replace=False))
    assert sorted(rows[r.tobytes()] for r in x) == want.tolist()
