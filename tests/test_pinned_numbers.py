"""Every deterministic backend's numbers on the tiny world, pinned: a change in a method's
results is a visible, intended diff of ``tests/data/pinned_tiny.json``, never a silent one.

Refresh the file after an intended change with ``TOPOCLI_UPDATE_PINNED=1 pytest
tests/test_pinned_numbers.py`` and commit it with the change that moved the numbers. The
tolerance is one query frame either way (1 / frames of the set): the numbers are deterministic
for a seed, but another BLAS build may break a tie between two equal scores differently. The
learned rows train on one thread; on a CPU whose float kernels differ from CI's, their training
may take another path, and the file is refreshed there rather than the tolerance widened."""

import json
import os
from pathlib import Path

import pytest
from helpers import one_torch_thread

from topocli.data.native import load_dataset
from topocli.eval.compare import compare

PINNED = Path(__file__).with_name("data") / "pinned_tiny.json"
# the training-free rows, and the learned ones on a brief schedule (a change of any of their
# equations moves these numbers; the paper schedules are measured in docs/results.md)
SPECS = ["sad", "hog", "mlf", "netvlad:kmeans", "netvlad:kmeans-pca512", "patchnetvlad:5",
         "patchnetvlad:s", "grnn:nogc", "goln", "stgln", "s2g", "s2g+rrf", "csmg", "tcgat",
         "bovw", "transfer", "geocnn", "sad+seq"]  # fmt: skip
BRIEF = {"epochs": 10, "lr": 1e-3, "feature_dim": 32}
PARAMS = {
    "patchnetvlad": {"train": False, "min_map_side": 0},  # the re-ranker itself, on tiny maps
    "grnn": {**BRIEF, "gc_train": False},
    "goln": BRIEF,
    "stgln": BRIEF,
    "csmg": {"epochs": 2, "anchors_per_epoch": 24, "batch_size": 8, "image_size": 64},
    "tcgat": {"image_size": 32, "pca_dim": 16, "pca_samples": 200, "epochs": 2,
              "envs_per_epoch": 2, "queries_per_epoch": 24, "clusters": 8, "dim": 32,
              "batch_size": 6, "window": 3},
    "bovw": {"words": 32, "epochs": 3},
    "transfer": {"epochs": 3},
    "geocnn": {"epochs": 1, "augment": 0},
}  # fmt: skip
METRICS = ("mna", "oha", "r@5")  # R@1 by hops is OHA
SETS = ["test", "test-shift"]


def _numbers(doc: dict) -> dict:
    out = {}
    for row in doc["backends"]:
        assert row["status"] == "ok", (row["spec"], row.get("error"))
        out[row["spec"]] = {
            s: {"n_frames": v["n_frames"], "n_envs": v["n_envs"]}
            | {m: round(v["metrics"][m]["mean"], 6) for m in METRICS if m in v["metrics"]}
            for s, v in row["sets"].items()
        }
    return out


@pytest.fixture(scope="module")
def numbers(tiny_copy, tmp_path_factory):
    """One thread: a learned row's training then adds its floats in one order whatever the
    machine's core count (with two threads GRNN's R@5 on test-shift moved by four frames)."""
    with one_torch_thread():
        ds = load_dataset(tiny_copy(tmp_path_factory.mktemp("pinned")))
        return _numbers(compare(ds, SPECS, SETS, params=PARAMS, seed=0))


def test_every_deterministic_backend_gives_its_pinned_numbers(numbers):
    if os.environ.get("TOPOCLI_UPDATE_PINNED"):
        PINNED.parent.mkdir(exist_ok=True)
        PINNED.write_text(json.dumps(numbers, indent=1, sort_keys=True) + "\n")
        pytest.skip(f"wrote {PINNED}")
    pinned = json.loads(PINNED.read_text())
    assert sorted(numbers) == sorted(pinned), "rows added or removed: refresh the pinned file"
    moved = []
    for spec, sets in pinned.items():
        for s, want in sets.items():
            got = numbers[spec][s]
            assert got["n_frames"] == want["n_frames"], (spec, s)
            tol = 1.01 * want["n_envs"] / want["n_frames"]  # one frame of one environment
            for m in METRICS:
                if m in want and abs(got[m] - want[m]) > tol:
                    moved.append(f"{spec} {s} {m}: {want[m]:.3f} -> {got[m]:.3f}")
    assert not moved, "numbers moved (refresh the pinned file if intended):\n" + "\n".join(moved)


def test_the_pinned_numbers_tell_the_methods_apart():
    """The file itself is no constant: the rows differ from each other, and the learned and
    re-ranked rows are not all at chance."""
    pinned = json.loads(PINNED.read_text())
    r1 = {spec: sets["test"]["mna"] for spec, sets in pinned.items()}
    assert len(set(r1.values())) >= len(r1) // 2
    assert max(r1.values()) > 2 * min(r1.values())
