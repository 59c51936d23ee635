"""`compare` says when a checkpoint's training data overlaps what it evaluates."""

import json
import logging

from topocli.sim.toy_dataset import generate_toy_dataset


def test_checkpoint_trained_on_an_evaluated_set_or_another_dataset_is_flagged(
    cli, tiny_dataset, tmp_path, caplog
):
    ck = tmp_path / "ck"
    r = cli("train", "--backend", "mlf", tiny_dataset, "--train-set", "train,tr-a", "--out", ck)
    assert r.code == 0, r.err
    with caplog.at_level(logging.WARNING, logger="topocli"):
        r = cli(
            "compare", tiny_dataset, "--backends", "mlf", "--set", "tr-a,test",
            "--checkpoint", f"mlf={ck}", "--out", tmp_path / "a",
        )  # fmt: skip
    assert r.code == 0, r.err
    entry = json.loads((tmp_path / "a" / "results.json").read_text())["backends"][0]
    assert len(entry["warnings"]) == 1 and "tr-a" in entry["warnings"][0]
    assert "measure training data" in caplog.text
    # evaluating only sets it did not train on: nothing to say
    r = cli(
        "compare", tiny_dataset, "--backends", "mlf", "--set", "test",
        "--checkpoint", f"mlf={ck}", "--out", tmp_path / "b",
    )  # fmt: skip
    entry = json.loads((tmp_path / "b" / "results.json").read_text())["backends"][0]
    assert "warnings" not in entry
    # another dataset: its tr-t is not the checkpoint's training scenes
    other = tmp_path / "other"
    generate_toy_dataset(other, "tiny", seed=1)
    r = cli(
        "compare", other, "--backends", "mlf", "--set", "tr-t",
        "--checkpoint", f"mlf={ck}", "--out", tmp_path / "c",
    )  # fmt: skip
    assert r.code == 0, r.err
    entry = json.loads((tmp_path / "c" / "results.json").read_text())["backends"][0]
    assert "another dataset" in entry["warnings"][0]
