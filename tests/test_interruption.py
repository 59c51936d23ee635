"""kill -9 in the middle of writing: a re-run finishes, and its final outputs equal an
uninterrupted run's (byte-identical where the output holds no timings); nothing partial is ever
visible as complete. Each kill waits until a half-written state exists (a staging folder with
files in it, a feature shard, a training state), lets the command go on for a random part of
what is left, and checks that the command was still running and the half-written state was
still there when the kill landed."""

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import tree_digest

TOPOCLI = str(Path(sys.executable).with_name("topocli"))
RNG = random.Random(16)  # the kill points are random, and the same on every run


def _run(*args, env=None) -> float:
    t0 = time.perf_counter()
    r = subprocess.run([TOPOCLI, *map(str, args)], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    return time.perf_counter() - t0


def _kill_mid_write(duration: float, partial, *args, window=None, reset=None, env=None) -> None:
    """Start ``topocli ARGS``; once ``partial()`` holds (a half-written state exists), wait a
    random part of the rest of an uninterrupted run's ``duration`` (or of ``window``, how long
    the half-written state lasted in such a run, where it lasts only part of it: a training
    state, removed once the model is written), then SIGKILL it. Fails unless the kill landed
    while the command was running and the state was half-written. With ``reset`` (removes
    what a missed try left), a kill that came too late is tried again, up to three times,
    each time waiting half as long."""
    fraction = RNG.uniform(0.0, 0.3)
    for attempt in range(3):
        if _kill_once(duration, partial, fraction, window, args, env):
            return
        assert reset is not None and attempt < 2, "the kill landed after the half-written state"
        reset()
        fraction /= 2


def _kill_once(duration: float, partial, fraction: float, window, args, env) -> bool:
    p = subprocess.Popen(
        [TOPOCLI, *map(str, args)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env
    )
    t0 = time.perf_counter()
    try:
        while not partial():
            assert p.poll() is None, "the command ended before it had written anything"
            assert time.perf_counter() - t0 < 10 * duration + 60, "no half-written state"
            time.sleep(0.005)
        left = max(duration - (time.perf_counter() - t0), 0.0) if window is None else window
        time.sleep(fraction * left)
        running = p.poll() is None and partial()
        p.send_signal(signal.SIGKILL)
        p.wait()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return running and partial()


def _lifetime(partial, *args) -> tuple[float, float]:
    """Run ``topocli ARGS`` uninterrupted: its wall time, and how long ``partial()`` held."""
    p = subprocess.Popen([TOPOCLI, *map(str, args)], stdout=subprocess.DEVNULL)
    t0 = time.perf_counter()
    seen = gone = None
    while p.poll() is None:
        now, held = time.perf_counter(), partial()
        if held and seen is None:
            seen = now
        if seen is not None and not held and gone is None:
            gone = now
        time.sleep(0.005)
    end = time.perf_counter()
    assert p.returncode == 0 and seen is not None, "the run never wrote its half-written state"
    return end - t0, (gone or end) - seen


def _staging(out: Path, inside: str = "**/*") -> bool:
    """The command's staging folder beside ``out`` holds a file matching ``inside``."""
    return any(f.is_file() for d in out.parent.glob(f".{out.name}.*.tmp") for f in d.glob(inside))


def test_simulate_killed_then_rerun_is_byte_identical(tmp_path):
    ref = tmp_path / "ref"
    duration = _run("simulate", "--preset", "toy", "--out", ref)
    for k in range(2):
        out = tmp_path / f"run{k}"
        _kill_mid_write(
            duration, lambda out=out: _staging(out), "simulate", "--preset", "toy", "--out", out
        )
        assert not out.exists()  # the dataset appears whole or not at all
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
    small = {**os.environ, "TOPOCLI_CACHE_SHARD": "200"}  # seven shards of the toy world
    duration = _run("features", "extract", ref, "--layers", "block15", env=small)
    want, computed = _cached_features(ref)
    assert computed == 0
    n = len(want)
    for k in range(2):
        ds = tmp_path / f"run{k}"
        shutil.copytree(toy_master, ds)
        shards = ds / ".topocli-cache" / "features"
        some_shard = lambda shards=shards: any(shards.glob("*/part-*.json"))  # noqa: E731
        _kill_mid_write(
            duration, some_shard, "features", "extract", ds, "--layers", "block15", env=small
        )
        # some shards are whole, the rest was never trusted: the re-run computes only those
        done = sum(len(json.loads(f.read_text())) for f in shards.glob("*/part-*.json"))
        assert 0 < done < n
        _run("features", "extract", ds, "--layers", "block15")
        got, computed = _cached_features(ds)
        assert computed == 0  # the re-run completed the cache
        # recomputed in other batches: equal up to float16 storage
        assert np.allclose(got, want, rtol=2e-3, atol=2e-3)


def _weights(ck: Path) -> dict:
    from safetensors.numpy import load_file

    return load_file(str(ck / "weights.safetensors"))


def test_train_killed_then_rerun_resumes_to_the_same_weights(tiny_dataset, tmp_path):
    args = ["--backend", "grnn:nogc", tiny_dataset, "--param", "grnn.epochs=16"]
    args += ["--param", "grnn.dropout=0.0", "--param", "grnn.gc_train=false"]
    args += ["--param", "grnn.feature_dim=16"]
    ref = tmp_path / "ref"
    _run("train", *args, "--out", ref)  # cold: extracts the features every later run reads
    # the kill window is timed on a warm run, as the interrupted ones are, and on the part of
    # it that holds a training state (a second of a six-second run: a kill timed on the whole
    # run landed after the state had gone)
    warm = tmp_path / ".warm.training" / "grnn-train.safetensors"
    duration, window = _lifetime(warm.is_file, "train", *args, "--out", tmp_path / "warm")
    for k in range(2):
        out = tmp_path / f"run{k}"
        state = tmp_path / f".run{k}.training" / "grnn-train.safetensors"

        def reset(out=out, state=state):
            for folder in (out, state.parent):
                shutil.rmtree(folder, ignore_errors=True)

        _kill_mid_write(
            duration, state.is_file, "train", *args, "--out", out, window=window, reset=reset
        )
        assert not out.exists()
        assert 1 <= _state_epoch(state) < 16  # the re-run resumes part-way
        _run("train", *args, "--out", out)
        a, b = _weights(ref), _weights(out)
        assert a.keys() == b.keys()
        for key in a:
            assert np.allclose(a[key], b[key], atol=1e-5), key
        hist = json.loads((out / "config.json").read_text())["metrics"]
        assert hist == json.loads((ref / "config.json").read_text())["metrics"]


def _state_epoch(path: Path) -> int:
    from safetensors import safe_open

    with safe_open(str(path), framework="np") as fh:
        return json.loads(fh.metadata()["topocli_train_state"])["epoch"]


def _metrics(results: Path) -> dict:
    doc = json.loads(results.read_text())
    return {e["spec"]: {s: v["metrics"] for s, v in e["sets"].items()} for e in doc["backends"]}


def test_compare_killed_then_rerun_gives_the_same_table(tiny_dataset, tmp_path):
    args = ["compare", tiny_dataset, "--backends", "sad,mlf:map"]
    ref = tmp_path / "ref"
    duration = _run(*args, "--out", ref)
    for k in range(2):
        out = tmp_path / f"run{k}"
        # killed once the first row's predictions are being written
        _kill_mid_write(
            duration, lambda out=out: _staging(out, "predictions/*.csv"), *args, "--out", out
        )
        assert not out.exists()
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
