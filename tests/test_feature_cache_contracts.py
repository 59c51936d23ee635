"""The feature cache's bookkeeping with a stand-in extractor whose features name their image
(row k of image ``k.png`` is ``[k, 2k, -k]``, exact in float16), so every row the cache hands
back can be checked against the image it must come from: shards, duplicates, request order,
stale and damaged entries, the counters and progress calls, the shard numbering, the stored
dtype and the key."""

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from topocli.features import cache as cache_mod
from topocli.features.cache import FeatureCache, image_fingerprint, shard_size
from topocli.features.extract import FeatureSpec


@dataclass
class FakeExtractor:
    spec: FeatureSpec = FeatureSpec(layers=("block4",))
    weights_id: str = "w0"
    batch: int = 2

    def __post_init__(self):
        self.calls: list[list[str]] = []

    def extract(self, paths, on_batch=None, dtype="float32"):
        self.calls.append([Path(p).name for p in paths])
        out = np.array([[k, 2 * k, -k] for k in (int(Path(p).stem) for p in paths)], dtype)
        for s in range(0, len(paths), self.batch):
            if on_batch:
                on_batch(len(paths[s : s + self.batch]))
        return out.reshape(len(paths), 3)


def want(paths):
    return np.array([[k, 2 * k, -k] for k in (int(Path(p).stem) for p in paths)], np.float32)


@pytest.fixture
def images(tmp_path):
    root = tmp_path / "ds"
    (root / "img").mkdir(parents=True)
    paths = []
    for k in range(8):
        p = root / "img" / f"{k}.png"
        p.write_bytes(bytes([k]) * (k + 1))
        paths.append(p)
    return root, paths


def test_shard_size_reads_the_environment(monkeypatch):
    monkeypatch.delenv("TOPOCLI_CACHE_SHARD", raising=False)
    assert shard_size() == 2048
    for value, expect in [("5", 5), ("1", 1), ("0", 1), ("-3", 1), ("five", 2048), ("", 2048)]:
        monkeypatch.setenv("TOPOCLI_CACHE_SHARD", value)
        assert shard_size() == expect, value


def test_an_images_fingerprint_is_its_size_and_modification_time(images):
    _, paths = images
    st = paths[3].stat()
    assert image_fingerprint(paths[3]) == f"4:{st.st_mtime_ns}"


def test_rows_come_back_in_request_order_across_shards_runs_and_duplicates(images, monkeypatch):
    monkeypatch.setenv("TOPOCLI_CACHE_SHARD", "3")
    root, paths = images
    ex = FakeExtractor()
    cache = FeatureCache(root, ex)
    assert np.array_equal(cache.get(paths[:5]), want(paths[:5]))
    assert ex.calls == [["0.png", "1.png", "2.png"], ["3.png", "4.png"]]  # shards of three
    assert (cache.computed, cache.reused) == (5, 0)
    assert sorted(p.name for p in cache.dir.glob("part-*")) == [
        "part-00000.json",
        "part-00000.safetensors",
        "part-00001.json",
        "part-00001.safetensors",
    ]
    # a request mixing shards, runs, reversed and repeated rows, and two new images
    order = [7, 2, 2, 0, 6, 1, 4, 3, 0, 1, 2]
    got = cache.get([paths[k] for k in order])
    assert np.array_equal(got, want([paths[k] for k in order]))
    assert got.dtype == np.float32 and got.flags.c_contiguous
    assert ex.calls[-1] == ["7.png", "6.png"]  # each new image once, in order of first request
    assert (cache.computed, cache.reused) == (7, 9)
    fresh = FeatureCache(root, FakeExtractor())  # a reader that only reads
    reqs = (
        [0, 1, 2],
        [2, 1, 0],
        [0, 2],
        [0, 0, 2],
        [0, 2, 2],
        [1, 2, 3, 4],
        [4],
        [6, 7],
        [3, 4, 0, 1, 2],
    )
    for req in reqs:
        assert np.array_equal(fresh.get([paths[k] for k in req]), want([paths[k] for k in req]))
    assert fresh.computed == 0
    fresh.get(paths[:2])
    assert (fresh.computed, fresh.reused) == (0, sum(map(len, reqs)) + 2)  # counted over calls
    # one shard's rows at every other place of a request (shards 0: 0-2, 1: 3-4, 2: 6-7)
    order = [0, 3, 1, 4, 2, 6]
    assert np.array_equal(fresh.get([paths[k] for k in order]), want([paths[k] for k in order]))


def test_progress_counts_reused_images_first_then_each_computed_batch(images):
    root, paths = images
    FeatureCache(root, FakeExtractor()).get(paths[:3])
    calls = []
    cache = FeatureCache(root, FakeExtractor(batch=2))
    cache.get(paths, on_image=calls.append)
    assert calls == [3, 2, 2, 1]
    assert sum(calls) == len(paths)
    calls.clear()
    cache.get(paths[:4] + paths[:4], on_image=calls.append)
    assert calls == [8]


