"""The graph localizers' training schedule: the paper's optimiser with decay steps
in proportion, validation on held-out *scenes*, early stopping, the best epoch kept, the
schedule recorded, and the decayed rate restored on resume."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from helpers import SMALL_GRNN as SMALL
from helpers import Killed, kill_after_writes
from topocli_grnn import GRNNConfig, GRNNLocalizer

from topocli.data.native import load_dataset
from topocli.methods.graph_localizer import validation_split


def test_decay_steps_follow_the_papers_shape():
    assert GRNNConfig().lr == 1e-4 and GRNNConfig().lr_decay == 0.7
    assert GRNNConfig(epochs=80).decay_step == 20  # the paper: x0.7 every 20 of 80 epochs
    assert GRNNConfig(epochs=20).decay_step == 5
    assert GRNNConfig(epochs=2).decay_step == 1
    assert GRNNConfig(epochs=20, lr_step=7).decay_step == 7
    sch = GRNNConfig(epochs=12).schedule()
    assert sch["decay_every_epochs"] == 3 and sch["paper"]["decay_every_epochs"] == 20
    for bad in ({"epochs": 0}, {"lr_step": 0}, {"validation": 1.0}, {"patience": 0}):
        with pytest.raises(ValueError):
            GRNNConfig(**bad)


def _seqs(envs_and_counts):
    return [SimpleNamespace(env_id=e) for e, n in envs_and_counts for _ in range(n)]


def test_validation_holds_out_whole_scenes_not_in_other_sets_first():
    seqs = _seqs([("a", 3), ("b", 2), ("c", 3), ("d", 1)])
    val, train, held = validation_split(seqs, {"a", "b", "c"}, 0.25, np.random.default_rng(0))
    assert held == ["d"]  # the one scene no evaluation set uses goes first
    assert sorted(val + train) == list(range(len(seqs)))
    assert {seqs[k].env_id for k in val} == {"d"}
    assert not {seqs[k].env_id for k in train} & set(held)
    val, train, held = validation_split(seqs, set(), 0.5, np.random.default_rng(1))
    assert len(held) == 2 and not {seqs[k].env_id for k in train} & set(held)
    # one scene: nothing can be held out; share 0: nothing is
    assert validation_split(_seqs([("a", 4)]), set(), 0.3, np.random.default_rng(0))[2] == []
    assert validation_split(seqs, set(), 0.0, np.random.default_rng(0))[2] == []


def test_best_epoch_kept_schedule_recorded_and_decayed_rate_resumed(tiny_dataset, tmp_path):
    ds = load_dataset(tiny_dataset)
    sets = ["train", "tr-a"]  # two scenes: one trains, one validates
    cfg = dict(SMALL, epochs=4, lr=3e-3, lr_step=1, validation=0.5)
    loc = GRNNLocalizer(GRNNConfig(**cfg))
    report = loc.fit(ds, sets)
    info = loc.train_info
    assert len(info["validation_environments"]) == 1 and info["validation_sequences"] >= 1
    assert info["schedule"]["decay_every_epochs"] == 1 and info["schedule"]["lr"] == 3e-3
    lrs = [h["lr"] for h in report.history]
    assert lrs == pytest.approx([3e-3 * 0.7**k for k in range(4)])
    vals = [h["val_mna"] for h in report.history]
    assert info["best_epoch"] == 1 + int(np.argmax(vals))
    assert report.metrics["val_mna"] == max(vals)
    loc.save(tmp_path / "ckpt")  # the checkpoint records the schedule it was trained with
    doc = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert doc["train"]["schedule"] == info["schedule"] and doc["train"]["best_epoch"] >= 1
    # resumed from 2 epochs to 4: same rates, same weights as the straight run
    part = GRNNLocalizer(GRNNConfig(**{**cfg, "epochs": 2}))
    part.work_dir = tmp_path / "w"
    part.fit(ds, sets)
    again = GRNNLocalizer(GRNNConfig(**cfg))
    again.work_dir = tmp_path / "w"
    rep2 = again.fit(ds, sets)
    assert [h["lr"] for h in rep2.history] == pytest.approx(lrs)
    assert again.train_info["best_epoch"] == info["best_epoch"]
    for k, v in loc.model.state_dict().items():
        assert torch.allclose(v, again.model.state_dict()[k], atol=1e-6), k


def test_the_validation_mna_is_the_place_accuracy_on_the_held_out_scene(tiny_dataset):
    """The per-epoch validation number is what localizing the held-out scene's sequences gives:
    the share of their frames with ground truth whose top-1 micro node lies in the right
    place, with the state carried from frame to frame (the best epoch's weights are kept, so
    the final model scores the best value)."""
    ds = load_dataset(tiny_dataset)
    sets = ["train", "tr-a"]
    loc = GRNNLocalizer(GRNNConfig(**dict(SMALL, epochs=3, lr=3e-3, validation=0.5)))
    report = loc.fit(ds, sets)
    (held,) = loc.train_info["validation_environments"]
    hits = n = 0
    for seq in ds.sequences(sets):
        if seq.env_id != held:
            continue
        graph = ds.environments[held].graph
        loc.prepare(graph)
        for pred, rec in zip(loc.localize(seq), seq.records, strict=True):
            if rec.gt_macro >= 0:
                hits += int(graph.macro_of[pred.ranking[0]] == rec.gt_macro)
                n += 1
    assert n > 0 and 0 < hits < n
    assert report.metrics["val_mna"] == pytest.approx(hits / n)


def test_patience_stops_early(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    cfg = GRNNConfig(**dict(SMALL, epochs=30, lr=0.0, validation=0.5, patience=2))
    report = GRNNLocalizer(cfg).fit(ds, ["train", "tr-a"])
    # lr 0: the validation MNA never improves after epoch 1, so training stops at epoch 3
    assert len(report.history) == 3


def test_l2_feature_norm_normalises_before_and_after_the_pca(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    loc = GRNNLocalizer(GRNNConfig(**dict(SMALL, epochs=1, feature_norm="l2")))
    loc.fit(ds, ["train"])
    g = ds.environments[ds.sequences(["test"])[0].env_id].graph
    x = loc.node_features(g)
    assert np.allclose(np.linalg.norm(x, axis=1), 1.0, atol=1e-5)
    raw = loc.provider.for_paths([g.view_path(i) for i in range(g.n_micro)])
    unit = raw / np.linalg.norm(raw, axis=1, keepdims=True)
    want = loc.pca.transform(unit)
    assert np.allclose(x, want / np.linalg.norm(want, axis=1, keepdims=True), atol=1e-5)
    plain = GRNNLocalizer(GRNNConfig(**dict(SMALL, epochs=1)))
    plain.fit(ds, ["train"])
    assert not np.allclose(np.linalg.norm(plain.node_features(g), axis=1), 1.0, atol=1e-3)
    with pytest.raises(ValueError, match="feature_norm"):
        GRNNConfig(feature_norm="l1")


def test_a_state_saved_before_a_config_field_existed_still_resumes(tiny_dataset, tmp_path):
    ds = load_dataset(tiny_dataset)
    part = GRNNLocalizer(GRNNConfig(**dict(SMALL, epochs=1)))
    part.work_dir = tmp_path / "w"
    part.fit(ds, ["train"])
    doc = _edit_state(
        tmp_path / "w" / "grnn-train.safetensors", lambda d: d["key"]["config"].pop("tc_views")
    )
    again = GRNNLocalizer(GRNNConfig(**dict(SMALL, epochs=2)))
    again.work_dir = tmp_path / "w"
    report = again.fit(ds, ["train"])
    assert report.history[0]["seconds"] == doc["history"][0]["seconds"]  # epoch 1 was resumed
    # the checkpoint keeps the whole history, resumed epochs included, and their total time
    info = again.train_info
    assert [h["epoch"] for h in info["history"]] == [1, 2] and info["epochs_run"] == 2
    assert info["epoch_seconds_total"] == pytest.approx(sum(h["seconds"] for h in report.history))
    other = GRNNLocalizer(GRNNConfig(**dict(SMALL, epochs=2, tc_views="place")))
    other.work_dir = tmp_path / "w"
    assert other.fit(ds, ["train"]).history[0]["seconds"] != doc["history"][0]["seconds"]


def _edit_state(path, edit) -> dict:
    """Rewrite a resumable state's record (kept in the safetensors header) through ``edit``."""
    from safetensors import safe_open
    from safetensors.numpy import load_file, save_file

    with safe_open(str(path), framework="np") as fh:
        doc = json.loads(fh.metadata()["topocli_train_state"])
    edit(doc)
    save_file(load_file(str(path)), str(path), metadata={"topocli_train_state": json.dumps(doc)})
    return doc


