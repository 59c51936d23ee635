"""Malformed inputs each give exit 2, one line naming the file and the problem, no traceback, and
no output: every file kind against every way it can disagree with itself or the files it names."""

import csv
import json
import shutil

import numpy as np
import pytest


def _json(path, edit):
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


def _graphs(ds):
    return sorted(ds.glob("envs/test-*/graph/graph.json"))


def _frames(ds):
    return sorted(ds.glob("envs/test-*/sequences/*/frames.csv"))[0]


def _test_seq(doc):
    return next(e for e in doc["environments"] if e["id"].startswith("test"))["sequences"][0]


def _share_sequence_path(doc):
    """A second sequence of the test environment pointing at the first one's folder."""
    env = next(e for e in doc["environments"] if e["id"].startswith("test"))
    env["sequences"].append({**env["sequences"][0], "id": "seq-copy"})


def _csv_edit(path, edit):
    rows = list(csv.reader(path.open(newline="")))
    edit(rows)
    with path.open("w", newline="") as fh:
        csv.writer(fh).writerows(rows)


def _csv_cell(path, column):
    rows = list(csv.reader(path.open(newline="")))
    return rows[1][rows[0].index(column)]


def _set_cell(column, value):
    def edit(rows):
        rows[1][rows[0].index(column)] = value

    return edit


