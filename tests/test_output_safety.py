"""No command deletes or overwrites what it did not create: output folders and manifests."""

import json

from helpers import tree_digest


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
    for extra in ([], ["--overwrite"]):  # a foreign file is never removed, --overwrite or not
        r = cli(
            "compare", tiny_dataset, "--backends", "sad", "--set", "test", "--out", mine, *extra
        )
        assert r.code == 2 and "holds thesis.tex, which topocli did not write" in r.err
        assert (mine / "thesis.tex").read_text() == "precious"
    other = tmp_path / "otherdata"
    other.mkdir()
    (other / "dataset.json").write_text("{}")
    r = cli("compare", str(tiny_dataset), "--backends", "sad", "--out", str(other), "--overwrite")
    assert r.code == 2 and "holds a dataset.json" in r.err


def test_compare_reruns_only_with_overwrite_and_keeps_files_added_later(
    cli, tiny_dataset, tmp_path
):
    out = tmp_path / "res"
    args = ("compare", tiny_dataset, "--backends", "sad", "--set", "test", "--out", out)
    assert cli(*args).code == 0
    manifest = json.loads((out / ".topocli-manifest.json").read_text())
    assert manifest["command"] == "compare"
    assert set(manifest["files"]) == {"results.json", "tables.md", "predictions/sad.csv"}
    r = cli(*args)  # an earlier output of the same command: refused without --overwrite
    assert r.code == 2 and "holds an earlier `topocli compare` output" in r.err
    assert "--overwrite" in r.err
    r = cli(*args, "--overwrite")
    assert r.code == 0, r.err
    assert json.loads((out / "results.json").read_text())["schema"] == "topocli.results/1"
    (out / "my-notes.md").write_text("mine")  # a file the user put beside the results
    r = cli(*args, "--overwrite")
    assert r.code == 2 and "holds my-notes.md" in r.err
    assert (out / "my-notes.md").read_text() == "mine" and (out / "results.json").is_file()


def test_a_file_added_during_the_run_is_not_deleted(tiny_dataset, tmp_path):
    """The folder is checked again just before the new one is renamed in."""
    import pytest

    from topocli.core.errors import InputError
    from topocli.core.storage import atomic_directory

    out = tmp_path / "o"
    with atomic_directory(out, command="compare") as tmp:
        (tmp / "a.txt").write_text("1")
    with (
        pytest.raises(InputError, match="holds late.txt"),
        atomic_directory(out, overwrite=True, command="compare") as tmp,
    ):
        (tmp / "a.txt").write_text("2")
        (out / "late.txt").write_text("user")
    assert (out / "late.txt").read_text() == "user" and (out / "a.txt").read_text() == "1"
    assert not list(tmp_path.glob(".o.*")), "temporary folder left behind"


def test_a_dataset_feature_cache_counts_as_topoclis_own(cli, tmp_path):
    ds = tmp_path / "ds"
    assert cli("simulate", "--preset", "tiny", "--out", ds).code == 0
    (ds / ".topocli-cache").mkdir()
    (ds / ".topocli-cache" / "part-00000.json").write_text("{}")
    assert cli("simulate", "--preset", "tiny", "--out", ds, "--overwrite").code == 0
    assert not (ds / ".topocli-cache").exists()


def test_train_checks_its_out_before_training(cli, tiny_dataset, tmp_path):
    mine = tmp_path / "keep"
    mine.mkdir()
    (mine / "a.txt").write_text("x")
    for extra in ([], ["--overwrite"]):
        r = cli("train", "--backend", "netvlad:kmeans", tiny_dataset, "--out", mine, *extra)
        assert r.code == 2 and "holds a.txt" in r.err and (mine / "a.txt").exists()
        assert "epoch" not in r.err  # refused before any training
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


def test_localize_writes_a_folder_and_overwrites_only_its_own(cli, tiny_dataset, tmp_path):
    out = tmp_path / "loc"
    args = ("localize", "--backend", "sad", tiny_dataset, "--set", "test", "--out", out)
    assert cli(*args).code == 0
    assert (out / "predictions.csv").is_file() and (out / "results.json").is_file()
    assert cli(*args).code == 2  # an earlier localize output: --overwrite to replace it
    r = cli(*args, "--overwrite")  # checked before the work, replaced after it
    assert r.code == 0, r.err
    assert "internal error" not in r.err
    f = tmp_path / "data.csv"
    f.write_text("a,b\n1,2\n")
    r = cli("localize", "--backend", "sad", tiny_dataset, "--set", "test", "--out", f)
    # the old form --out FILE.csv names the folder FILE now (with a deprecation line): the
    # user's data.csv is left alone
    assert r.code == 0 and f.read_text() == "a,b\n1,2\n" and "deprecated" in r.err
    assert (tmp_path / "data" / "predictions.csv").is_file()


def test_every_out_is_checked_before_work(cli, tiny_dataset, tmp_path):
    """Each command refuses a foreign --out folder before reading its inputs (here: inputs
    that do not exist, so any work would fail with another message)."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "x.txt").write_text("x")
    missing = tmp_path / "nope"
    for args in [
        ["simulate", "--preset", "tiny", "--out", mine],
        ["import", "loops", "--frames", missing, "--matrix", missing / "m.npy", "--out", mine],
        ["import", "posed", "--query", missing / "q.csv", "--out", mine],
        ["export", "posed", tiny_dataset, "--env", "test-000", "--out", mine],
        ["build-graph", "--trajectory", missing, "--out", mine],
        ["localize", "--backend", "sad", tiny_dataset, "--out", mine],
        ["active", "train", tiny_dataset, "--backend", "sad", "--set", "test", "--out", mine],
    ]:
        r = cli(*args, "--overwrite")
        assert r.code == 2 and "holds x.txt, which topocli did not write" in r.err, (args, r.err)
    assert sorted(p.name for p in mine.iterdir()) == ["x.txt"]


def test_outputs_follow_the_umask(tmp_path):
    import os
    import stat

    import numpy as np
    from safetensors.numpy import save_file

    from topocli.core.storage import atomic_directory, write_text_atomic, write_with_atomic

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
