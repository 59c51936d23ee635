"""``--precision fp32|bf16|fp16``: mixed precision of the backbone, the network and its training
for the backends that support it; fp32 is exactly the results without it."""

import json

import numpy as np
import pytest
import torch

from topocli.backends import create_backend
from topocli.data.native import load_dataset
from topocli.features.cache import FeatureCache
from topocli.features.extract import FeatureExtractor, FeatureSpec
from topocli.features.runtime import autocast, check_precision

NETVLAD = {"image_size": 64, "stage": "block10", "clusters": 8, "epochs": 1,
           "queries_per_epoch": 24, "negatives": 4}  # fmt: skip


def test_autocast_is_nothing_in_fp32_and_lower_precision_otherwise():
    a, b = torch.randn(8, 8), torch.randn(8, 8)
    with autocast("cpu", "fp32"):
        assert not torch.is_autocast_enabled("cpu") and (a @ b).dtype == torch.float32
    with autocast("cpu", "bf16"):
        assert (a @ b).dtype == torch.bfloat16
    with autocast("cpu", "fp16"):
        assert (a @ b).dtype == torch.float16
    assert check_precision("bf16") == "bf16"
    with pytest.raises(ValueError, match="precision must be one of fp32, bf16, fp16"):
        check_precision("int8")


def test_features_in_bf16_are_close_and_cached_apart(tmp_path):
    spec = FeatureSpec(image_size=64)
    imgs = np.random.default_rng(0).integers(0, 255, (4, 64, 64, 3), dtype=np.uint8)
    full = FeatureExtractor(spec).forward(imgs)
    half = FeatureExtractor(spec, precision="bf16").forward(imgs)
    assert half.dtype == np.float32 and not np.array_equal(full, half)
    rel = np.linalg.norm(full - half, axis=1) / np.linalg.norm(full, axis=1)
    assert rel.max() < 0.05  # bf16's 8-bit mantissa, through 16 blocks
    keys = {
        p: FeatureCache(tmp_path, FeatureExtractor(spec, precision=p)) for p in ("fp32", "bf16")
    }
    assert keys["fp32"].dir != keys["bf16"].dir
    assert "precision" not in keys["fp32"].key_doc  # fp32 keys are those of earlier releases
    assert keys["bf16"].key_doc["precision"] == "bf16"


def test_a_backend_trains_and_runs_in_bf16(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    seq = ds.sequences(["test"])[0]
    tops, losses = {}, {}
    for p in ("fp32", "bf16"):
        b = create_backend("netvlad", params={"netvlad": {**NETVLAD, "precision": p}})
        losses[p] = b.fit(ds, ["train"]).history[0]["loss"]
        b.prepare(ds.environments[seq.env_id].graph)
        tops[p] = np.array([pred.ranking[0] for pred in b.localize(seq)])
    assert losses["bf16"] == pytest.approx(losses["fp32"], rel=0.1)
    assert (tops["bf16"] == tops["fp32"]).mean() >= 0.75


def test_fp16_is_for_inference_only(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    b = create_backend("netvlad", params={"netvlad": {**NETVLAD, "precision": "fp16"}})
    with pytest.raises(Exception, match="training in fp16 needs loss scaling"):
        b.fit(ds, ["train"])


def test_precision_on_the_command_line(cli, tiny_dataset, tmp_path):
    docs = {}
    for name, extra in (("default", []), ("fp32", ["--precision", "fp32"]),
                        ("bf16", ["--precision", "bf16"])):  # fmt: skip
        out = tmp_path / name
        r = cli("compare", tiny_dataset, "--backends", "sad,netvlad:kmeans",
                "--param", "netvlad.image_size=64", "--out", out, *extra)  # fmt: skip
        assert r.code == 0, r
        docs[name] = json.loads((out / "results.json").read_text())["backends"]
    metrics = {n: [{s: v["metrics"] for s, v in b["sets"].items()} for b in d]
               for n, d in docs.items()}  # fmt: skip
    assert metrics["fp32"] == metrics["default"]
    assert metrics["bf16"][0] == metrics["fp32"][0]  # sad has no precision: fp32 as ever
    configs = {n: [b.get("config", {}).get("precision") for b in d] for n, d in docs.items()}
    assert configs["bf16"] == [None, "bf16"] and configs["fp32"] == [None, "fp32"]
    r = cli("compare", tiny_dataset, "--backends", "sad", "--precision", "bf16",
            "--out", tmp_path / "x")  # fmt: skip
    assert r.code == 2 and "--precision bf16: none of sad runs in another precision" in r.err
    r = cli("train", "--backend", "netvlad", tiny_dataset, "--precision", "fp16",
            "--out", tmp_path / "t")  # fmt: skip
    assert r.code != 0 and "training in fp16 needs loss scaling" in r.err
    assert "Traceback" not in r.err and not (tmp_path / "t").exists()


def test_a_checkpoint_runs_at_another_precision(tiny_dataset, tmp_path):
    from helpers import SMALL_GRNN

    ds = load_dataset(tiny_dataset)
    for name, params in (("netvlad", NETVLAD), ("grnn", dict(SMALL_GRNN, epochs=1))):
        b = create_backend(name, params={name: params})
        b.fit(ds, ["train"])
        b.save(tmp_path / name)
        back = create_backend(name, checkpoint=tmp_path / name,
                              params={name: {"precision": "bf16"}})  # fmt: skip
        assert back.config.precision == "bf16"
        assert back.provider.extractor.precision == "bf16", name  # the features too
