"""Native dataset format: loading, lazy images, validation errors."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import tree_digest

from topocli.data.images import (
    read_depth,
    read_rgb,
    read_semantics,
    write_depth,
    write_rgb,
    write_semantics,
)
from topocli.data.native import load_dataset
from topocli.errors import DatasetError
from topocli.sim.toy_dataset import generate_toy_dataset


def test_load_tiny_dataset(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    assert list(ds.sets) == ["train", "tr-t", "tr-a", "test", "test-shift"]
    assert ds.modalities() == frozenset({"rgb", "depth", "semantics", "pose"})
    seq = ds.sets["test"][0]
    f = seq.frame(0)
    assert f.rgb.shape == (32, 32, 3) and f.rgb.dtype == np.uint8
    assert f.depth.dtype == np.float32 and f.semantics.dtype == np.int32
    assert f.gt_micro is not None and ds.env_of(seq).graph.macro_of[f.gt_micro] == f.gt_macro
    only_rgb = seq.frame(0, {"rgb"})
    assert only_rgb.depth is None and only_rgb.semantics is None


def test_image_round_trips(tmp_path):
    rgb = np.random.default_rng(1).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    write_rgb(tmp_path / "a.png", rgb)
    assert np.array_equal(read_rgb(tmp_path / "a.png"), rgb)
    depth = np.array([[0.0, 1.2345], [10.0, 65.0]], np.float32)
    write_depth(tmp_path / "d.png", depth)
    assert np.allclose(read_depth(tmp_path / "d.png"), np.round(depth * 1000) / 1000, atol=1e-6)
    sem = np.array([[0, 3], [11, 300]])
    write_semantics(tmp_path / "s.png", sem)
    assert read_semantics(tmp_path / "s.png").tolist() == sem.tolist()


def test_truncated_image_names_the_file(tmp_path):
    rgb = np.random.default_rng(1).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    write_rgb(tmp_path / "a.png", rgb)
    data = (tmp_path / "a.png").read_bytes()
    (tmp_path / "a.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match=r"a\.png: (unreadable or )?truncated image"):
        read_rgb(tmp_path / "a.png")


def _frames_csv(ds_root: Path) -> Path:
    return next(ds_root.glob("envs/test-*/sequences/*/frames.csv"))


def test_empty_sequence(tiny_dataset):
    p = _frames_csv(tiny_dataset)
    header = p.read_text().splitlines()[0]
    p.write_text(header + "\n")
    with pytest.raises(DatasetError, match="sequence is empty"):
        load_dataset(tiny_dataset)


def test_image_path_escaping_dataset_root(tiny_dataset):
    p = _frames_csv(tiny_dataset)
    rows = list(csv.DictReader(p.open()))
    rows[0]["rgb"] = "../../../../../outside.png"
    with p.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with pytest.raises(DatasetError, match="escapes the dataset root"):
        load_dataset(tiny_dataset)


def test_wrong_dataset_schema(tiny_dataset):
    doc = json.loads((tiny_dataset / "dataset.json").read_text())
    doc["schema"] = "other/1"
    (tiny_dataset / "dataset.json").write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match="unsupported schema 'other/1'"):
        load_dataset(tiny_dataset)


def test_missing_dataset_json(tmp_path):
    with pytest.raises(DatasetError, match="dataset.json not found"):
        load_dataset(tmp_path)


def test_unknown_set_lists_available(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    with pytest.raises(
        DatasetError, match=r"no evaluation set 'nope' \(has: train, tr-t, tr-a, test, test-shift\)"
    ):
        ds.sequences(["nope"])


def test_bad_number_in_frames_csv(tiny_dataset):
    p = _frames_csv(tiny_dataset)
    text = p.read_text().splitlines()
    cells = text[1].split(",")
    cells[1] = "soon"
    text[1] = ",".join(cells)
    p.write_text("\n".join(text) + "\n")
    with pytest.raises(DatasetError, match=r"frames.csv:2: column 't' is not a number: 'soon'"):
        load_dataset(tiny_dataset)


def test_same_seed_gives_byte_identical_dataset(tmp_path, tiny_dataset_master):
    generate_toy_dataset(tmp_path / "again", "tiny", seed=0)
    assert tree_digest(tmp_path / "again") == tree_digest(tiny_dataset_master)
    generate_toy_dataset(tmp_path / "other", "tiny", seed=1)
    assert tree_digest(tmp_path / "other") != tree_digest(tiny_dataset_master)