def test_a_changed_image_is_recomputed_and_its_newest_row_wins(images):
    root, paths = images
    FeatureCache(root, FakeExtractor()).get(paths[:4])
    st = paths[1].stat()
    os.utime(paths[1], ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    ex = FakeExtractor()
    again = FeatureCache(root, ex)
    again.get(paths[:4])
    assert ex.calls == [["1.png"]] and again.computed == 1 and again.reused == 3
    fresh = FeatureCache(root, FakeExtractor())
    assert fresh.index["img/1.png"] == (1, 0, image_fingerprint(paths[1]))
    assert fresh.index["img/0.png"][:2] == (0, 0) and fresh.index["img/3.png"][:2] == (0, 3)


def test_a_shard_without_its_array_or_with_a_damaged_one_is_not_trusted(images):
    root, paths = images
    c = FeatureCache(root, FakeExtractor())
    c.get(paths[:2])
    c.get(paths[2:4])
    (c.dir / "part-00000.safetensors").unlink()  # index without its array: skipped
    fresh = FeatureCache(root, FakeExtractor())
    assert sorted(fresh.index) == ["img/2.png", "img/3.png"]
    (c.dir / "part-00001.safetensors").write_bytes(b"not a safetensors file")
    ex = FakeExtractor()
    damaged = FeatureCache(root, ex)
    assert np.array_equal(damaged.get(paths[:4]), want(paths[:4]))
    assert ex.calls == [["0.png", "1.png", "2.png", "3.png"]] and damaged.computed == 4


def test_shards_are_stored_as_asked_and_keyed_by_spec_weights_and_dtype(images):
    from safetensors.numpy import load_file

    root, paths = images
    half = FeatureCache(root, FakeExtractor())
    half.get(paths[:2])
    full = FeatureCache(root, FakeExtractor(), dtype="float32")
    full.get(paths[:2])
    other = FeatureCache(root, FakeExtractor(weights_id="w1"))
    spec = FeatureCache(root, FakeExtractor(spec=FeatureSpec(layers=("block5",))))
    assert len({half.dir, full.dir, other.dir, spec.dir}) == 4
    assert half.dir.parent == root / ".topocli-cache" / "features"
    assert half.dir.name == f"efficientnet-lite0-{half.key}" and len(half.key) == 16
    assert load_file(str(half.dir / "part-00000.safetensors"))["features"].dtype == np.float16
    assert load_file(str(full.dir / "part-00000.safetensors"))["features"].dtype == np.float32
    doc = json.loads((half.dir / "spec.json").read_text())
    assert doc == {
        **FeatureSpec(layers=["block4"]).as_dict(),
        "weights_id": "w0",
        "dtype": "float16",
    }
    entries = json.loads((half.dir / "part-00000.json").read_text())
    assert entries == [
        ["img/0.png", image_fingerprint(paths[0])],
        ["img/1.png", image_fingerprint(paths[1])],
    ]
    assert not list(half.dir.glob("*.reserved"))


def test_spec_json_is_written_once(images):
    root, paths = images
    c = FeatureCache(root, FakeExtractor())
    c.get(paths[:1])
    (c.dir / "spec.json").write_text('{"kept": true}\n')
    c.get(paths[1:2])
    assert json.loads((c.dir / "spec.json").read_text()) == {"kept": True}


def test_a_new_shard_number_skips_every_shard_and_reservation_on_disk(images, monkeypatch):
    root, paths = images
    c = FeatureCache(root, FakeExtractor())
    c.dir.mkdir(parents=True)
    for name in ("part-00000.json", "part-00001.safetensors", "part-00003.reserved"):
        (c.dir / name).write_text("")
    assert c._reserve_shard() == 4
    assert (c.dir / "part-00004.reserved").is_file()
    # a reservation made between the look and the claim: the next number is taken
    real_open = os.open
    raced = []

    def racing_open(path, flags, mode=0o777):
        if str(path).endswith("part-00005.reserved") and not raced:
            raced.append(path)
            real_open(path, flags, mode)  # another writer claims 5 first
        return real_open(path, flags, mode)

    monkeypatch.setattr(cache_mod.os, "open", racing_open)
    assert c._reserve_shard() == 6
    # an index written between the look and the claim: its reservation is given back
    monkeypatch.setattr(cache_mod.os, "open", real_open)
    real_glob = Path.glob

    def stale_glob(self, pattern):
        hits = list(real_glob(self, pattern))
        if pattern == "part-*":
            (c.dir / "part-00007.json").write_text("[]")
            return [h for h in hits if "00007" not in h.name]
        return hits

    monkeypatch.setattr(Path, "glob", stale_glob)
    assert c._reserve_shard() == 8
    assert not (c.dir / "part-00007.reserved").exists()


def test_nothing_requested_gives_an_empty_array(images):
    root, _ = images
    c = FeatureCache(root, FakeExtractor())
    got = c.get([])
    assert got.shape == (0, 0) and got.dtype == np.float32
    assert c.dim([]) == 0
