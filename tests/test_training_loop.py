"""The one training loop (topocli.methods.training): epochs timed and recorded, the best
validation epoch kept, early stopping, the schedule's rate, and a resumable state in one file
that a killed run of every trainable backend resumes to the weights of an uninterrupted run."""

import numpy as np
import pytest
import torch
from helpers import SMALL_GRNN, Killed, kill_after_writes

from topocli.backends import create_backend
from topocli.data.native import load_dataset
from topocli.methods.training import TrainingLoop, state_key


def _toy(tmp_path=None, epochs=4, **kw):
    """A linear model fitted to y = 2x by full-batch SGD; ``rng`` draws one number per epoch."""
    torch.manual_seed(0)
    net = torch.nn.Linear(1, 1)
    opt = torch.optim.SGD(net.parameters(), lr=0.1, momentum=0.9)
    rng = np.random.default_rng(0)
    x = torch.linspace(-1, 1, 16)[:, None]
    draws: list[float] = []

    def epoch(e):
        draws.append(float(rng.random()))
        loss = ((net(x) - 2 * x) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        return {"loss": float(loss.detach()), "draw": draws[-1]}

    loop = TrainingLoop(
        "toy",
        net,
        opt,
        epochs=epochs,
        seed=0,
        key={"config": {"lr": 0.1}},
        state_path=None if tmp_path is None else tmp_path / "toy-train.safetensors",
        rng=rng,
        **kw,
    )
    return loop, epoch, net


def test_every_epoch_is_recorded_with_its_loss_rate_seconds_and_extras():
    lines = []
    loop, epoch, _ = _toy(say=lines.append)
    run = loop.run(epoch)
    assert [h["epoch"] for h in run.history] == [1, 2, 3, 4]
    assert [list(h) for h in run.history] == [["epoch", "loss", "seconds", "lr", "draw"]] * 4
    assert all(h["lr"] == 0.1 and h["seconds"] >= 0 for h in run.history)
    losses = [h["loss"] for h in run.history]
    assert losses[-1] < losses[0]
    assert run.final_epoch == 4 and run.best is None and run.metrics == {}
    assert lines[0].startswith("toy epoch 1/4: loss ") and ", draw 0.6" in lines[0]


def test_the_best_validation_epoch_is_kept_and_patience_stops_training():
    scores = iter([0.2, 0.5, 0.4, 0.3, 0.9])
    loop, epoch, net = _toy(epochs=5, patience=2)
    seen = []

    def validate():
        seen.append(net.weight.detach().clone())
        return next(scores)

    run = loop.run(epoch, validate)
    # epoch 2 is best; epochs 3 and 4 bring nothing better: stopped before epoch 5
    assert [h["epoch"] for h in run.history] == [1, 2, 3, 4]
    assert run.final_epoch == 2 and run.best == {"epoch": 2, "val_mna": 0.5}
    assert run.metrics == {"val_mna": 0.5}
    assert torch.equal(net.weight, seen[1])  # the weights are epoch 2's
    keep_last, epoch2, net2 = _toy(epochs=3, keep_best=False)
    scores = iter([0.9, 0.1, 0.2])
    assert keep_last.run(epoch2, lambda: next(scores)).final_epoch == 3


def test_the_schedule_decays_the_rate_and_each_epoch_records_the_rate_it_used():
    loop, epoch, _ = _toy()
    loop.sched = torch.optim.lr_scheduler.StepLR(loop.opt, step_size=1, gamma=0.5)
    run = loop.run(epoch)
    assert [h["lr"] for h in run.history] == pytest.approx([0.1, 0.05, 0.025, 0.0125])


def test_a_killed_run_resumes_to_the_uninterrupted_weights_rate_and_draws(tmp_path, monkeypatch):
    ref, epoch, net = _toy(epochs=5)
    ref.sched = torch.optim.lr_scheduler.StepLR(ref.opt, step_size=2, gamma=0.5)
    want = ref.run(epoch)
    want_w = net.weight.detach().clone()

    part, epoch, _ = _toy(tmp_path, epochs=5)
    part.sched = torch.optim.lr_scheduler.StepLR(part.opt, step_size=2, gamma=0.5)
    kill_after_writes(monkeypatch, 3)
    with pytest.raises(Killed):
        part.run(epoch)
    monkeypatch.undo()
    again, epoch, net = _toy(tmp_path, epochs=5)
    again.sched = torch.optim.lr_scheduler.StepLR(again.opt, step_size=2, gamma=0.5)
    got = again.run(epoch)
    assert torch.equal(net.weight, want_w)  # momentum buffers restored too
    strip = [{k: v for k, v in h.items() if k != "seconds"} for h in got.history]
    assert strip == [{k: v for k, v in h.items() if k != "seconds"} for h in want.history]
    assert [h["seconds"] for h in got.history[:3]] == [h["seconds"] for h in part.history]


def test_a_state_of_another_key_or_seed_or_a_foreign_file_is_not_resumed(tmp_path):
    loop, epoch, _ = _toy(tmp_path, epochs=2)
    loop.run(epoch)
    other, epoch, _ = _toy(tmp_path, epochs=3)
    other.key = {"config": {"lr": 0.2}}
    assert other.resume() == 0
    seeded, epoch, _ = _toy(tmp_path, epochs=3)
    seeded.seed = 1
    assert seeded.resume() == 0
    same, epoch, _ = _toy(tmp_path, epochs=3)
    assert same.resume() == 2  # a longer run extends a shorter one
    (tmp_path / "toy-train.safetensors").write_bytes(b"not a safetensors file")
    fresh, epoch, _ = _toy(tmp_path, epochs=1)
    assert fresh.resume() == 0 and len(fresh.run(epoch).history) == 1


def test_state_key_leaves_out_the_epoch_count_and_fills_new_fields_with_defaults(tmp_path):
    from dataclasses import dataclass

    @dataclass
    class Cfg:
        epochs: int = 3
        lr: float = 0.1
        added: str = "x"

    key, defaults = state_key(Cfg(epochs=9), {"n": 1})
    assert key == {"config": {"epochs": None, "lr": 0.1, "added": "x"}, "data": {"n": 1}}
    assert defaults == {"epochs": None, "lr": 0.1, "added": "x"}
    loop, epoch, _ = _toy(tmp_path, epochs=1)
    loop.key = {"config": {"epochs": None, "lr": 0.1}, "data": {"n": 1}}
    loop.run(epoch)
    newer, _, _ = _toy(tmp_path, epochs=2, defaults=defaults)
    newer.key = key  # a field added since the state was saved: its default matches
    assert newer.resume() == 1
    newer.key = {**key, "config": {**key["config"], "added": "y"}}
    assert newer.resume() == 0


# -- every trainable backend resumes through it ---------------------------------------------
TRAINED = {
    "grnn": {**SMALL_GRNN, "epochs": 3, "dropout": 0.3},  # dropout: torch's generator restored
    "netvlad": {
        "image_size": 64,
        "stage": "block10",
        "clusters": 8,
        "epochs": 3,
        "queries_per_epoch": 60,
        "negatives": 4,
        "pca_dim": 0,
    },
    "csmg": {"epochs": 3, "anchors_per_epoch": 16, "batch_size": 8, "image_size": 64},
    "tcgat": {
        "image_size": 32,
        "pca_dim": 16,
        "pca_samples": 200,
        "epochs": 3,
        "envs_per_epoch": 2,
        "queries_per_epoch": 16,
        "clusters": 8,
        "dim": 32,
        "batch_size": 6,
        "window": 3,
    },
}


@pytest.mark.parametrize("name", sorted(TRAINED))
def test_each_trainable_backend_killed_after_an_epoch_resumes_to_the_same_weights(
    name, tiny_dataset, tmp_path, monkeypatch
):
    ds = load_dataset(tiny_dataset)
    params = {name: TRAINED[name]}
    ref = create_backend(name, params=params, seed=0)
    ref.fit(ds, ["train"])
    want = ref.state_dict()

    part = create_backend(name, params=params, seed=0)
    part.work_dir = tmp_path / "w"
    calls = kill_after_writes(monkeypatch, 2)
    with pytest.raises(Killed):
        part.fit(ds, ["train"])
    monkeypatch.undo()
    assert calls == [f"{name}-train.safetensors"] * 2  # killed after epoch 2 of 3 landed
    again = create_backend(name, params=params, seed=0)
    again.work_dir = tmp_path / "w"
    lines = []
    report = again.fit(ds, ["train"], lines.append)
    assert [h["epoch"] for h in report.history] == [1, 2, 3]
    assert sum(line.startswith(f"{name} epoch ") for line in lines) == 1  # only epoch 3 ran
    got = again.state_dict()
    assert sorted(got) == sorted(want)
    for k, v in want.items():
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(v), err_msg=k)
