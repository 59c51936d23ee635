"""``topocli bench --train``: samples a second, epoch seconds and the share of the matmul peak
a training epoch reaches, its FLOPs counted by torch's FLOP counter on one extra epoch."""

import json
from contextlib import nullcontext

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from topocli.eval.bench import bench_training
from topocli.methods.training import TrainingLoop, around_each_epoch, minibatch_epoch


def test_only_the_wrapped_epoch_is_counted_and_its_flops_are_the_hand_count():
    """A linear layer 12 → 5 trained in batches of 8 of 20 samples (8, 8, 4): each batch's
    forward is 2·b·12·5 FLOPs, its backward as many (the weight's gradient; the input needs
    none, the bias's is a sum, no matmul) — 4·b·60 a batch, 4,800 an epoch."""
    torch.manual_seed(0)
    net = torch.nn.Linear(12, 5)
    opt = torch.optim.SGD(net.parameters(), lr=0.01)
    x, y = torch.randn(20, 12), torch.randn(20, 5)
    counters = {e: FlopCounterMode(display=False) for e in range(3)}
    seen = []

    def epoch(e):
        seen.append(e)
        rec = minibatch_epoch(
            torch.arange(20).numpy(), 8, lambda i: ((net(x[i]) - y[i]) ** 2).mean(), opt
        )
        assert rec["samples"] == 20
        return rec

    wrapped = []

    def wrap(e):
        wrapped.append(e)
        return counters[e] if e == 1 else nullcontext()

    loop = TrainingLoop("toy", net, opt, epochs=3, seed=0, key={})
    with around_each_epoch(wrap):
        history = loop.run(epoch).history
    assert seen == wrapped == [0, 1, 2] and [r["samples"] for r in history] == [20, 20, 20]
    assert counters[1].get_total_flops() == 4 * 20 * 12 * 5
    assert counters[0].get_total_flops() == counters[2].get_total_flops() == 0
    # outside the block the loop runs its epochs bare
    TrainingLoop("toy", net, opt, epochs=2, seed=0, key={}).run(epoch)
    assert wrapped == [0, 1, 2] and seen == [0, 1, 2, 0, 1]


def test_only_the_named_loop_is_wrapped():
    """A fit that runs a second, auxiliary loop (GRNN trains its GC module's NetVLAD after its
    own epochs) has only its own loop's epochs counted."""
    net = torch.nn.Linear(3, 1)
    opt = torch.optim.SGD(net.parameters(), lr=0.01)
    ran, wrapped = [], []

    def epoch(name):
        return lambda e: ran.append((name, e)) or {"loss": 0.0}

    def wrap(e):
        wrapped.append(e)
        return nullcontext()

    with around_each_epoch(wrap, "main"):
        TrainingLoop("main", net, opt, epochs=2, seed=0, key={}).run(epoch("main"))
        TrainingLoop("aux", net, opt, epochs=3, seed=0, key={}).run(epoch("aux"))
    assert wrapped == [0, 1] and len(ran) == 5
    with around_each_epoch(wrap):  # no name: every loop
        TrainingLoop("aux", net, opt, epochs=3, seed=0, key={}).run(epoch("aux"))
    assert len(wrapped) == 5


GRNN = {"epochs": 1, "feature_dim": 16, "gc_epochs": 3, "gc_pca_samples": 500}


def test_grnn_counts_its_own_epoch_not_its_gc_modules_training(tiny_dataset):
    """The counted epoch is GRNN's whatever its GC module does after it: the FLOPs a frame are
    the same whether the GC module trains a NetVLAD (three epochs, one of them the counted
    epoch's number) or only fits its clusters."""
    a = bench_training("grnn", tiny_dataset, epochs=1, params={"grnn": {**GRNN, "gc_train": True}})
    b = bench_training("grnn", tiny_dataset, epochs=1, params={"grnn": {**GRNN, "gc_train": False}})
    assert a["gflop_per_sample"] == pytest.approx(b["gflop_per_sample"], rel=1e-9)
    assert a["gflop_per_sample"] > 0


NETVLAD = {"image_size": 64, "stage": "block10", "clusters": 8, "queries_per_epoch": 40,
           "negatives": 4}  # fmt: skip


def test_training_throughput_of_a_backend(tiny_dataset):
    r = bench_training("netvlad", tiny_dataset, epochs=2, params={"netvlad": NETVLAD})
    assert [e["epoch"] for e in r["epochs"]] == [1, 2]
    # the tiny world's 24 training frames, each a query with negatives: 24 triplets an epoch
    assert [e["samples"] for e in r["epochs"]] == [24, 24]
    seconds = sum(e["seconds"] for e in r["epochs"])
    assert r["samples_per_s"] == pytest.approx(48 / seconds)
    assert r["epoch_s"] == pytest.approx(seconds / 2)
    # each triplet's NetVLAD layer (a 1 × 1 convolution to 8 clusters, the aggregation) runs
    # on 1 + positives + 4 negatives maps of 320 channels at 2 × 2: well under a GFLOP
    assert 1e-5 < r["gflop_per_sample"] < 1e-2
    assert r["train_gflops"] == pytest.approx(r["gflop_per_sample"] * r["samples_per_s"])
    # a ratio of two timings of one run: its definition, not a bound a loaded machine can break
    assert r["peak_fraction"] == pytest.approx(r["train_gflops"] / r["matmul_peak_gflops"])
    assert r["peak_fraction"] > 0 and r["matmul_peak_gflops"] > 1 and r["setup_s"] > 0
    assert r["data"] == str(tiny_dataset) and r["device"] == "cpu"


def test_bench_train_on_the_command_line(cli, tiny_dataset, tmp_path):
    params = [f"--param=netvlad.{k}={v}" for k, v in NETVLAD.items()]
    r = cli("bench", "--train", "--backend", "netvlad", "--data", tiny_dataset, *params,
            "--epochs", "1", "--format", "json", "--out", tmp_path / "b")  # fmt: skip
    assert r.code == 0, r
    doc = json.loads((tmp_path / "b" / "bench.json").read_text())
    assert doc["schema"] == "topocli.bench-train/1" and len(doc["epochs"]) == 1
    assert json.loads(r.out[r.out.index("{") :]) == doc
    r = cli("bench", "--train", "--backend", "sad", "--data", tiny_dataset)
    assert r.code == 2 and "--train: backend 'sad' is training-free" in r.err
    r = cli("bench", "--backend", "sad", "--data", tiny_dataset)
    assert r.code == 2 and "--data goes with --train" in r.err
    r = cli("bench", "--train", "--backend", "netvlad", "--data", tmp_path / "nowhere")
    assert r.code == 2 and "nowhere" in r.err and "Traceback" not in r.err