def test_killed_just_after_an_epochs_state_lands_resumes_to_the_same_weights(
    tiny_dataset, tmp_path, monkeypatch
):
    """The state is one file: the instant after any epoch's rename is a consistent place to
    stop. (It was weights and record in two files renamed one after the other; a kill between
    them made the resumed run train that epoch twice, 1e-4 off an uninterrupted run.)"""
    ds = load_dataset(tiny_dataset)
    cfg = dict(SMALL, epochs=5, dropout=0.0)
    ref = GRNNLocalizer(GRNNConfig(**cfg))
    ref.fit(ds, ["train"])
    want = {k: v.clone() for k, v in ref.model.state_dict().items()}

    kill_after_writes(monkeypatch, 3)
    part = GRNNLocalizer(GRNNConfig(**cfg))
    part.work_dir = tmp_path / "w"
    with pytest.raises(Killed):
        part.fit(ds, ["train"])
    monkeypatch.undo()
    assert sorted(p.name for p in (tmp_path / "w").iterdir()) == ["grnn-train.safetensors"]
    again = GRNNLocalizer(GRNNConfig(**cfg))
    again.work_dir = tmp_path / "w"
    report = again.fit(ds, ["train"])
    assert [h["epoch"] for h in again.train_info["history"]] == [1, 2, 3, 4, 5]
    assert len(report.history) == 5
    got = again.model.state_dict()
    for k, v in want.items():
        assert torch.equal(got[k], v), k


