"""The model collection: ``topocli models add|list|verify`` and ``--checkpoint X=models:NAME``,
with every model's card checked against the installed backend."""

import json

import numpy as np
import pytest
from safetensors.numpy import load_file

NETVLAD = ["--param", "netvlad.image_size=64", "--param", "netvlad.clusters=8",
           "--param", "netvlad.epochs=1", "--param", "netvlad.queries_per_epoch=24",
           "--param", "netvlad.negatives=4"]  # fmt: skip


@pytest.fixture
def collection(cli, tiny_dataset, tmp_path, monkeypatch):
    """A collection in tmp_path with one trained netvlad, ``tiny-netvlad``."""
    root = tmp_path / "models"
    monkeypatch.setenv("TOPOCLI_MODELS", str(root))
    r = cli("train", "--backend", "netvlad", tiny_dataset, "--out", tmp_path / "ck", *NETVLAD)
    assert r.code == 0, r
    r = cli("models", "add", "tiny-netvlad", "--checkpoint", tmp_path / "ck",
            "--data-preset", "tiny")  # fmt: skip
    assert r.code == 0, r
    return root


def _metrics(path):
    doc = json.loads((path / "results.json").read_text())
    return {b["spec"]: {s: v["metrics"] for s, v in b["sets"].items()} for b in doc["backends"]}


def test_a_model_is_stored_in_half_precision_and_runs_by_name(
    cli, collection, tiny_dataset, tmp_path
):
    half = load_file(str(collection / "tiny-netvlad" / "weights.safetensors"))
    full = load_file(str(tmp_path / "ck" / "weights.safetensors"))
    assert all(half[k].dtype == np.float16 for k in half if full[k].dtype == np.float32)
    size = (collection / "tiny-netvlad" / "weights.safetensors").stat().st_size
    assert size < 0.6 * (tmp_path / "ck" / "weights.safetensors").stat().st_size
    card = json.loads((collection / "tiny-netvlad" / "card.json").read_text())
    assert card["backend"] == "netvlad" and card["epochs_run"] == 1
    assert card["data"]["preset"] == "tiny" and card["weights"]["dtype"] == "float16"
    assert len(card["weights"]["sha256"]) == 64 and card["weights"]["bytes"] == size
    # the model runs by name; its numbers are the full-precision checkpoint's within fp16
    for name, ref in (("named", "models:tiny-netvlad"), ("full", tmp_path / "ck")):
        r = cli("compare", tiny_dataset, "--backends", "netvlad", "--checkpoint",
                f"netvlad={ref}", "--out", tmp_path / name)  # fmt: skip
        assert r.code == 0, r
    named, full_m = _metrics(tmp_path / "named"), _metrics(tmp_path / "full")
    for s, ms in named["netvlad"].items():
        for m, v in ms.items():
            assert v["mean"] == pytest.approx(full_m["netvlad"][s][m]["mean"], abs=0.05), (s, m)
    # the card records the row that the stored model produces
    r = cli("models", "add", "tiny-netvlad", "--checkpoint", tmp_path / "ck", "--results",
            tmp_path / "named" / "results.json", "--overwrite")  # fmt: skip
    assert r.code == 0, r
    card = json.loads((collection / "tiny-netvlad" / "card.json").read_text())
    assert card["results"]["test"]["mna"] == named["netvlad"]["test"]["mna"]["mean"]
    r = cli("models", "list", "--format", "json")
    assert [c["name"] for c in json.loads(r.out)] == ["tiny-netvlad"]
    r = cli("models")
    assert r.code == 0 and "models:tiny-netvlad" in r.out


def test_verify_checks_every_model_and_a_tampered_one_is_refused(
    cli, collection, tiny_dataset, tmp_path
):
    r = cli("models", "verify")
    assert r.code == 0 and "ok      models:tiny-netvlad" in r.out and "1 of 1 models" in r.out
    w = collection / "tiny-netvlad" / "weights.safetensors"
    data = bytearray(w.read_bytes())
    data[-1] ^= 1
    w.write_bytes(bytes(data))
    r = cli("models", "verify")
    assert r.code == 1 and "FAILED  models:tiny-netvlad" in r.out and "sha256" in r.out
    r = cli("localize", "--backend", "netvlad", tiny_dataset, "--checkpoint",
            "models:tiny-netvlad", "--out", tmp_path / "l")  # fmt: skip
    assert r.code != 0 and "its sha256 is not the one its model card records" in r.err
    assert "Traceback" not in r.err


