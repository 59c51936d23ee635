"""The field's dataset layouts (topocli.data.vpr_layouts): gmberton folders, Patch-NetVLAD's
dataset files, Mapillary SLS, Pittsburgh's dbStruct, aligned traversals and unlabelled pairs,
each read into a dataset whose true matches are checked against distances computed here;
latitude / longitude converted to metres; images of several sizes accepted (and run by the
training-free backends); malformed inputs one line each."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import write_image

from topocli.data.native import load_dataset

E0, N0 = 584000.0, 4477000.0  # a UTM origin (Pittsburgh)


def _img(path, size=(24, 24)):
    """A random colour image of ``size`` (H, W), pixels from the file's name."""
    import zlib

    rng = np.random.default_rng(zlib.crc32(path.name.encode()))
    return write_image(path, rng.integers(0, 256, (*size, 3), dtype=np.uint8))


# database along a line every 10 m, queries 3 m off it (and one far away)
DB = [(E0 + 10.0 * k, N0) for k in range(8)]
QS = [(E0 + 4.0, N0 + 3.0), (E0 + 31.0, N0 - 3.0), (E0 + 69.0, N0 + 3.0), (E0 + 500.0, N0)]


def _truth(radius):
    db, qs = np.array(DB), np.array(QS)
    d = np.linalg.norm(qs[:, None] - db[None], axis=2)
    return [set(np.flatnonzero(row <= radius).tolist()) for row in d]


def _matches(out):
    ds = load_dataset(out)
    seq = ds.environments["env-000"].sequences[0]
    return ds, [set(m) for m in seq.matches]


def test_gmberton_folders_with_utm_names_and_the_25_m_default(cli, tmp_path):
    root = tmp_path / "src"
    for k, (e, n) in enumerate(DB):  # two sizes in one set: accepted and recorded
        _img(
            root / "images/test/database" / f"@{e:.2f}@{n:.2f}@db{k}.jpg", (24, 32 if k % 2 else 24)
        )
    for k, (e, n) in enumerate(QS):
        _img(root / "images/test/queries" / f"@{e:.2f}@{n:.2f}@q{k}.jpg")
    r = cli("import", "folders", root, "--out", tmp_path / "ds")
    assert r.code == 0, r.err
    ds, got = _matches(tmp_path / "ds")
    assert got == _truth(25.0) and got[-1] == set()
    assert ds.recall_radius_m == 25.0 and ds.ground_truth["tolerance"] == {"metres": 25.0}
    assert ds.meta["import"]["image_sizes"] == {"24x24": 8, "32x24": 4}
    r = cli("import", "folders", root, "--radius-m", "5", "--out", tmp_path / "ds5")
    assert _matches(tmp_path / "ds5")[1] == _truth(5.0)


def test_patchnetvlad_dataset_files(cli, tmp_path):
    root = tmp_path / "root"
    db = [_img(root / "db" / f"{k}.png").relative_to(root) for k in range(len(DB))]
    qs = [_img(root / "q" / f"{k}.png").relative_to(root) for k in range(len(QS))]
    (tmp_path / "index.txt").write_text("\n".join(map(str, db)) + "\n")
    (tmp_path / "query.txt").write_text("\n".join(map(str, qs)) + "\n")
    np.savez(tmp_path / "gt.npz", utmDb=np.array(DB), utmQ=np.array(QS), posDistThr=12)
    args = ["--root", root, "--index", tmp_path / "index.txt", "--query", tmp_path / "query.txt"]
    r = cli("import", "pnv", *args, "--gt", tmp_path / "gt.npz", "--out", tmp_path / "ds")
    assert r.code == 0, r.err
    ds, got = _matches(tmp_path / "ds")
    assert got == _truth(12.0) and ds.recall_radius_m == 12.0  # posDistThr is the radius
    np.savez(tmp_path / "bad.npz", utmDb=np.array(DB))
    r = cli("import", "pnv", *args, "--gt", tmp_path / "bad.npz", "--out", tmp_path / "x")
    assert r.code == 2 and "bad.npz: no 'utmQ' array" in r.err and "Traceback" not in r.err
    np.savez(tmp_path / "short.npz", utmDb=np.array(DB[:3]), utmQ=np.array(QS))
    r = cli("import", "pnv", *args, "--gt", tmp_path / "short.npz", "--out", tmp_path / "x")
    assert r.code == 2 and "utmDb has shape (3, 2), expected 8 × 2" in r.err
    assert not (tmp_path / "x").exists()


