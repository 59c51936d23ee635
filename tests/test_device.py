"""``--device``: resolved once against the machine (a device it lacks is one line, exit 2),
each backend built on the first device it runs on, and the CPU results unchanged."""

import json

import numpy as np
import pytest
import torch

from topocli.api import Localizer
from topocli.backends import backend_class, create_backend, installed_backends
from topocli.backends.factory import pick_device
from topocli.core.errors import BackendError, InputError
from topocli.features.runtime import resolve_device

pytestmark = pytest.mark.skipif(torch.cuda.is_available(), reason="checks a machine without CUDA")


def test_device_values_resolve_against_this_machine():
    assert resolve_device("auto") == "cpu" and resolve_device(None) == "cpu"
    assert resolve_device(" CPU ") == "cpu"
    for value, message in (
        ("cuda", "--device cuda: this machine has 0 CUDA devices"),
        ("cuda:1", "--device cuda:1: this machine has 0 CUDA devices"),
        ("gpu", "--device 'gpu': expected auto, cpu, cuda, cuda:N or mps"),
        ("cuda:x", "--device 'cuda:x': expected auto, cpu, cuda, cuda:N or mps"),
    ):
        with pytest.raises(InputError) as e:
            resolve_device(value)
        assert e.value.message == message
    if not torch.backends.mps.is_available():
        with pytest.raises(InputError, match="no MPS device"):
            resolve_device("mps")


class _CpuOnly(Localizer):
    name = "cpu-only"

    def prepare(self, graph):  # pragma: no cover - never run
        pass

    def step(self, frame):  # pragma: no cover - never run
        pass


class _Anywhere(_CpuOnly):
    name = "anywhere"
    devices = frozenset({"cpu", "cuda", "mps"})


def test_each_backend_takes_the_first_device_it_runs_on():
    assert pick_device(_Anywhere, "cuda:0|cpu") == "cuda:0"
    assert pick_device(_CpuOnly, "cuda:0|cpu") == "cpu"  # --device auto with a GPU
    assert pick_device(_CpuOnly, "cpu") == "cpu"
    with pytest.raises(BackendError) as e:
        pick_device(_CpuOnly, "cuda:1")
    assert e.value.message == "backend 'cpu-only' runs on cpu only, not cuda:1"
    # every backend runs on the CPU; numpy-only ones and MLF on any device
    runs_anywhere = {
        n for n in installed_backends() if backend_class(n).devices >= {"cpu", "cuda", "mps"}
    }
    assert all("cpu" in backend_class(n).devices for n in installed_backends())
    assert {"sad", "hog", "mlf"} <= runs_anywhere
    assert create_backend("sad", device="cuda:0|cpu").device == "cuda:0"  # numpy: no torch


@pytest.mark.parametrize("command", ["train", "localize", "compare", "bench"])
def test_a_device_the_machine_lacks_is_one_line_and_exit_2(command, cli, tiny_dataset, tmp_path):
    args = {
        "train": ["train", "--backend", "netvlad", tiny_dataset, "--out", tmp_path / "o"],
        "localize": ["localize", "--backend", "sad", tiny_dataset, "--out", tmp_path / "o"],
        "compare": ["compare", tiny_dataset, "--backends", "sad", "--out", tmp_path / "o"],
        "bench": ["bench", "--backend", "sad", "--out", tmp_path / "o"],
    }[command]
    r = cli(*args, "--device", "cuda:0")
    assert r.code == 2, r
    lines = [line for line in r.err.splitlines() if line.strip()]
    assert "--device cuda:0: this machine has 0 CUDA devices" in lines[0]
    assert "Traceback" not in r.err and not (tmp_path / "o").exists()


def test_every_torch_command_takes_a_device(cli):
    for args in (["train"], ["localize"], ["compare"], ["bench"], ["active", "train"],
                 ["active", "eval"]):  # fmt: skip
        r = cli(*args, "--help")
        assert r.code == 0 and "--device" in r.out and "auto" in r.out, args


def test_device_cpu_and_auto_give_todays_results(cli, tiny_dataset, tmp_path):
    docs = {}
    for name, extra in (
        ("default", []),
        ("cpu", ["--device", "cpu"]),
        ("auto", ["--device", "auto"]),
    ):
        out = tmp_path / name
        r = cli("compare", tiny_dataset, "--backends", "sad,mlf:map", "--out", out, *extra)
        assert r.code == 0, r
        doc = json.loads((out / "results.json").read_text())
        docs[name] = [
            (b["spec"], {s: v["metrics"] for s, v in b["sets"].items()}) for b in doc["backends"]
        ]
    assert docs["cpu"] == docs["default"] == docs["auto"]
    assert [spec for spec, _ in docs["cpu"]] == ["sad", "mlf:map"]


