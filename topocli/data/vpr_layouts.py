"""The field's place-recognition dataset layouts, read into the two-traversal form of
:mod:`topocli.data.place_recognition` (a map traversal → route graph, a query traversal with its
true matches):

- ``folders``: gmberton's layout (deep-visual-geo-localization-benchmark, VPR-methods-evaluation):
  ``ROOT/database`` and ``ROOT/queries`` (or ``ROOT/images/test/…``), UTM in the file names as
  ``@easting@northing@…``; a query matches the database images within 25 m (their default).
- ``pnv``: Patch-NetVLAD's dataset files: two image lists (index, query; paths relative to a
  root) and a ``.npz`` with ``utmDb``, ``utmQ`` and the positive distance ``posDistThr``.
- ``msls``: Mapillary SLS, one city: ``CITY/database`` and ``CITY/query``, each with ``images/``,
  ``postprocessed.csv`` (``key``, ``easting``, ``northing``, …) and ``raw.csv`` (``pano``);
  panoramas left out as the MSLS evaluation leaves them out; 25 m.
- ``pitts``: a Pittsburgh / Tokyo ``dbStruct`` ``.mat`` (``dbImageFns``, ``utmDb``, ``qImageFns``,
  ``utmQ``, ``posDistThr``; scipy.io).
- ``aligned``: two traversals of one route frame by frame (Nordland, Gardens Point): query i
  matches map image i, within ±k frames.
- ``pair``: two folders with no ground truth at all: predictions only, no metrics.

Positions are metres (UTM easting / northing) everywhere; where a source gives latitude and
longitude (``positions_from_latlon``) they are converted once, to the UTM zone of the first
point, and the radius is recorded in the dataset.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from topocli.core.errors import InputError
from topocli.data.place_recognition import (
    QueryTraversal,
    list_images,
    matches_within,
    positions_from_names,
    widen,
    write_place_recognition,
)

DEFAULT_RADIUS_M = 25.0  # the usual positive radius of street-level VPR (Pitts, MSLS, Tokyo)


def _radius(radius_m: float | None, default: float, where: str) -> float:
    r = default if radius_m is None else radius_m
    if not (np.isfinite(r) and r > 0):
        raise InputError(f"{where}: the positive radius must be > 0 metres, got {r}")
    return float(r)


def _write_positioned(
    out: Path,
    name: str,
    layout: str,
    refs: list[Path],
    queries: list[Path],
    r_pos: np.ndarray,
    q_pos: np.ndarray,
    radius: float,
    record: dict[str, Any],
    group: int,
    query_set: str,
    overwrite: bool,
) -> dict[str, Any]:
    matches = matches_within(q_pos, r_pos, radius)
    record = {
        "layout": layout,
        **record,
        "ground_truth": f"positions within {radius:g} m",
        "tolerance": {"metres": radius},
        "references": len(refs),
    }
    return write_place_recognition(
        out, name, record, refs, QueryTraversal(queries, matches, q_pos), group=group,
        map_positions=r_pos, query_set=query_set, recall_radius=radius, overwrite=overwrite,
    )  # fmt: skip


# -- gmberton folders ------------------------------------------------------------------------
def _folder(root: Path, names: tuple[str, ...]) -> Path:
    for sub in ("", "images/test/", "test/"):
        for n in names:
            if (root / f"{sub}{n}").is_dir():
                return root / f"{sub}{n}"
    raise InputError(
        f"{root}: no {' or '.join(names)} folder (the gmberton layout: ROOT/database and "
        "ROOT/queries, or ROOT/images/test/…)"
    )


def import_folders(
    root: Path, out: Path, name: str, radius_m: float | None = None, group: int = 1,
    query_set: str = "test", overwrite: bool = False,
) -> dict[str, Any]:  # fmt: skip
    db_dir, q_dir = _folder(root, ("database",)), _folder(root, ("queries", "query"))
    refs, queries = list_images(db_dir, "database"), list_images(q_dir, "query")
    radius = _radius(radius_m, DEFAULT_RADIUS_M, str(root))
    return _write_positioned(
        out, name, "folders", refs, queries, positions_from_names(refs),
        positions_from_names(queries), radius,
        {"reference": str(db_dir), "query": str(q_dir)}, group, query_set, overwrite,
    )  # fmt: skip


# -- Patch-NetVLAD dataset files -------------------------------------------------------------
def _image_list(path: Path, root: Path, what: str) -> list[Path]:
    if not path.is_file():
        raise InputError(f"{path}: {what} image list not found")
    lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    if not lines:
        raise InputError(f"{path}: the {what} image list is empty")
    images = [root / ln for ln in lines]
    missing = [p for p in images if not p.is_file()]
    if missing:
        raise InputError(
            f"{path}: {len(missing)} listed image(s) not under {root}, e.g. {missing[0].name}"
        )
    return images


def import_pnv(
    root: Path, index: Path, query: Path, gt: Path, out: Path, name: str,
    radius_m: float | None = None, group: int = 1, query_set: str = "test",
    overwrite: bool = False,
) -> dict[str, Any]:  # fmt: skip
    refs = _image_list(index, root, "index")
    queries = _image_list(query, root, "query")
    if not gt.is_file():
        raise InputError(f"{gt}: ground-truth file not found")
    try:
        with np.load(gt, allow_pickle=False) as z:
            data = {k: np.asarray(z[k]) for k in z.files}
    except (OSError, ValueError) as exc:
        raise InputError(f"{gt}: not a readable .npz ({exc})") from None
    for key in ("utmDb", "utmQ"):
        if key not in data:
            raise InputError(f"{gt}: no '{key}' array (Patch-NetVLAD's utmDb, utmQ, posDistThr)")
    r_pos, q_pos = (
        _utm(data["utmDb"], len(refs), gt, "utmDb"),
        _utm(data["utmQ"], len(queries), gt, "utmQ"),
    )
    thr = float(data["posDistThr"]) if "posDistThr" in data else DEFAULT_RADIUS_M
    radius = _radius(radius_m, thr, str(gt))
    record = {"root": str(root), "index": str(index), "query": str(query), "gt": str(gt)}
    return _write_positioned(
        out, name, "pnv", refs, queries, r_pos, q_pos, radius, record, group, query_set, overwrite
    )


def _utm(arr: np.ndarray, n: int, path: Path, what: str) -> np.ndarray:
    a = np.asarray(arr, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] < 2 or len(a) != n:
        raise InputError(
            f"{path}: {what} has shape {a.shape}, expected {n} × 2 (easting, northing)"
        )
    if not np.isfinite(a[:, :2]).all():
        raise InputError(f"{path}: {what} has a non-finite position")
    return np.concatenate([a[:, :2], np.zeros((n, 1))], axis=1)


# -- Mapillary SLS ---------------------------------------------------------------------------
def _msls_side(city: Path, side: str, panoramas: bool) -> tuple[list[Path], np.ndarray]:
    import csv

    d = city / side
    post = d / "postprocessed.csv"
    if not post.is_file():
        raise InputError(f"{post}: not found (the MSLS layout: CITY/{side}/postprocessed.csv)")
    with open(post, newline="") as fh:
        rows = list(csv.DictReader(fh))
    need = {"key", "easting", "northing"}
    if not rows or not need <= set(rows[0]):
        raise InputError(f"{post}: needs columns key, easting, northing")
    pano = {}
    raw = d / "raw.csv"
    if raw.is_file() and not panoramas:
        with open(raw, newline="") as fh:
            pano = {r["key"]: str(r.get("pano", "")).lower() == "true" for r in csv.DictReader(fh)}
    images, pos = [], []
    for lineno, r in enumerate(rows, start=2):
        if pano.get(r["key"]):
            continue
        img = d / "images" / f"{r['key']}.jpg"
        if not img.is_file():
            raise InputError(f"{post}:{lineno}: image {img.name} not in {d / 'images'}")
        try:
            pos.append([float(r["easting"]), float(r["northing"]), 0.0])
        except ValueError:
            raise InputError(f"{post}:{lineno}: easting and northing must be numbers") from None
        images.append(img)
    if not images:
        raise InputError(f"{post}: no images left (all panoramas?)")
    return images, np.array(pos)


def import_msls(
    root: Path, city: str, out: Path, name: str, radius_m: float | None = None,
    panoramas: bool = False, group: int = 1, query_set: str = "test", overwrite: bool = False,
) -> dict[str, Any]:  # fmt: skip
    found = [root / sub / city for sub in ("", "train_val", "test") if (root / sub / city).is_dir()]
    if not found:
        raise InputError(f"{root}: no city {city!r} (looked in ROOT, ROOT/train_val, ROOT/test)")
    c = found[0]
    refs, r_pos = _msls_side(c, "database", panoramas)
    queries, q_pos = _msls_side(c, "query", panoramas)
    radius = _radius(radius_m, DEFAULT_RADIUS_M, str(c))
    record = {"city": str(c), "panoramas": panoramas}
    return _write_positioned(
        out, name, "msls", refs, queries, r_pos, q_pos, radius, record, group, query_set, overwrite
    )


# -- Pittsburgh / Tokyo dbStruct ------------------------------------------------------------
def _names(value) -> list[str]:
    out = []
    for v in np.atleast_1d(value).ravel():
        while isinstance(v, np.ndarray):
            v = v.ravel()[0] if v.size else ""
        out.append(str(v))
    return out


def import_pitts(
    mat: Path, db_root: Path, out: Path, name: str, query_root: Path | None = None,
    radius_m: float | None = None, group: int = 1, query_set: str = "test",
    overwrite: bool = False,
) -> dict[str, Any]:  # fmt: skip
    from scipy.io import loadmat

    if not mat.is_file():
        raise InputError(f"{mat}: not found")
    try:
        s = loadmat(str(mat), struct_as_record=False, squeeze_me=True)["dbStruct"]
        db_fns, q_fns = _names(s.dbImageFns), _names(s.qImageFns)
        utm_db, utm_q = np.asarray(s.utmDb, float), np.asarray(s.utmQ, float)
    except (KeyError, AttributeError, ValueError, TypeError, NotImplementedError) as exc:
        raise InputError(
            f"{mat}: not a Pittsburgh / Tokyo dbStruct (needs dbImageFns, utmDb, qImageFns, utmQ; "
            f"{type(exc).__name__}: {exc})"
        ) from None
    utm_db = utm_db.T if utm_db.shape[0] == 2 else utm_db  # MATLAB stores 2 × N
    utm_q = utm_q.T if utm_q.shape[0] == 2 else utm_q
    query_root = query_root or db_root
    refs, queries = [db_root / f for f in db_fns], [query_root / f for f in q_fns]
    for what, paths, root in (("database", refs, db_root), ("query", queries, query_root)):
        missing = [p for p in paths if not p.is_file()]
        if missing:
            raise InputError(
                f"{mat}: {len(missing)} {what} image(s) not under {root}, e.g. {missing[0]}"
            )
    thr = float(getattr(s, "posDistThr", DEFAULT_RADIUS_M))
    radius = _radius(radius_m, thr, str(mat))
    record = {"mat": str(mat), "db_root": str(db_root), "query_root": str(query_root),
              "which_set": str(getattr(s, "whichSet", ""))}  # fmt: skip
    return _write_positioned(
        out, name, "pitts", refs, queries, _utm(utm_db, len(refs), mat, "utmDb"),
        _utm(utm_q, len(queries), mat, "utmQ"), radius, record, group, query_set, overwrite,
    )  # fmt: skip


# -- aligned traversals and unlabelled pairs ------------------------------------------------
def import_aligned(
    ref_dir: Path, query_dir: Path, out: Path, name: str, tolerance_frames: int = 0,
    group: int = 1, query_set: str = "test", overwrite: bool = False,
) -> dict[str, Any]:  # fmt: skip
    if tolerance_frames < 0:
        raise InputError("--tolerance-frames must be >= 0")
    refs, queries = list_images(ref_dir, "reference"), list_images(query_dir, "query")
    if len(refs) != len(queries):
        raise InputError(
            f"{query_dir}: {len(queries)} query images for {len(refs)} in {ref_dir}; aligned "
            "traversals have one query per reference frame"
        )
    matches = widen([{i} for i in range(len(queries))], tolerance_frames, len(refs))
    record = {
        "layout": "aligned",
        "reference": str(ref_dir),
        "query": str(query_dir),
        "ground_truth": f"frame i matches frame i (±{tolerance_frames})",
        "tolerance": {"frames": tolerance_frames},
        "references": len(refs),
    }
    return write_place_recognition(
        out, name, record, refs, QueryTraversal(queries, matches), group=group,
        query_set=query_set, recall_radius=None, overwrite=overwrite,
    )  # fmt: skip


def import_pair(
    ref_dir: Path, query_dir: Path, out: Path, name: str, group: int = 1,
    query_set: str = "test", overwrite: bool = False,
) -> dict[str, Any]:  # fmt: skip
    refs, queries = list_images(ref_dir, "reference"), list_images(query_dir, "query")
    record = {
        "layout": "pair",
        "reference": str(ref_dir),
        "query": str(query_dir),
        "ground_truth": "none (predictions only)",
        "tolerance": {},
        "references": len(refs),
        "unlabelled": True,
    }
    return write_place_recognition(
        out, name, record, refs, QueryTraversal(queries, [set() for _ in queries]), group=group,
        query_set=query_set, recall_radius=None, overwrite=overwrite,
    )  # fmt: skip