def test_mapillary_sls_city_leaves_panoramas_out(cli, tmp_path):
    city = tmp_path / "msls" / "train_val" / "cph"
    for side, pts in (("database", DB), ("query", QS)):
        d = city / side
        rows, raw = ["key,easting,northing,night"], ["key,lon,lat,ca,captured_at,pano"]
        for k, (e, n) in enumerate(pts):
            _img(d / "images" / f"{side}{k}.jpg")
            rows.append(f"{side}{k},{e},{n},False")
            raw.append(
                f"{side}{k},12.5,55.6,0,0,{'True' if side == 'database' and k == 3 else 'False'}"
            )
        (d / "postprocessed.csv").write_text("\n".join(rows) + "\n")
        (d / "raw.csv").write_text("\n".join(raw) + "\n")
    r = cli("import", "msls", tmp_path / "msls", "--city", "cph", "--out", tmp_path / "ds")
    assert r.code == 0, r.err
    ds, got = _matches(tmp_path / "ds")
    keep = [k for k in range(len(DB)) if k != 3]  # database image 3 is a panorama
    want = [{keep.index(j) for j in m if j != 3} for m in _truth(25.0)]
    assert got == want and ds.environments["env-000"].graph.n_micro == len(keep)
    r = cli("import", "msls", tmp_path / "msls", "--city", "nowhere", "--out", tmp_path / "x")
    assert r.code == 2 and "no city 'nowhere'" in r.err


def test_pittsburgh_dbstruct(cli, tmp_path):
    from scipy.io import savemat

    root = tmp_path / "pitts"
    db = [str(_img(root / "db" / f"{k:03d}.jpg").relative_to(root)) for k in range(len(DB))]
    qs = [
        str(_img(root / "queries_real" / f"{k:03d}.jpg").relative_to(root)) for k in range(len(QS))
    ]
    s = {"whichSet": "test", "dbImageFns": np.array(db, dtype=object),
         "utmDb": np.array(DB).T, "qImageFns": np.array(qs, dtype=object),
         "utmQ": np.array(QS).T, "numImages": len(db), "numQueries": len(qs),
         "posDistThr": 25, "posDistSqThr": 625, "nonTrivPosDistSqThr": 100}  # fmt: skip
    savemat(str(tmp_path / "pitts30k_test.mat"), {"dbStruct": s})
    r = cli("import", "pitts", "--mat", tmp_path / "pitts30k_test.mat", "--root", root,
            "--out", tmp_path / "ds")  # fmt: skip
    assert r.code == 0, r.err
    ds, got = _matches(tmp_path / "ds")
    assert got == _truth(25.0) and ds.meta["import"]["which_set"] == "test"
    savemat(str(tmp_path / "other.mat"), {"x": 1})
    r = cli(
        "import", "pitts", "--mat", tmp_path / "other.mat", "--root", root, "--out", tmp_path / "x"
    )
    assert r.code == 2 and "other.mat: not a Pittsburgh / Tokyo dbStruct" in r.err


def test_aligned_traversals_and_their_frame_tolerance(cli, tmp_path):
    for k in range(6):
        _img(tmp_path / "day" / f"{k}.png")
        _img(tmp_path / "night" / f"{k}.png")
    r = cli("import", "aligned", "--map", tmp_path / "day", "--query", tmp_path / "night",
            "--tolerance-frames", "1", "--out", tmp_path / "ds")  # fmt: skip
    assert r.code == 0, r.err
    ds, got = _matches(tmp_path / "ds")
    assert got == [{j for j in (i - 1, i, i + 1) if 0 <= j < 6} for i in range(6)]
    assert ds.ground_truth["tolerance"] == {"frames": 1}
    (tmp_path / "night" / "5.png").unlink()
    r = cli("import", "aligned", "--map", tmp_path / "day", "--query", tmp_path / "night",
            "--out", tmp_path / "x")  # fmt: skip
    assert r.code == 2 and "5 query images for 6" in r.err


