"""Issue 16, item 1: no command deletes or overwrites what it did not create."""

import json

from conftest import tree_digest


def test_compare_refuses_to_replace_the_dataset_or_foreign_folders(cli, tiny_dataset, tmp_path):
    before = tree_digest(tiny_dataset)
    r = cli("compare", str(tiny_dataset), "--backends", "sad", "--out", str(tiny_dataset))
    assert r.code == 2 and "reads" in r.err and "Traceback" not in r.err
    r = cli(
        "compare", str(tiny_dataset), "--backends", "sad", "--out", str(tiny_dataset), "--overwrite"
    )
    assert r.code == 2 and tree_digest(tiny_dataset) == before
    inside = tiny_dataset / "envs"
    r = cli("compare", str(tiny_dataset), "--backends", "sad", "--out", str(inside), "--overwrite")
    assert r.code == 2 and tree_digest(tiny_dataset) == before
    mine = tmp_path / "notes"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    r = cli("compare", str(tiny_dataset), "--backends", "sad", "--sets", "test", "--out", str(mine))
    assert r.code == 2 and "already exists" in r.err
    assert (mine / "thesis.tex").read_text() == "precious"
    other = tmp_path / "otherdata"
    other.mkdir()
    (other / "dataset.json").write_text("{}")
    r = cli("compare", str(tiny_dataset), "--backends", "sad", "--out", str(other), "--overwrite")
    assert r.code == 2 and "holds a dataset.json" in r.err


def test_compare_replaces_its_own_earlier_output(cli, tiny_dataset, tmp_path):
    out = tmp_path / "res"
    for _ in range(2):
        r = cli(
            "compare", str(tiny_dataset), "--backends", "sad", "--sets", "test", "--out", str(out)
        )
        assert r.code == 0, r.err
    assert json.loads((out / "results.json").read_text())["schema"] == "topocli.results/1"


def test_train_checks_its_out_before_training(cli, tiny_dataset, tmp_path):
    mine = tmp_path / "keep"
    mine.mkdir()
    (mine / "a.txt").write_text("x")
    r = cli("train", "--backend", "netvlad:kmeans", str(tiny_dataset), "--out", str(mine))
    assert r.code == 2 and "already exists" in r.err and (mine / "a.txt").exists()
    r = cli(
        "train",
        "--backend",
        "netvlad:kmeans",
        str(tiny_dataset),
        "--out",
        str(tiny_dataset),
        "--overwrite",
    )
    assert r.code == 2 and (tiny_dataset / "dataset.json").exists()


def test_localize_does_not_overwrite_a_foreign_file(cli, tiny_dataset, tmp_path):
    f = tmp_path / "data.csv"
    f.write_text("a,b\n1,2\n")
    r = cli("localize", "--backend", "sad", str(tiny_dataset), "--set", "test", "--out", str(f))
    assert r.code == 2 and f.read_text() == "a,b\n1,2\n"
    p = tmp_path / "pred.csv"
    for _ in range(2):  # its own output it may replace
        r = cli("localize", "--backend", "sad", str(tiny_dataset), "--set", "test", "--out", str(p))
        assert r.code == 0, r.err


def test_outputs_follow_the_umask(tmp_path):
    import os
    import stat

    import numpy as np
    from safetensors.numpy import save_file

    from topocli.storage import atomic_directory, write_text_atomic, write_with_atomic

    old = os.umask(0o022)
    try:
        f = write_text_atomic(tmp_path / "a.txt", "x")
        with atomic_directory(tmp_path / "d") as d:
            (d / "b.txt").write_text("y")
        w = tmp_path / "w.safetensors"  # safetensors recreates the file with mode 0600
        write_with_atomic(w, lambda t: save_file({"a": np.zeros(2, np.float32)}, str(t)))
    finally:
        os.umask(old)
    assert stat.S_IMODE(f.stat().st_mode) == 0o644
    assert stat.S_IMODE(w.stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "d").stat().st_mode) == 0o755


def test_random_backbones_are_reproducible():
    import warnings

    import torch

    from topocli.features.backbones import create_backbone

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.manual_seed(123)
        a = create_backbone("resnet18")
        b = create_backbone("resnet18")
    assert a.weights_id == b.weights_id == "random-seed0"
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(va, vb), k


def test_checkpoints_record_version_spec_and_training_data(cli, tiny_dataset, tmp_path):
    from topocli import __version__
    from topocli.data.native import dataset_fingerprint

    out = tmp_path / "ck"
    r = cli("train", "--backend", "netvlad:kmeans", str(tiny_dataset), "--out", str(out))
    assert r.code == 0, r.err
    doc = json.loads((out / "config.json").read_text())
    assert doc["topocli_version"] == __version__ and doc["spec"] == "netvlad:kmeans"
    assert doc["train"]["dataset_fingerprint"] == dataset_fingerprint(tiny_dataset)