def test_a_card_the_installed_backend_does_not_match_is_one_line(
    cli, collection, tiny_dataset, tmp_path
):
    card_path = collection / "tiny-netvlad" / "card.json"
    card = json.loads(card_path.read_text())
    card["config"]["retired_field"] = 3
    card_path.write_text(json.dumps(card))
    r = cli("compare", tiny_dataset, "--backends", "netvlad", "--checkpoint",
            "netvlad=models:tiny-netvlad", "--out", tmp_path / "c")  # fmt: skip
    assert r.code == 2 and "Traceback" not in r.err and not (tmp_path / "c").exists()
    assert "'retired_field', which the installed netvlad lacks" in r.err
    card["config"].pop("retired_field")
    card["backend"] = "grnn"
    card_path.write_text(json.dumps(card))
    r = cli("localize", "--backend", "netvlad", tiny_dataset, "--checkpoint",
            "models:tiny-netvlad", "--out", tmp_path / "l")  # fmt: skip
    assert r.code != 0 and "a 'grnn' model, not 'netvlad'" in r.err


def test_an_unknown_model_names_the_ones_there_are(cli, collection, tiny_dataset, tmp_path):
    r = cli("localize", "--backend", "netvlad", tiny_dataset, "--checkpoint", "models:nope",
            "--out", tmp_path / "l")  # fmt: skip
    assert r.code != 0 and "models:nope: no such model in the collection" in r.err
    assert "(it has: tiny-netvlad)" in r.err and "Traceback" not in r.err
    r = cli("models", "add", "Bad Name", "--checkpoint", collection)
    assert r.code == 2 and "a model name is lower-case letters" in r.err


def test_large_tensors_are_stored_as_int8_blocks_and_read_back_within_half_a_step(tmp_path):
    """A float tensor of at least 65,536 entries (an input PCA, a layer's weights, a
    convolution's kernels) is stored as int8 of its own shape with a float16 scale per 128
    entries of a row (a kernel's row: its output channel); loading gives it back within half a
    quantisation step of each entry, everything smaller as float16, and the card lists it."""
    from safetensors.numpy import save_file

    from topocli.api.collection import Q_BLOCK, Q_MIN_ENTRIES, add_model, dequantize

    assert Q_MIN_ENTRIES == 65_536
    rng = np.random.default_rng(0)
    big = rng.normal(0.0, 0.006, (512, 2100)).astype(np.float32)  # ragged rows
    big[3, 7] = 0.08  # one outlier: only its own block's scale grows
    conv = rng.normal(0.0, 0.02, (256, 112, 3, 3)).astype(np.float32)  # rows of 1,008
    edge = rng.normal(size=(256, 256)).astype(np.float32)  # exactly 65,536: int8
    below = rng.normal(size=(65_535,)).astype(np.float32).reshape(5, 13_107)  # float16
    vec = rng.normal(size=(70_000,)).astype(np.float32)  # a vector stays float16
    ck = tmp_path / "ck"
    ck.mkdir()
    tensors = {"pca.components": big, "net.conv": conv, "net.edge": edge, "net.w": below}
    save_file({**tensors, "net.b": vec}, str(ck / "weights.safetensors"))
    (ck / "config.json").write_text(json.dumps({"backend": "netvlad", "config": {}}))
    d = add_model("m", ck, root=tmp_path / "models")
    stored = load_file(str(d / "weights.safetensors"))
    assert stored["pca.components::int8"].dtype == np.int8 and "pca.components" not in stored
    assert stored["pca.components::scale"].shape == (512, -(-2100 // Q_BLOCK))
    assert stored["net.conv::int8"].shape == conv.shape
    assert stored["net.conv::scale"].shape == (256, -(-1008 // Q_BLOCK))
    assert stored["net.w"].dtype == np.float16 and stored["net.b"].dtype == np.float16
    back = dequantize(stored)
    step = np.repeat(stored["pca.components::scale"].astype(np.float32), Q_BLOCK, axis=1)[:, :2100]
    assert np.all(np.abs(back["pca.components"] - big) <= step / 2 + 1e-7)
    assert np.abs(back["pca.components"][3, 7] - 0.08) < 1e-3
    assert np.abs(back["pca.components"][4] - big[4]).max() < 0.001  # other rows: fine scales
    cstep = np.repeat(stored["net.conv::scale"].astype(np.float32), Q_BLOCK, axis=1)[:, :1008]
    crow = np.abs(back["net.conv"] - conv).reshape(256, 1008)
    assert back["net.conv"].shape == conv.shape and np.all(crow <= cstep / 2 + 1e-7)
    assert back["net.edge"].shape == (256, 256)
    card = json.loads((d / "card.json").read_text())
    assert card["weights"]["int8"] == ["net.conv", "net.edge", "pca.components"]
    assert (d / "weights.safetensors").stat().st_size < 0.3 * (
        ck / "weights.safetensors"
    ).stat().st_size