NETVLAD = {"image_size": 64, "stage": "block10", "clusters": 8, "epochs": 2,
           "queries_per_epoch": 40, "negatives": 4}  # fmt: skip
ON_DEVICE = {
    "grnn": None,
    "goln": {"epochs": 2, "feature_dim": 16},
    "stgln": {"epochs": 2, "feature_dim": 16},
    "netvlad": NETVLAD,
    "patchnetvlad": {**NETVLAD, "pca_dim": 16, "pca_samples": 400, "min_map_side": 0},
    "csmg": {"epochs": 2, "anchors_per_epoch": 16, "batch_size": 8, "image_size": 64},
    "tcgat": {
        "image_size": 32,
        "pca_dim": 16,
        "pca_samples": 200,
        "epochs": 2,
        "clusters": 8,
        "dim": 32,
        "envs_per_epoch": 2,
        "queries_per_epoch": 24,
        "window": 3,
    },
    "s2g": {"method": "gcn", "epochs": 2},
    "bovw": {"epochs": 2, "augment": 1},
    "transfer": {"epochs": 2, "augment": 1},
    "geocnn": {"epochs": 2, "augment": 1},
}


@pytest.mark.parametrize("name", sorted(ON_DEVICE))
def test_backends_on_the_device_make_every_tensor_on_the_device_of_their_inputs(name, tiny_dataset):
    """With torch's default device set to ``meta``, a tensor made without naming its device
    lands there and the first operation with the model's CPU tensors fails: training,
    preparing and stepping must name the device of everything they make (what runs them on a
    GPU). A dropped ``device=`` in ST-GLN's Chebyshev basis failed this."""
    from helpers import SMALL_GRNN

    from topocli.data.native import load_dataset

    ds = load_dataset(tiny_dataset)
    params = ON_DEVICE[name] or dict(SMALL_GRNN, epochs=2)
    b = create_backend(name, params={name: params})
    seq = ds.sequences(["test"])[0]
    torch.set_default_device("meta")
    try:
        if b.trainable:
            b.fit(ds, ["train"])
        b.prepare(ds.environments[seq.env_id].graph)
        preds = b.localize(seq)
    finally:
        torch.set_default_device("cpu")
    assert len(preds) == len(seq) and all(np.isfinite(p.scores).all() for p in preds)
    assert b.devices == {"cpu", "cuda", "mps"}


# torch warns of every tensor it cannot copy into a meta parameter: what this test means to do
@pytest.mark.filterwarnings("ignore:for .*copying from a non-meta parameter:UserWarning")
@pytest.mark.parametrize("name", ["netvlad", "grnn", "csmg", "tcgat"])
def test_a_checkpoint_trained_on_one_device_loads_on_another(name, tiny_dataset, tmp_path):
    """Trained on the CPU, loaded onto another device (``meta`` here: what a GPU would be):
    every parameter of the loaded network is on that device, the checkpoint's arrays moved
    there."""
    from helpers import SMALL_GRNN

    from topocli.data.native import load_dataset

    ds = load_dataset(tiny_dataset)
    params = ON_DEVICE.get(name) or dict(SMALL_GRNN, epochs=1)
    b = create_backend(name, params={name: params})
    b.fit(ds, ["train"])
    b.save(tmp_path / "ck")
    back = backend_class(name).load(tmp_path / "ck", device="meta")
    net = {"netvlad": "layer", "grnn": "model", "csmg": "net", "tcgat": "net"}[name]
    devices = {p.device.type for p in getattr(back, net).parameters()}
    assert back.device == "meta" and devices == {"meta"}


def test_the_extractor_stages_decoded_images_on_the_cpu_whatever_the_default_device():
    """Decoded images become a CPU tensor, then move to the extractor's device: with torch's
    default device elsewhere (``meta`` here) features still come back. An extraction on the
    calling thread (one decoding thread, as under mutation testing) failed this."""
    from topocli.features.extract import FeatureExtractor, FeatureSpec

    fx = FeatureExtractor(FeatureSpec(backbone="resnet18", layers=("layer3",), image_size=(64, 64)))
    batch = np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    want = fx.forward(batch)
    torch.set_default_device("meta")
    try:
        got = fx.forward(batch)
    finally:
        torch.set_default_device("cpu")
    np.testing.assert_array_equal(got, want)