def test_a_state_without_its_record_is_ignored_not_trusted(tiny_dataset, tmp_path):
    from safetensors.numpy import load_file, save_file

    ds = load_dataset(tiny_dataset)
    part = GRNNLocalizer(GRNNConfig(**dict(SMALL, epochs=1)))
    part.work_dir = tmp_path / "w"
    first = part.fit(ds, ["train"]).history[0]["seconds"]
    state = tmp_path / "w" / "grnn-train.safetensors"
    save_file(load_file(str(state)), str(state))  # weights without the record (a foreign file)
    again = GRNNLocalizer(GRNNConfig(**dict(SMALL, epochs=2)))
    again.work_dir = tmp_path / "w"
    hist = again.fit(ds, ["train"]).history
    assert [h["epoch"] for h in hist] == [1, 2] and hist[0]["seconds"] != first  # from the start
    state.write_bytes(b"not a safetensors file")
    fresh = GRNNLocalizer(GRNNConfig(**dict(SMALL, epochs=1)))
    fresh.work_dir = tmp_path / "w"
    assert len(fresh.fit(ds, ["train"]).history) == 1


def test_the_validation_mna_of_one_labelled_frame_is_that_frame_s_hit(monkeypatch):
    """Frames without ground truth do not count: one labelled frame scores 1 or 0."""
    loc = GRNNLocalizer(GRNNConfig(**SMALL))
    graph = SimpleNamespace(macro_of=np.array([0, 0, 1]))

    class Prepared:
        def step(self, u, state):  # always micro node 2 (place 1)
            return torch.tensor([0.0, 0.0, 1.0]), state

    monkeypatch.setattr(loc, "_batch", lambda graphs, cache: None)
    monkeypatch.setattr(loc.model, "prepare", lambda nodes, batch: Prepared())
    for gt, want in ((1, 1.0), (0, 0.0)):
        rec = [SimpleNamespace(gt_macro=-1), SimpleNamespace(gt_macro=gt)]
        seqs = [SimpleNamespace(env_id="a", records=rec)]
        frames = [torch.zeros(2, 4)]
        assert loc._validate(seqs, frames, {"a": graph}, {"a": None}, None) == want, gt
