"""kill -9 at random points (issue 16, item 5): a re-run finishes, and its final outputs equal
an uninterrupted run's (byte-identical where the output holds no timings); nothing partial is
ever visible as complete."""

import json
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import tree_digest

TOPOCLI = str(Path(sys.executable).with_name("topocli"))
RNG = random.Random(16)  # the kill points are random, and the same on every run


def _run(*args) -> float:
    t0 = time.perf_counter()
    r = subprocess.run([TOPOCLI, *map(str, args)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    return time.perf_counter() - t0


def _killed(delay: float, *args) -> bool:
    """Start ``topocli ARGS``, SIGKILL it after ``delay`` s; False when it finished first."""
    p = subprocess.Popen(
        [TOPOCLI, *map(str, args)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        p.wait(timeout=delay)
        return False
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGKILL)
        p.wait()
        return True


def _kill_points(duration: float, n: int = 2) -> list[float]:
    return [RNG.uniform(0.15, 0.9) * duration for _ in range(n)]


def test_simulate_killed_then_rerun_is_byte_identical(tmp_path):
    ref = tmp_path / "ref"
    duration = _run("simulate", "--preset", "toy", "--out", ref)
    for k, delay in enumerate(_kill_points(duration)):
        out = tmp_path / f"run{k}"
        _killed(delay, "simulate", "--preset", "toy", "--out", out)
        # the dataset appears whole or not at all
        assert not out.exists() or tree_digest(out) == tree_digest(ref)
        if not out.exists():
            _run("simulate", "--preset", "toy", "--out", out)
        assert tree_digest(out) == tree_digest(ref)


@pytest.fixture(scope="module")
def toy_master(tmp_path_factory):
    out = tmp_path_factory.mktemp("toy") / "ds"
    _run("simulate", "--preset", "toy", "--out", out)
    return out


def _cached_features(ds: Path) -> tuple[np.ndarray, int]:
    from topocli.data.native import load_dataset
    from topocli.features.cache import FeatureCache
    from topocli.features.extract import FeatureExtractor, FeatureSpec

    d = load_dataset(ds)
    paths = [r.rgb for s in d.sequences() for r in s.records]
    for e in d.environments.values():
        paths += [e.graph.view_path(i) for i in range(e.graph.n_micro)]
    cache = FeatureCache(ds, FeatureExtractor(FeatureSpec(layers=("block15",))))
    return cache.get(paths), cache.computed


def test_features_extract_killed_then_rerun_reads_whole_features(toy_master, tmp_path):
    ref = tmp_path / "ref"
    shutil.copytree(toy_master, ref)
    duration = _run("features", "extract", ref, "--layers", "block15")
    want, computed = _cached_features(ref)
    assert computed == 0
    for k, delay in enumerate(_kill_points(duration)):
        ds = tmp_path / f"run{k}"
        shutil.copytree(toy_master, ds)
        _killed(delay, "features", "extract", ds, "--layers", "block15")
        _run("features", "extract", ds, "--layers", "block15")
        got, computed = _cached_features(ds)
        assert computed == 0  # the re-run completed the cache
        # recomputed in other batches: equal up to float16 storage
        assert np.allclose(got, want, rtol=2e-3, atol=2e-3)


def _weights(ck: Path) -> dict:
    from safetensors.numpy import load_file

    return load_file(str(ck / "weights.safetensors"))


def test_train_killed_then_rerun_resumes_to_the_same_weights(tiny_dataset_master, tmp_path):
    args = ["--backend", "grnn:nogc", tiny_dataset_master, "--param", "grnn.epochs=8"]
    args += ["--param", "grnn.dropout=0.0", "--param", "grnn.gc_train=false"]
    args += ["--param", "grnn.feature_dim=16"]
    ref = tmp_path / "ref"
    duration = _run("train", *args, "--out", ref)
    for k, delay in enumerate(_kill_points(duration)):
        out = tmp_path / f"run{k}"
        _killed(delay, "train", *args, "--out", out)
        assert not out.exists() or (out / "config.json").is_file()
        if not out.exists():
            _run("train", *args, "--out", out)
        a, b = _weights(ref), _weights(out)
        assert a.keys() == b.keys()
        for key in a:
            assert np.allclose(a[key], b[key], atol=1e-5), key
        hist = json.loads((out / "config.json").read_text())["metrics"]
        assert hist == json.loads((ref / "config.json").read_text())["metrics"]


def _metrics(results: Path) -> dict:
    doc = json.loads(results.read_text())
    return {e["spec"]: {s: v["metrics"] for s, v in e["sets"].items()} for e in doc["backends"]}


def test_compare_killed_then_rerun_gives_the_same_table(tiny_dataset_master, tmp_path):
    args = ["compare", tiny_dataset_master, "--backends", "sad,mlf:map"]
    ref = tmp_path / "ref"
    duration = _run(*args, "--out", ref)
    for k, delay in enumerate(_kill_points(duration)):
        out = tmp_path / f"run{k}"
        _killed(delay, *args, "--out", out)
        assert not out.exists() or (out / "results.json").is_file()
        if not out.exists():
            _run(*args, "--out", out)
        assert _metrics(out / "results.json") == _metrics(ref / "results.json")
        # every prediction identical; only the step timings differ
        for csv_ref in sorted((ref / "predictions").glob("*.csv")):
            assert _without_timing(out / "predictions" / csv_ref.name) == _without_timing(csv_ref)


def _without_timing(path: Path) -> list[list[str]]:
    import csv

    rows = list(csv.reader(path.open(newline="")))
    keep = [k for k, name in enumerate(rows[0]) if not name.endswith("_ms")]
    return [[r[k] for k in keep] for r in rows]
