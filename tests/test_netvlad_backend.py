"""The netvlad backend: training-free and trained modes, checkpoints, ranking."""

import numpy as np
import pytest

from topocli.backends import create_backend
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
