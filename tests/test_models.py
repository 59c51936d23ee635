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


def test_large_matrices_are_stored_as_int8_blocks_and_read_back_within_half_a_step(tmp_path):
    """A matrix of over a million entries (a graph localizer's input PCA) is stored as int8
    with a float16 scale per 128 entries of a row; loading gives it back within half a
    quantisation step of each entry, everything else as float16, and the card lists it."""
    from safetensors.numpy import save_file

    from topocli.api.collection import Q_BLOCK, add_model, dequantize

    rng = np.random.default_rng(0)
    big = rng.normal(0.0, 0.006, (512, 2100)).astype(np.float32)  # 1.08 M entries, ragged rows
    big[3, 7] = 0.08  # one outlier: only its own block's scale grows
    small = rng.normal(size=(64, 112)).astype(np.float32)
    ck = tmp_path / "ck"
    ck.mkdir()
    save_file({"pca.components": big, "net.w": small}, str(ck / "weights.safetensors"))
    (ck / "config.json").write_text(json.dumps({"backend": "netvlad", "config": {}}))
    d = add_model("m", ck, root=tmp_path / "models")
    stored = load_file(str(d / "weights.safetensors"))
    assert stored["pca.components::int8"].dtype == np.int8 and "pca.components" not in stored
    assert stored["pca.components::scale"].shape == (512, -(-2100 // Q_BLOCK))
    assert stored["net.w"].dtype == np.float16
    back = dequantize(stored)
    step = np.repeat(stored["pca.components::scale"].astype(np.float32), Q_BLOCK, axis=1)[:, :2100]
    assert np.all(np.abs(back["pca.components"] - big) <= step / 2 + 1e-7)
    assert np.abs(back["pca.components"][3, 7] - 0.08) < 1e-3
    assert np.abs(back["pca.components"][4] - big[4]).max() < 0.001  # other rows: fine scales
    card = json.loads((d / "card.json").read_text())
    assert card["weights"]["int8"] == ["pca.components"]
    assert (d / "weights.safetensors").stat().st_size < 0.3 * (
        ck / "weights.safetensors"
    ).stat().st_size