def _assert_one_clear_line(r, name, names, needle, out) -> None:
    """Exit 2, exactly one ``error:`` line naming ``names`` and saying ``needle``, no
    traceback, and no output written."""
    assert r.code == 2, (name, r.code, r.err)
    lines = [line for line in r.err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in r.err, r.err
    assert str(names) in lines[0] and needle in lines[0], lines[0]
    assert not out.exists()


CASES = {
    # dataset.json
    "dataset-not-json": ("dataset.json", lambda ds: (ds / "dataset.json").write_text("{")),
    "dataset-schema": (
        "unsupported schema",
        lambda ds: _json(ds / "dataset.json", lambda d: d.update(schema="x/9")),
    ),
    "dataset-sets-string": (
        "sets must be a list",
        lambda ds: _json(ds / "dataset.json", lambda d: d.update(sets="test")),
    ),
    "dataset-sets-int": (
        "sets must be a list",
        lambda ds: _json(ds / "dataset.json", lambda d: d.update(sets=3)),
    ),
    "dataset-envs-empty": (
        "non-empty list",
        lambda ds: _json(ds / "dataset.json", lambda d: d.update(environments=[])),
    ),
    "dataset-env-id-int": (
        "string 'id'",
        lambda ds: _json(ds / "dataset.json", lambda d: d["environments"][0].update(id=3)),
    ),
    "dataset-graph-path-int": (
        "path must be a non-empty string",
        lambda ds: _json(ds / "dataset.json", lambda d: d["environments"][0].update(graph=5)),
    ),
    "dataset-graph-path-abs": (
        "absolute",
        lambda ds: _json(ds / "dataset.json", lambda d: d["environments"][0].update(graph="/etc")),
    ),
    "dataset-graph-path-escapes": (
        "escapes",
        lambda ds: _json(
            ds / "dataset.json", lambda d: d["environments"][0].update(graph="../../x")
        ),
    ),
    "dataset-sequences-string": (
        "sequences must be a list",
        lambda ds: _json(ds / "dataset.json", lambda d: d["environments"][0].update(sequences="x")),
    ),
    "dataset-radius-negative": (
        "recall_radius_m",
        lambda ds: _json(ds / "dataset.json", lambda d: d.update(recall_radius_m=-1)),
    ),
    "dataset-radius-bool": (
        "recall_radius_m",
        lambda ds: _json(ds / "dataset.json", lambda d: d.update(recall_radius_m=True)),
    ),
    # frames.csv
    "frames-short-row": (
        "columns",
        lambda ds: _csv_edit(_frames(ds), lambda r: r.__setitem__(1, r[1][:2])),
    ),
    "frames-long-row": (
        "columns",
        lambda ds: _csv_edit(_frames(ds), lambda r: r[1].append("extra")),
    ),
    "frames-t-text": ("not a number", lambda ds: _csv_edit(_frames(ds), _set_cell("t", "abc"))),
    "frames-frame-float": ("frame", lambda ds: _csv_edit(_frames(ds), _set_cell("frame", "1.5"))),
    "frames-missing-image": (
        "does not exist",
        lambda ds: _csv_edit(_frames(ds), _set_cell("rgb", "nope.png")),
    ),
    "frames-no-rgb-column": (
        "lacks column(s) rgb",
        lambda ds: _csv_edit(_frames(ds), lambda r: r[0].__setitem__(r[0].index("rgb"), "colour")),
    ),
    "frames-gt-micro-past-graph": (
        "gt",
        lambda ds: _csv_edit(_frames(ds), _set_cell("gt_micro", "99999")),
    ),
    # graph.json
    "graph-not-json": ("graph.json", lambda ds: _graphs(ds)[0].write_text("[")),
    "graph-edge-kind-list": (
        "kind must be str",
        lambda ds: _json(_graphs(ds)[0], lambda d: d["edges"][0].update(kind=["a"])),
    ),
    "graph-edge-length-text": (
        "length",
        lambda ds: _json(_graphs(ds)[0], lambda d: d["edges"][0].update(length="far")),
    ),
    "graph-edge-target-missing": (
        "missing macro node",
        lambda ds: _json(_graphs(ds)[0], lambda d: d["edges"][0].update(target=999)),
    ),
    "graph-position-short": (
        "position",
        lambda ds: _json(_graphs(ds)[0], lambda d: d["macro_nodes"][0].update(position=[1])),
    ),
    "graph-yaw-text": (
        "yaw",
        lambda ds: _json(
            _graphs(ds)[0], lambda d: d["macro_nodes"][0]["views"][0].update(yaw="north")
        ),
    ),
    "graph-image-missing": (
        "views[0].image file 'images/nope.png' does not exist",
        lambda ds: _json(
            _graphs(ds)[0],
            lambda d: d["macro_nodes"][0]["views"][0].update(image="images/nope.png"),
        ),
    ),
    "graph-image-escapes": (
        "views[0].image '../../../x.png' escapes the graph directory",
        lambda ds: _json(
            _graphs(ds)[0], lambda d: d["macro_nodes"][0]["views"][0].update(image="../../../x.png")
        ),
    ),
    "graph-macro-nodes-dict": (
        "macro_nodes",
        lambda ds: _json(_graphs(ds)[0], lambda d: d.update(macro_nodes={})),
    ),
    # the corpus, second part
    "dataset-radius-string": (
        "recall_radius_m",
        lambda ds: _json(ds / "dataset.json", lambda d: d.update(recall_radius_m="far")),
    ),
    "dataset-env-not-object": (
        "must be an object",
        lambda ds: _json(ds / "dataset.json", lambda d: d["environments"].append("x")),
    ),
    "dataset-seq-set-int": (
        "set must be a set name",
        lambda ds: _json(
            ds / "dataset.json", lambda d: d["environments"][-1]["sequences"][0].update(set=3)
        ),
    ),
    "dataset-seq-not-object": (
        "must be an object",
        lambda ds: _json(
            ds / "dataset.json", lambda d: d["environments"][-1]["sequences"].append(7)
        ),
    ),
    "dataset-envs-dict": (
        "non-empty list",
        lambda ds: _json(ds / "dataset.json", lambda d: d.update(environments={})),
    ),
    "dataset-ground-truth-list": (
        "ground_truth must be an object",
        lambda ds: _json(ds / "dataset.json", lambda d: d.update(ground_truth=[1])),
    ),
    "dataset-meta-string": (
        "meta must be an object",
        lambda ds: _json(ds / "dataset.json", lambda d: d.update(meta="x")),
    ),
    "dataset-duplicate-env": (
        "duplicate environment",
        lambda ds: _json(
            ds / "dataset.json", lambda d: d["environments"].append(dict(d["environments"][0]))
        ),
    ),
    "dataset-duplicate-seq": (
        "duplicate sequence",
        lambda ds: _json(
            ds / "dataset.json",
            lambda d: d["environments"][-1]["sequences"].append(
                dict(d["environments"][-1]["sequences"][0])
            ),
        ),
    ),
    "dataset-empty-file": ("not valid JSON", lambda ds: (ds / "dataset.json").write_text("")),
    "dataset-not-object": ("unsupported schema", lambda ds: (ds / "dataset.json").write_text("[]")),
    "frames-empty-file": ("no header line", lambda ds: _frames(ds).write_text("")),
    # the header and the encoding of frames.csv
    "frames-duplicate-column": (
        "column 't' appears twice",
        lambda ds: _csv_edit(_frames(ds), lambda r: r[0].__setitem__(r[0].index("x"), "t")),
    ),
    "frames-typo-column": (
        "unknown column 'gt_mirco' in the header (did you mean gt_micro?)",
        lambda ds: _csv_edit(
            _frames(ds), lambda r: r[0].__setitem__(r[0].index("gt_micro"), "gt_mirco")
        ),
    ),
    "frames-not-utf8": (
        "not UTF-8 text",
        lambda ds: _frames(ds).write_bytes(_frames(ds).read_bytes() + b"9,\xff\xfe,x\n"),
    ),
    "frames-nul-byte": (  # Python's csv reads NUL bytes: the header check names the column
        "unknown column 'frame\\x00' in the header",
        lambda ds: _frames(ds).write_bytes(_frames(ds).read_bytes().replace(b",", b"\x00,", 3)),
    ),
    # dataset.json against the files it names, and against itself
    "dataset-nested-deep": (
        "nested too deeply",
        lambda ds: (ds / "dataset.json").write_text("[" * 200_000 + "]" * 200_000),
    ),
    "dataset-frames-count": (
        "declares 23 frames, but",
        lambda ds: _json(ds / "dataset.json", lambda d: _test_seq(d).update(frames=23)),
    ),
    "dataset-frames-not-a-count": (
        "frames must be a frame count",
        lambda ds: _json(ds / "dataset.json", lambda d: _test_seq(d).update(frames="24")),
    ),
    "dataset-set-listed-twice": (
        "set 'test' is listed twice",
        lambda ds: _json(ds / "dataset.json", lambda d: d["sets"].append("test")),
    ),
    "dataset-sets-differ-in-case": (
        "differs from set 'test' only in case",
        lambda ds: _json(
            ds / "dataset.json",
            lambda d: d["environments"][-1]["sequences"][0].update(set="TEST"),
        ),
    ),
    "dataset-sequence-path-shared": (
        "is also sequence",
        lambda ds: _json(ds / "dataset.json", _share_sequence_path),
    ),
    "graph-nested-deep": (
        "nested too deeply",
        lambda ds: _graphs(ds)[0].write_text('{"a":' * 200_000 + "1" + "}" * 200_000),
    ),
    "frames-header-only": (
        "no frames",
        lambda ds: _frames(ds).write_text(_frames(ds).read_text().splitlines()[0] + "\n"),
    ),
    "frames-gt-negative": (
        "gt_micro -5",
        lambda ds: _csv_edit(_frames(ds), _set_cell("gt_micro", "-5")),
    ),
    "frames-gt-macro-text": (
        "not an integer",
        lambda ds: _csv_edit(_frames(ds), _set_cell("gt_macro", "x")),
    ),
    "frames-x-inf": ("not finite", lambda ds: _csv_edit(_frames(ds), _set_cell("x", "inf"))),
    "frames-path-nul": (
        "NUL character",
        lambda ds: _csv_edit(_frames(ds), _set_cell("rgb", "images/a\x00.png")),
    ),
    "frames-yaw-nan": ("not finite", lambda ds: _csv_edit(_frames(ds), _set_cell("yaw", "nan"))),
    "frames-duplicate-frame": (
        "frame numbers must increase",
        lambda ds: _csv_edit(_frames(ds), lambda rows: rows.insert(2, list(rows[1]))),
    ),
    "graph-schema": (
        "unsupported schema",
        lambda ds: _json(_graphs(ds)[0], lambda d: d.update(schema="x/9")),
    ),
    "graph-views-empty": (
        "has no views",
        lambda ds: _json(_graphs(ds)[0], lambda d: d["macro_nodes"][0].update(views=[])),
    ),
    "graph-duplicate-macro-id": (
        "duplicate macro node id",
        lambda ds: _json(
            _graphs(ds)[0], lambda d: d["macro_nodes"][1].update(id=d["macro_nodes"][0]["id"])
        ),
    ),
    "graph-edge-self": (
        "self-loop",
        lambda ds: _json(
            _graphs(ds)[0],
            lambda d: d["edges"].append({**d["edges"][0], "target": d["edges"][0]["source"]}),
        ),
    ),
    "graph-view-yaw-nan": (
        "yaw must be finite",
        lambda ds: _json(
            _graphs(ds)[0], lambda d: d["macro_nodes"][0]["views"][0].update(yaw=float("nan"))
        ),
    ),
    "graph-position-inf": (
        "finite numbers",
        lambda ds: _json(
            _graphs(ds)[0], lambda d: d["macro_nodes"][0].update(position=[1e999, 0, 0])
        ),
    ),
    "graph-empty-file": ("not valid JSON", lambda ds: _graphs(ds)[0].write_text("")),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_malformed_input_is_one_clear_line(name, tiny_dataset, cli, tmp_path):
    needle, mutate = CASES[name]
    mutate(tiny_dataset)
    out = tmp_path / "out"
    r = cli("compare", str(tiny_dataset), "--backends", "sad", "--set", "test", "--out", str(out))
    _assert_one_clear_line(r, name, tiny_dataset, needle, out)


def _cfg(edit):
    def mutate(ck):
        _json(ck / "config.json", edit)

    return mutate


def _weights_wrong_shape(ck):
    import numpy as np
    from safetensors.numpy import load_file, save_file

    st = load_file(str(ck / "weights.safetensors"))
    st[next(iter(st))] = np.zeros((3, 3), np.float32)
    save_file(st, str(ck / "weights.safetensors"))


CHECKPOINT_CASES = {
    "ck-config-not-object": ("JSON object", lambda ck: (ck / "config.json").write_text("[1, 2]")),
    "ck-config-not-json": ("not valid JSON", lambda ck: (ck / "config.json").write_text("{")),
    "ck-config-nested-deep": (
        "nested too deeply",
        lambda ck: (ck / "config.json").write_text("[" * 200_000 + "]" * 200_000),
    ),
    "ck-config-field-list": ("config: expected dict", _cfg(lambda d: d.update(config=[1]))),
    "ck-wrong-backend": ("for backend 'sad'", _cfg(lambda d: d.update(backend="sad"))),
    "ck-no-backend": ("for backend None", _cfg(lambda d: d.pop("backend"))),
    "ck-seed-text": ("seed: expected int", _cfg(lambda d: d.update(seed="x"))),
    "ck-train-list": ("train: expected dict", _cfg(lambda d: d.update(train=[1]))),
    "ck-variant-int": ("variant", _cfg(lambda d: d.update(variant=3))),
    "ck-unknown-field": ("unknown config field", _cfg(lambda d: d["config"].update(nope=1))),
    "ck-field-wrong-type": (
        "clusters: expected int",
        _cfg(lambda d: d["config"].update(clusters="many")),
    ),
    "ck-weights-pickle": (
        "unreadable weights",
        lambda ck: (ck / "weights.safetensors").write_bytes(b"\x80\x04\x95" + b"\x00" * 64),
    ),
    "ck-weights-truncated": (
        "unreadable weights",
        lambda ck: (ck / "weights.safetensors").write_bytes(
            (ck / "weights.safetensors").read_bytes()[:100]
        ),
    ),
    "ck-weights-missing": ("not found", lambda ck: (ck / "weights.safetensors").unlink()),
    "ck-weights-wrong-shape": ("do not fit", _weights_wrong_shape),
}


@pytest.fixture(scope="module")
def trained_checkpoint(tiny_copy, tmp_path_factory):
    from topocli.cli.main import main

    out = tmp_path_factory.mktemp("ck") / "netvlad"
    try:
        ds = tiny_copy(out.parent)
        main(["train", "--backend", "netvlad:kmeans", str(ds), "--out", str(out)])
    except SystemExit as exc:
        assert exc.code in (0, None)
    return out


@pytest.mark.parametrize("name", sorted(CHECKPOINT_CASES))
def test_malformed_checkpoint_is_one_clear_line(
    name, trained_checkpoint, tiny_dataset, cli, tmp_path
):
    import shutil

    needle, mutate = CHECKPOINT_CASES[name]
    ck = tmp_path / "ck"
    shutil.copytree(trained_checkpoint, ck)
    mutate(ck)
    out = tmp_path / "pred"
    r = cli(
        "localize",
        "--backend",
        "netvlad:kmeans",
        "--checkpoint",
        str(ck),
        str(tiny_dataset),
        "--set",
        "test",
        "--out",
        str(out),
    )
    _assert_one_clear_line(r, name, ck, needle, out)


def test_corpus_size():
    """The corpus counts distinct malformed inputs (at least 100)."""
    assert len(corpus()) >= 100


def _frame_image(ds):
    f = _frames(ds)
    return f.parent / _csv_cell(f, "rgb")


def _view_image(ds):
    g = _graphs(ds)[0]
    return g.parent / json.loads(g.read_text())["macro_nodes"][0]["views"][0]["image"]


def _cut(path):
    path.write_bytes(path.read_bytes()[:40])


def _sixteen_bit(path):
    import cv2
    import numpy as np

    cv2.imwrite(str(path), np.random.default_rng(0).integers(0, 65535, (32, 32, 3), np.uint16))


def _jpeg_cut(path):
    import cv2
    import numpy as np

    ok, buf = cv2.imencode(".jpg", np.full((32, 32, 3), 90, np.uint8))
    path.write_bytes(buf.tobytes()[:-10])  # a JPEG named .png, its end marker cut off


# Images are read by the backend while it runs: `localize` (one backend) exits 2 with the file.
IMAGE_CASES = {
    "img-frame-png-truncated": ("truncated image", lambda ds: _cut(_frame_image(ds))),
    "img-frame-empty": ("unreadable", lambda ds: _frame_image(ds).write_bytes(b"")),
    "img-frame-text": ("unreadable", lambda ds: _frame_image(ds).write_text("not an image")),
    "img-frame-16bit": ("8-bit", lambda ds: _sixteen_bit(_frame_image(ds))),
    "img-frame-jpeg-truncated": ("truncated image", lambda ds: _jpeg_cut(_frame_image(ds))),
    "img-frame-missing": ("does not exist", lambda ds: _frame_image(ds).unlink()),
    "img-frame-1x1": (
        "too small",
        lambda ds: _gray(np.uint8, size=1, channels=3)(_frame_image(ds)),
    ),
    "img-view-1x1": ("too small", lambda ds: _gray(np.uint8, size=1, channels=3)(_view_image(ds))),
    "img-view-png-truncated": ("truncated image", lambda ds: _cut(_view_image(ds))),
    "img-view-empty": ("unreadable", lambda ds: _view_image(ds).write_bytes(b"")),
    "img-view-16bit": ("8-bit", lambda ds: _sixteen_bit(_view_image(ds))),
    "img-view-text": ("unreadable", lambda ds: _view_image(ds).write_text("x")),
}


@pytest.mark.parametrize("name", sorted(IMAGE_CASES))
def test_malformed_image_is_one_clear_line(name, tiny_dataset, cli, tmp_path):
    needle, mutate = IMAGE_CASES[name]
    mutate(tiny_dataset)
    out = tmp_path / "pred"
    r = cli("localize", "--backend", "sad", str(tiny_dataset), "--set", "test", "--out", str(out))
    _assert_one_clear_line(r, name, tiny_dataset, needle, out)


def _modality_path(ds, kind, where):
    if where == "frame":
        f = _frames(ds)
        return f.parent / _csv_cell(f, kind)
    g = _graphs(ds)[0]
    return g.parent / json.loads(g.read_text())["macro_nodes"][0]["views"][0][kind]


def _gray(dtype, size=32, channels=1):
    import cv2
    import numpy as np

    shape = (size, size) if channels == 1 else (size, size, channels)
    return lambda path: cv2.imwrite(str(path), np.ones(shape, dtype))


def _modality_cases():
    import numpy as np

    cases = {}
    for kind in ("depth", "semantics"):
        for where in ("frame", "view"):
            at = lambda ds, k=kind, w=where: _modality_path(ds, k, w)  # noqa: E731
            cases[f"{kind}-{where}-truncated"] = ("truncated image", lambda ds, at=at: _cut(at(ds)))
            cases[f"{kind}-{where}-text"] = ("unreadable", lambda ds, at=at: at(ds).write_text("x"))
            cases[f"{kind}-{where}-colour"] = (
                "single-channel",
                lambda ds, at=at: _gray(np.uint16, channels=3)(at(ds)),
            )
        cases[f"{kind}-frame-missing"] = (
            "does not exist",
            lambda ds, k=kind: _modality_path(ds, k, "frame").unlink(),
        )
        cases[f"{kind}-frame-size"] = (
            "its RGB image",
            lambda ds, k=kind: _gray(np.uint16, size=7)(_modality_path(ds, k, "frame")),
        )
    cases["depth-frame-8bit"] = (
        "16-bit",
        lambda ds: _gray(np.uint8)(_modality_path(ds, "depth", "frame")),
    )
    cases["depth-view-8bit"] = (
        "16-bit",
        lambda ds: _gray(np.uint8)(_modality_path(ds, "depth", "view")),
    )
    return cases


# Depth and semantics are read only by a backend that asks for them: a probe that reads all.
MODALITY_CASES = _modality_cases()


@pytest.fixture
def all_modalities_backend():
    import numpy as np

    from topocli.api import Localizer, Prediction
    from topocli.backends import register, unregister

    class AllModalities(Localizer):
        name = "probe-all-modalities"
        modalities = frozenset({"rgb", "depth", "semantics"})

        def prepare(self, graph):
            self.n = graph.n_micro
            for i in range(graph.n_micro):
                for m in self.modalities:
                    graph.load_view(i, m)

        def step(self, frame):
            assert frame.depth is not None and frame.semantics is not None
            return Prediction.from_scores(np.zeros(self.n))

    register(AllModalities)
    yield AllModalities.name
    unregister(AllModalities.name)


@pytest.mark.parametrize("name", sorted(MODALITY_CASES))
def test_malformed_depth_or_semantics_is_one_clear_line(
    name, tiny_dataset, cli, tmp_path, all_modalities_backend
):
    needle, mutate = MODALITY_CASES[name]
    out = tmp_path / "pred"
    args = ["localize", "--backend", all_modalities_backend, str(tiny_dataset), "--set", "test"]
    assert cli(*args, "--out", str(tmp_path / "ok")).code == 0  # the probe runs on good data
    mutate(tiny_dataset)
    r = cli(*args, "--out", str(out))
    _assert_one_clear_line(r, name, tiny_dataset, needle, out)


def _npz(**fields):
    import numpy as np

    good = {
        "occupancy": np.zeros((10, 20, 20), bool),
        "voxel_size": np.float64(0.1),
        "origin": np.zeros(3),
    }
    good.update(fields)
    return lambda p: np.savez(p, **{k: v for k, v in good.items() if v is not None})


def _occ_cases():
    import numpy as np

    return {
        "occ-not-npz": ("not a zip archive", lambda p: p.write_text("x")),
        "occ-empty": ("the file is empty", lambda p: p.write_bytes(b"")),
        "occ-no-grid": ("lacks ['occupancy']", _npz(occupancy=None)),
        "occ-no-voxel-size": ("lacks ['voxel_size']", _npz(voxel_size=None)),
        "occ-2d": ("3D (z, y, x)", _npz(occupancy=np.zeros((20, 20), bool))),
        "occ-voxel-negative": ("voxel_size", _npz(voxel_size=np.float64(-1))),
        "occ-voxel-nan": ("voxel_size", _npz(voxel_size=np.float64("nan"))),
        "occ-origin-short": ("origin", _npz(origin=np.zeros(2))),
        "occ-float-grid": ("booleans", _npz(occupancy=np.full((10, 20, 20), 0.5))),
        "occ-all-occupied": ("no free space", _npz(occupancy=np.ones((10, 20, 20), bool))),
        "occ-object-array": ("not a readable", _npz(occupancy=np.array([{"a": 1}], dtype=object))),
    }


OCC_CASES = _occ_cases()


@pytest.mark.parametrize("name", sorted(OCC_CASES))
def test_malformed_occupancy_is_one_clear_line(name, cli, tmp_path):
    needle, write = OCC_CASES[name]
    occ = tmp_path / "occ.npz"
    write(occ)
    out = tmp_path / "graph"
    r = cli("build-graph", "--voxels", str(occ), "--out", str(out))
    _assert_one_clear_line(r, name, occ, needle, out)


def corpus() -> list[str]:
    """Every distinct malformed input of this file (the terminal summary prints its size)."""
    return [
        *CASES,
        *CHECKPOINT_CASES,
        *IMAGE_CASES,
        *MODALITY_CASES,
        *OCC_CASES,
        *IMPORT_CASES,
        *TUM_CASES,
        *VPR_CASES,
        *LOOP_CASES,
    ]


def _csv_lines(path, edit):
    lines = path.read_text().splitlines()
    edit(lines)
    path.write_text("\n".join(lines) + "\n")


def _set_field(line_no, col, value):
    def edit(lines):
        cells = lines[line_no].split(",")
        cells[col] = value
        lines[line_no] = ",".join(cells)

    return edit


def _zero_quaternion(src):
    p = src / "map" / "poses.csv"
    out = ["t,x,y,z,qx,qy,qz,qw,image"]
    for line in p.read_text().splitlines()[1:]:
        t, x, y, z, _yaw, img = line.split(",")
        out.append(f"{t},{x},{y},{z},0,0,0,0,{img}")
    p.write_text("\n".join(out) + "\n")


def _map_image(src):
    return src / "map" / "img" / "002.png"


def _write(path, img):
    import cv2

    cv2.imwrite(str(path), img)


def _import_cases():
    import numpy as np

    m = lambda src: src / "map" / "poses.csv"  # noqa: E731
    return {
        "import-posed-empty-csv": ("no header line", lambda s: m(s).write_text("")),
        "import-posed-header-only": ("no poses", lambda s: m(s).write_text("t,x,y,z,yaw,image\n")),
        "import-posed-no-image-column": (
            "frame has no image",
            lambda s: _csv_lines(
                m(s), lambda L: L.__setitem__(slice(None), [",".join(x.split(",")[:5]) for x in L])
            ),
        ),
        "import-posed-t-text": (
            "not a number",
            lambda s: _csv_lines(m(s), _set_field(1, 0, "abc")),
        ),
        "import-posed-yaw-inf": (
            "not finite",
            lambda s: _csv_lines(s / "q1" / "poses.csv", _set_field(1, 4, "inf")),
        ),
        "import-posed-zero-quaternion": ("zero quaternion", _zero_quaternion),
        "import-posed-short-row": (
            "expected 6 columns like the header",
            lambda s: _csv_lines(m(s), lambda L: L.__setitem__(2, "0.1,0.2")),
        ),
        "import-posed-image-escapes": (
            "does not exist",
            lambda s: _csv_lines(m(s), _set_field(1, 5, "../../../etc/passwd")),
        ),
        "import-posed-query-missing": (
            "pose CSV not found",
            lambda s: (s / "q1" / "poses.csv").unlink(),
        ),
        "import-posed-image-16bit": (
            "8-bit",
            lambda s: _write(_map_image(s), np.zeros((24, 24, 3), np.uint16)),
        ),
        "import-posed-image-truncated": (
            "truncated image",
            lambda s: _map_image(s).write_bytes(_map_image(s).read_bytes()[:30]),
        ),
        "import-posed-mixed-sizes": (
            "the walk's others",
            lambda s: _write(_map_image(s), np.zeros((48, 48, 3), np.uint8)),
        ),
    }


IMPORT_CASES = _import_cases()


@pytest.mark.parametrize("name", sorted(IMPORT_CASES))
def test_malformed_import_is_one_clear_line(name, cli, tmp_path):
    from helpers import corridor as _corridor
    from helpers import posed_folder as _posed_folder

    needle, mutate = IMPORT_CASES[name]
    src = tmp_path / "src"
    map_csv = _posed_folder(src, "map", _corridor())
    q_csv = _posed_folder(src, "q1", [(0.1, 0.2, 0.0), (0.6, 0.2, 0.0)])
    mutate(src)
    out = tmp_path / "ds"
    r = cli("import", "posed", "--map", map_csv, "--query", q_csv, "--out", out)
    _assert_one_clear_line(r, name, src, needle, out)


def _lines(path, edit):
    lines = path.read_text().splitlines()
    edit(lines)
    path.write_text("\n".join(lines) + "\n")


def _set_line(k, make):
    return lambda L: L.__setitem__(k, make(L[k]))


def _first(folder):
    return sorted(folder.glob("*.png"))[0]


def _tum_cases():
    import numpy as np

    gt = lambda q: q / "groundtruth.txt"  # noqa: E731
    return {
        "tum-gt-comments-only": ("no poses", lambda m, q: gt(q).write_text("# a\n# b\n")),
        "tum-gt-short-line": (
            "expected 8 columns",
            lambda m, q: _lines(gt(q), _set_line(3, lambda _: "100.02 1 2")),
        ),
        "tum-gt-zero-quaternion": (
            "zero quaternion",
            lambda m, q: _lines(gt(q), _set_line(3, lambda s: s.split()[0] + " 1 0 1 0 0 0 0")),
        ),
        "tum-gt-timestamp-text": (
            "timestamp 'abc' is not a number",
            lambda m, q: _lines(gt(q), _set_line(3, lambda _: "abc 1 0 1 0 0 0 1")),
        ),
        "tum-gt-nan": (
            "tx is not finite",
            lambda m, q: _lines(gt(q), _set_line(3, lambda s: s.split()[0] + " nan 0 1 0 1 0 1")),
        ),
        "tum-rgb-one-column": (
            "expected 2 columns",
            lambda m, q: _lines(q / "rgb.txt", _set_line(2, lambda _: "100.1")),
        ),
        "tum-rgb-empty": ("lists no images", lambda m, q: (q / "rgb.txt").write_text("")),
        "tum-rgb-missing": ("rgb.txt: not found", lambda m, q: (q / "rgb.txt").unlink()),
        "tum-rgb-image-missing": ("does not exist", lambda m, q: _first(q / "rgb").unlink()),
        "tum-rgb-truncated": ("truncated image", lambda m, q: _cut(_first(q / "rgb"))),
        "tum-rgb-mixed-sizes": (
            "the walk's others",
            lambda m, q: _gray(np.uint8, size=48, channels=3)(_first(q / "rgb")),
        ),
        "tum-depth-8bit": ("16-bit", lambda m, q: _gray(np.uint8)(_first(q / "depth"))),
        "tum-depth-size": (
            "its colour image",
            lambda m, q: _gray(np.uint16, size=12)(_first(q / "depth")),
        ),
        "tum-depth-image-missing": ("does not exist", lambda m, q: _first(q / "depth").unlink()),
        "tum-depth-timestamp-text": (
            "timestamp 'xyz' is not a number",
            lambda m, q: _lines(q / "depth.txt", _set_line(2, lambda _: "xyz depth/a.png")),
        ),
        "tum-map-missing": (
            "not found",
            lambda m, q: [p.unlink() for p in m.iterdir() if p.is_file()],
        ),
    }


TUM_CASES = _tum_cases()


@pytest.mark.parametrize("name", sorted(TUM_CASES))
def test_malformed_tum_is_one_clear_line(name, cli, tmp_path):
    from helpers import tum_folder as _tum_folder

    needle, mutate = TUM_CASES[name]
    src = tmp_path / "src"
    m, q = _tum_folder(src / "map", n=24), _tum_folder(src / "q", n=20, offset=0.1)
    mutate(m, q)
    out = tmp_path / "ds"
    r = cli("import", "tum", "--map", m, "--query", q, "--out", out, "--views", "1")
    _assert_one_clear_line(r, name, src, needle, out)


class _Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def _evil_npy(path, shape):
    import numpy as np

    arr = np.empty(shape, dtype=object)
    arr[(0,) * len(shape)] = _Evil()
    np.save(path, arr, allow_pickle=True)


def _csv(path, text):
    path.write_text(text)
    return path


def _vpr_cases():
    import numpy as np

    def positions(ref_rows, query_ok=True):
        def make(s):
            rp = _csv(s / "rp.csv", ref_rows)
            qp = _csv(s / "qp.csv", "image,x,y\n" + "".join(f"q{k}.png,{k},0\n" for k in range(3)))
            return ["--map-positions", rp, "--query-positions", qp, "--radius-m", "1"]

        return make

    def gt(write):
        def make(s):
            write(s / "gt.npy")
            return ["--gt", s / "gt.npy"]

        return make

    def pairs(text):
        return lambda s: ["--pairs", _csv(s / "p.csv", text)]

    def images(edit):
        def make(s):
            edit(s)
            return ["--pairs", _csv(s / "p.csv", "query,ref\n0,0\n")]

        return make

    return {
        "vpr-gt-pickle": ("refusing to load", gt(lambda p: _evil_npy(p, (1, 2)))),
        "vpr-gt-junk": ("not a readable .npy", gt(lambda p: p.write_bytes(b"\x93NUMPY junk"))),
        "vpr-gt-nan-matrix": (
            "non-finite value",
            gt(lambda p: np.save(p, np.full((3, 4), np.nan))),
        ),
        "vpr-gt-3d": ("got shape (3, 4, 2)", gt(lambda p: np.save(p, np.ones((3, 4, 2))))),
        "vpr-gt-matrix-shape": ("a 2 × 3 matrix", gt(lambda p: np.save(p, np.ones((2, 3))))),
        "vpr-pairs-text": ("is not an integer", pairs("query,ref\n0,x\n")),
        "vpr-pairs-negative": ("past the end", pairs("query,ref\n0,-1\n")),
        "vpr-pairs-header": ("needs a header", pairs("a,b\n0,1\n")),
        "vpr-positions-text": (
            "must be numbers",
            positions("image,x,y\n" + "".join(f"img{k}.png,{k},abc\n" for k in range(4))),
        ),
        "vpr-positions-header": ("needs a header", positions("a,b\n1,2\n")),
        "vpr-positions-missing-image": (
            "no position for img3.png",
            positions("image,x,y\n" + "".join(f"img{k}.png,{k},0\n" for k in range(3))),
        ),
        "vpr-ref-empty": (
            "has no images",
            images(lambda s: [p.unlink() for p in (s / "ref").iterdir()]),
        ),
        "vpr-query-16bit": (
            "8-bit",
            images(lambda s: _gray(np.uint16, channels=3)(s / "query" / "q0.png")),
        ),
        "vpr-ref-truncated": ("truncated image", images(lambda s: _cut(s / "ref" / "img1.png"))),
    }


VPR_CASES = _vpr_cases()


@pytest.mark.parametrize("name", sorted(VPR_CASES))
def test_malformed_vpr_import_is_one_clear_line(name, cli, tmp_path):
    from helpers import write_image as _image

    needle, args_of = VPR_CASES[name]
    src = tmp_path / "src"
    for k in range(4):
        _image(src / "ref" / f"img{k}.png")
    for k in range(3):
        _image(src / "query" / f"q{k}.png")
    extra = args_of(src)
    out = tmp_path / "ds"
    r = cli("import", "vpr", "--map", src / "ref", "--query", src / "query", "--out", out, *extra)
    _assert_one_clear_line(r, name, src, needle, out)


def _loop_cases():
    import numpy as np

    def matrix(write, name="m.npy"):
        def make(d):
            write(d / name)
            return d / name

        return make

    def frames(edit):
        def make(d):
            edit(d / "f")
            return d / "m.npy"

        return make

    return {
        "loops-non-square": ("must be square", matrix(lambda p: np.save(p, np.ones((6, 5), bool)))),
        "loops-3d": ("must be square", matrix(lambda p: np.save(p, np.ones((6, 6, 2), bool)))),
        "loops-wrong-size": (
            "a 5 × 5 matrix for 6 frames",
            matrix(lambda p: np.save(p, np.eye(5))),
        ),
        "loops-nan": ("non-finite value", matrix(lambda p: np.save(p, np.full((6, 6), np.nan)))),
        "loops-junk": ("not a readable .npy", matrix(lambda p: p.write_bytes(b"junk"))),
        "loops-pickle": ("refusing to load", matrix(lambda p: _evil_npy(p, (6, 6)))),
        "loops-no-revisit": ("no frame revisits", matrix(lambda p: np.save(p, np.eye(6)))),
        "loops-image-not-square": (
            "must be square",
            matrix(lambda p: _write(p, np.zeros((6, 5), np.uint8)), "m.png"),
        ),
        "loops-matrix-missing": ("not found", lambda d: d / "nope.npy"),
        "loops-frames-empty": (
            "has no images",
            frames(lambda f: [p.unlink() for p in f.iterdir()]),
        ),
        "loops-frame-truncated": ("truncated image", frames(lambda f: _cut(f / "f2.png"))),
    }


LOOP_CASES = _loop_cases()


def _loop_folder(src, symmetric=True):
    """Six frames ``src/f`` and ``src/m.npy`` where frame 5 revisits frame 1 (as one triangle
    of the matrix or both): a good input, which the loop cases then break."""
    import numpy as np
    from helpers import write_image as _image

    for k in range(6):
        _image(src / "f" / f"f{k}.png")
    same = np.eye(6, dtype=bool)
    same[5, 1] = True
    same[1, 5] = symmetric
    np.save(src / "m.npy", same)


@pytest.mark.parametrize("name", sorted(LOOP_CASES))
def test_malformed_loop_import_is_one_clear_line(name, cli, tmp_path):
    needle, matrix_of = LOOP_CASES[name]
    src = tmp_path / "src"
    _loop_folder(src)
    matrix = matrix_of(src)
    out = tmp_path / "ds"
    r = cli(
        "import", "loops", "--frames", src / "f", "--matrix", matrix, "--min-gap", "2", "--out", out
    )
    _assert_one_clear_line(r, name, src, needle, out)


@pytest.mark.parametrize("symmetric", [True, False])
def test_the_loop_fixture_imports_when_intact(cli, tmp_path, symmetric):
    _loop_folder(tmp_path, symmetric)  # one triangle is enough: the relation is symmetric
    r = cli("import", "loops", "--frames", tmp_path / "f", "--matrix", tmp_path / "m.npy",
            "--min-gap", "2", "--out", tmp_path / "ds")  # fmt: skip
    assert r.code == 0, r.err
    assert "1 queries" in r.err


def test_an_oversized_json_file_is_refused_before_it_is_read(cli, tiny_dataset, tmp_path):
    import topocli.core.storage as storage

    old, storage.MAX_JSON_BYTES = storage.MAX_JSON_BYTES, 1000  # dataset.json is ~2.6 kB
    try:
        out = tmp_path / "out"
        r = cli("compare", tiny_dataset, "--backends", "sad", "--out", out)
    finally:
        storage.MAX_JSON_BYTES = old
    _assert_one_clear_line(r, "oversized", tiny_dataset / "dataset.json", "larger than", out)
    assert "TOPOCLI_MAX_JSON_BYTES" in r.err


def test_a_results_file_nested_too_deeply_is_one_clear_line(cli, tmp_path):
    f = tmp_path / "results.json"
    f.write_text("[" * 200_000 + "]" * 200_000)
    r = cli("report", f)
    _assert_one_clear_line(r, "nested", f, "nested too deeply", tmp_path / "none")


def _layout_cases():
    """The field's layouts (import folders|pnv|msls|pitts|aligned|pair): a valid small example
    of each, broken one way; every case names a file under the source folder."""
    import numpy as np
    from helpers import write_image as _image

    def folders(edit):
        def make(s):
            for k in range(3):
                _image(s / "database" / f"@{584000 + 10 * k}.00@4477000.00@d{k}.png")
            _image(s / "queries" / "@584001.00@4477001.00@q0.png")
            edit(s)
            return ["folders", s]

        return make

    def pnv(edit_lists=None, npz=None):
        def make(s):
            for k in range(3):
                _image(s / "db" / f"{k}.png")
            _image(s / "q" / "0.png")
            _csv(s / "index.txt", "".join(f"db/{k}.png\n" for k in range(3)))
            _csv(s / "query.txt", "q/0.png\n")
            if edit_lists:
                edit_lists(s)
            (npz or (lambda p: np.savez(p, utmDb=np.zeros((3, 2)), utmQ=np.zeros((1, 2)))))(
                s / "gt.npz"
            )
            return ["pnv", "--root", s, "--index", s / "index.txt", "--query", s / "query.txt",
                    "--gt", s / "gt.npz"]  # fmt: skip

        return make

    def msls(edit):
        def make(s):
            for side in ("database", "query"):
                _image(s / "cph" / side / "images" / f"{side}0.png")
                (s / "cph" / side / "images" / f"{side}0.png").rename(
                    s / "cph" / side / "images" / f"{side}0.jpg"
                )
                _csv(s / "cph" / side / "postprocessed.csv", f"key,easting,northing\n{side}0,1,2\n")
            edit(s / "cph")
            return ["msls", s, "--city", "cph"]

        return make

    def pitts(edit):
        def make(s):
            from scipy.io import savemat

            _image(s / "db" / "0.png")
            _image(s / "q" / "0.png")
            st = {"dbImageFns": np.array(["db/0.png"], dtype=object), "utmDb": np.zeros((2, 1)),
                  "qImageFns": np.array(["q/0.png"], dtype=object), "utmQ": np.zeros((2, 1)),
                  "posDistThr": 25}  # fmt: skip
            edit(st)
            savemat(str(s / "db.mat"), {"dbStruct": st})
            return ["pitts", "--mat", s / "db.mat", "--root", s]

        return make

    def aligned(n_query, cmd="aligned"):
        def make(s):
            for k in range(3):
                _image(s / "a" / f"{k}.png")
            for k in range(n_query):
                _image(s / "b" / f"{k}.png")
            return [cmd, "--map", s / "a", "--query", s / "b"]

        return make

    def latlon(s):
        for k in range(2):
            _image(s / "ref" / f"r{k}.png")
        _image(s / "query" / "q0.png")
        _csv(s / "r.csv", "image,lat,lon\nr0.png,55.6,12.5\nr1.png,55.6,12.6\n")
        _csv(s / "q.csv", "image,lat,lon\nq0.png,95.0,12.5\n")
        return ["vpr", "--map", s / "ref", "--query", s / "query", "--map-positions", s / "r.csv",
                "--query-positions", s / "q.csv", "--radius-m", "10"]  # fmt: skip

    return {
        "folders-no-database": (
            "no database folder",
            folders(lambda s: shutil.rmtree(s / "database")),
        ),
        "folders-name-without-utm": (
            "has no @easting@northing@",
            folders(lambda s: _image(s / "queries" / "plain.png")),
        ),
        "pnv-listed-image-missing": (
            "listed image(s) not under",
            pnv(lambda s: _csv(s / "query.txt", "q/nope.png\n")),
        ),
        "pnv-npz-without-utmq": (
            "no 'utmQ' array",
            pnv(npz=lambda p: np.savez(p, utmDb=np.zeros((3, 2)))),
        ),
        "pnv-npz-wrong-count": (
            "expected 3 × 2",
            pnv(npz=lambda p: np.savez(p, utmDb=np.zeros((2, 2)), utmQ=np.zeros((1, 2)))),
        ),
        "pnv-npz-junk": ("not a readable .npz", pnv(npz=lambda p: p.write_bytes(b"junk"))),
        "msls-no-postprocessed": (
            "postprocessed.csv: not found",
            msls(lambda c: (c / "query" / "postprocessed.csv").unlink()),
        ),
        "msls-easting-text": (
            "easting and northing must be numbers",
            msls(
                lambda c: _csv(
                    c / "query" / "postprocessed.csv", "key,easting,northing\nquery0,x,2\n"
                )
            ),  # fmt: skip
        ),
        "msls-image-missing": (
            "not in",
            msls(lambda c: (c / "database" / "images" / "database0.jpg").unlink()),
        ),
        "pitts-not-a-dbstruct": (
            "not a Pittsburgh / Tokyo dbStruct",
            pitts(lambda st: st.pop("utmQ")),
        ),
        "pitts-image-missing": (
            "image(s) not under",
            pitts(lambda st: st.update(qImageFns=np.array(["q/9.png"], dtype=object))),
        ),
        "aligned-lengths-differ": ("2 query images for 3", aligned(2)),
        "pair-no-query-images": ("has no images", aligned(0, "pair")),
        "vpr-latitude-out-of-range": ("is not a latitude / longitude", latlon),
    }


LAYOUT_CASES = _layout_cases()


@pytest.mark.parametrize("name", sorted(LAYOUT_CASES))
def test_malformed_field_layout_import_is_one_clear_line(name, cli, tmp_path):
    needle, args_of = LAYOUT_CASES[name]
    src = tmp_path / "src"
    src.mkdir()
    if name == "pair-no-query-images":
        (src / "b").mkdir()
    args = args_of(src)
    out = tmp_path / "ds"
    r = cli("import", *args, "--out", out)
    _assert_one_clear_line(r, name, src, needle, out)
