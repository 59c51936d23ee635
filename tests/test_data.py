"""Native dataset format: loading, lazy images, validation errors."""

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from helpers import tree_digest

from topocli.core.errors import DatasetError
from topocli.core.images import (
    read_depth,
    read_rgb,
    read_semantics,
    write_depth,
    write_rgb,
    write_semantics,
)
from topocli.data.native import load_dataset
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


@pytest.mark.parametrize("link", ["file", "folder", "dotdot"])
def test_a_frame_path_through_a_link_or_dotdot_out_of_the_root_is_refused(
    tiny_dataset, tmp_path, link
):
    """The frames' folders are resolved once per sequence: a linked file or folder that leads
    outside the root, or a ``..`` out of it, is refused as a plain path out of it is; the same
    link kept inside the root loads."""
    p = _frames_csv(tiny_dataset)
    rows = list(csv.DictReader(p.open()))
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "x.png").write_bytes((p.parent / rows[0]["rgb"]).read_bytes())
    first = rows[0]["rgb"]
    folder = (p.parent / first).parent
    if link == "file":
        (folder / "linked.png").symlink_to(outside / "x.png")
        rows[1]["rgb"] = str(Path(first).parent / "linked.png")
    elif link == "folder":
        (p.parent / "linked").symlink_to(outside)
        rows[1]["rgb"] = "linked/x.png"
    else:
        rows[1]["rgb"] = f"{Path(first).parent}/../../../../../../{outside.name}/x.png"
    with p.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with pytest.raises(DatasetError, match=f"{p}:3: path .* escapes the dataset root"):
        load_dataset(tiny_dataset)
    if link != "dotdot":  # a link that stays inside the root is followed
        inside = folder / "kept.png"
        inside.write_bytes((p.parent / first).read_bytes())
        target = folder / "linked.png" if link == "file" else p.parent / "linked"
        target.unlink()
        target.symlink_to(inside if link == "file" else folder)
        if link == "folder":
            rows[1]["rgb"] = "linked/kept.png"
            with p.open("w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(rows)
        rec = load_dataset(tiny_dataset).sequences(["test"])
        frames = {r.rgb for s in rec for r in s.records}
        assert inside.resolve() in frames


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
    # the dataset's own files: tests before this one may have left a feature cache in the
    # shared master (it failed when run after tests/test_executors.py)
    def data(root):
        return tree_digest(root, skip=(".topocli-cache",))

    generate_toy_dataset(tmp_path / "again", "tiny", seed=0)
    assert data(tmp_path / "again") == data(tiny_dataset_master)
    generate_toy_dataset(tmp_path / "other", "tiny", seed=1)
    assert data(tmp_path / "other") != data(tiny_dataset_master)


def _records(n: int, root: Path):
    """Records with every kind of gap: no pose, no depth, a match set on some, a file outside
    the common directory, one name with non-ASCII letters."""
    from topocli.data.model import FrameRecord

    out = []
    for k in range(n):
        rgb = root / "seq" / "images" / (f"{k:06d}.png" if k != 3 else "bärenzwinger.png")
        if k == 5:
            rgb = root / "elsewhere" / "x.png"
        out.append(
            FrameRecord(
                index=2 * k,
                t=0.1 * k,
                pose=None if k % 4 == 1 else (float(k), -1.5, 0.25, 0.01 * k),
                rgb=rgb,
                depth=None if k % 3 == 0 else root / "seq" / "depth" / f"{k:06d}.png",
                gt_micro=k if k % 5 else -1,
                gt_macro=k // 2 if k % 5 else -1,
                matches=(k, k + 1) if k % 6 == 2 else (() if k == 7 else None),
            )
        )
    return out


def test_frame_table_gives_back_every_record(tmp_path):
    from topocli.data.model import FrameTable, Sequence

    recs = _records(13, tmp_path)
    table = FrameTable(recs)
    assert len(table) == 13 and table == recs and list(table) == recs
    assert table[3].rgb.name == "bärenzwinger.png" and table[5].rgb == tmp_path / "elsewhere/x.png"
    assert table[-1] == recs[-1] and table[2:9:3] == recs[2:9:3]
    with pytest.raises(IndexError):
        table[13]
    a = Sequence("s", "e", "test", list(recs))  # a list is made a table
    assert isinstance(a.records, FrameTable) and a.records == recs
    for name, field in (
        ("gt_micro", "gt_micro"),
        ("gt_macro", "gt_macro"),
        ("frame_index", "index"),
        ("times", "t"),
    ):
        assert np.array_equal(getattr(a, name), [getattr(r, field) for r in recs]), name
    want = np.array([r.pose[:3] if r.pose else (np.nan,) * 3 for r in recs])
    assert np.array_equal(a.positions, want, equal_nan=True)
    assert a.matches == [r.matches for r in recs] and a.modalities == {"rgb"}
    a.records = [dataclasses.replace(r, pose=r.pose or (0.0,) * 4) for r in recs]
    assert isinstance(a.records, FrameTable) and a.modalities == {"rgb", "pose"}
    one = FrameTable([recs[0]] * 4)  # one file for every frame (the streaming benchmark's)
    assert one == [recs[0]] * 4


def test_frame_table_is_small(tmp_path):
    """The point of the table: a 20 000-frame index in ~0.1 KB a frame, not a list of records'
    ~0.85 KB (docs/scale.md)."""
    import tracemalloc

    from topocli.data.model import FrameRecord, FrameTable

    def recs():
        return [
            FrameRecord(
                index=k,
                t=0.05 * k,
                pose=(0.1 * k, 0.2 * k, 0.0, 0.5),
                rgb=tmp_path
                / "envs"
                / "grid-000"
                / "sequences"
                / "seq-003"
                / f"images/{k:06d}.png",
                gt_micro=k,
                gt_macro=k // 8,
            )
            for k in range(20_000)
        ]

    tracemalloc.start()
    listed = recs()
    as_list = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    for r in listed:
        str(r.rgb)  # pathlib caches a path's string on first use: on the records, not the table
    tracemalloc.start()  # the table of records that exist already: only its own columns count
    table = FrameTable(listed)
    as_table = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    assert as_table / 20_000 < 120, as_table / 20_000
    assert as_list > 5 * as_table and len(table) == 20_000