def test_latitude_longitude_positions_are_converted_to_metres(cli, tmp_path):
    import utm

    from topocli.data.place_recognition import positions_from_latlon

    lat = np.array([55.6761, 55.6761 + 10 / 111_320, 55.6761])  # 10 m north, then back
    lon = np.array([12.5683, 12.5683, 12.5683 + 10 / (111_320 * np.cos(np.radians(55.6761)))])
    p = positions_from_latlon(lat, lon, "here")
    assert np.linalg.norm(p[1] - p[0]) == pytest.approx(10.0, rel=0.01)
    assert np.linalg.norm(p[2] - p[0]) == pytest.approx(10.0, rel=0.01)
    assert p[0, 0] == pytest.approx(utm.from_latlon(lat[0], lon[0])[0])
    for k in range(3):
        _img(tmp_path / "ref" / f"r{k}.png")
    _img(tmp_path / "query" / "q0.png")
    (tmp_path / "ref.csv").write_text(
        "image,lat,lon\n" + "".join(f"r{k}.png,{lat[k]},{lon[k]}\n" for k in range(3))
    )
    (tmp_path / "q.csv").write_text(f"image,lat,lon\nq0.png,{lat[0] + 4 / 111_320},{lon[0]}\n")
    r = cli("import", "vpr", "--map", tmp_path / "ref", "--query", tmp_path / "query",
            "--map-positions", tmp_path / "ref.csv", "--query-positions", tmp_path / "q.csv",
            "--radius-m", "7", "--out", tmp_path / "ds")  # fmt: skip
    assert r.code == 0, r.err
    assert _matches(tmp_path / "ds")[1] == [{0, 1}]  # 4 m and 6 m away; the third 10.8 m
    (tmp_path / "bad.csv").write_text("image,lat,lon\nq0.png,95,12\n")
    r = cli("import", "vpr", "--map", tmp_path / "ref", "--query", tmp_path / "query",
            "--map-positions", tmp_path / "ref.csv", "--query-positions", tmp_path / "bad.csv",
            "--radius-m", "7", "--out", tmp_path / "x")  # fmt: skip
    assert r.code == 2 and "bad.csv: position 0 is not a latitude / longitude" in r.err


def test_mixed_sizes_run_and_unlabelled_pairs_give_predictions_only(cli, tmp_path):
    """A set of two image sizes runs through the training-free backends; a pair of unlabelled
    folders gives every query a prediction and no metric."""
    for k in range(6):
        _img(tmp_path / "ref" / f"{k}.png", (48, 64) if k % 2 else (60, 80))
        _img(tmp_path / "query" / f"{k}.png", (48, 64) if k % 3 else (64, 64))
    r = cli("import", "aligned", "--map", tmp_path / "ref", "--query", tmp_path / "query",
            "--out", tmp_path / "al")  # fmt: skip
    assert r.code == 0, r.err
    backends = "sad,hog,mlf:map,netvlad:kmeans,patchnetvlad:5"
    r = cli("compare", tmp_path / "al", "--backends", backends, "--out", tmp_path / "res")
    assert r.code == 0, r.err
    doc = json.loads((tmp_path / "res" / "results.json").read_text())
    assert [b.get("status", "ok") for b in doc["backends"]] == ["ok"] * 5, doc["backends"]
    r = cli("import", "pair", "--map", tmp_path / "ref", "--query", tmp_path / "query",
            "--out", tmp_path / "pair")  # fmt: skip
    assert r.code == 0, r.err
    ds = load_dataset(tmp_path / "pair")
    assert ds.meta["import"]["unlabelled"] is True
    r = cli("localize", "--backend", "netvlad:kmeans", tmp_path / "pair", "--out", tmp_path / "p")
    assert r.code == 0, r.err
    rows = (tmp_path / "p").rglob("predictions*.csv")
    assert any(len(p.read_text().splitlines()) == 1 + 6 for p in rows)
