"""``topocli import vpr`` and ``topocli import loops``: the layouts of place-recognition data.

- **Two traversals** (VPR-Bench, Nordland, Gardens Point, Pittsburgh-style): a reference folder
  and a query folder of images (natural filename order), with ground truth as a per-query list
  of matching reference indices (VPR-Bench's ``ground_truth_new.npy``: rows ``[query index,
  [reference indices]]``), or a Q × R 0/1 matrix (``.npy``), or a CSV of pairs, or positions
  (a CSV per folder, or UTM in the file names as ``@easting@northing@``) with a radius.
- **One traversal with loop closures**: a frame folder and a square same-place matrix (``.npy``
  or an image whose non-zero pixels mark pairs); the first visit to each place becomes the
  map, every later revisit a query.

The map traversal becomes the graph: consecutive reference images grouped ``group`` at a time
into macro nodes (kind ``keyframe``, one micro node per image), ``odometry`` edges between
consecutive ones (metres where positions are known, else frames). Each query keeps every true
match as a set (``gt_matches`` in frames.csv) for place-recognition Recall@N, plus a single
``gt_micro``/``gt_macro`` (the match closest to the query, or the middle one) for MNA and OHA.
Queries without any true match are kept and marked, so that both denominators peers use can be
reported (docs/metrics.md). ``.npy`` files holding Python objects are read by a restricted
unpickler that admits numpy arrays and nothing else (never a general pickle load).
"""

from __future__ import annotations

import logging
import pickle
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from topocli.core.errors import InputError
from topocli.core.images import image_sizes
from topocli.core.storage import atomic_directory, csv_rows
from topocli.data.importers import copy_image
from topocli.data.native import DatasetWriter
from topocli.graph.io import save_graph
from topocli.graph.model import Edge, MacroNode, MicroNode, TopoGraph

IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".ppm", ".tif", ".tiff", ".webp"})
_UTM = re.compile(r"@(-?\d+(?:\.\d+)?)@(-?\d+(?:\.\d+)?)@")


def list_images(folder: Path, what: str) -> list[Path]:
    """Image files directly in ``folder``, in natural filename order (img2 before img10)."""
    from natsort import natsorted

    if not folder.is_dir():
        raise InputError(f"{folder}: {what} folder not found")
    files = natsorted(
        (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
        key=lambda p: p.name,
    )
    if not files:
        raise InputError(
            f"{folder}: {what} folder has no images ({', '.join(sorted(IMAGE_SUFFIXES))})"
        )
    return files


# -- safe .npy -------------------------------------------------------------------------------
_NUMPY_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
}


class _NumpyOnlyUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) in _NUMPY_GLOBALS:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}")


def load_npy(path: Path) -> np.ndarray:
    """A ``.npy`` array; object arrays (VPR-Bench's ground truth) through a restricted unpickler
    that rebuilds numpy arrays, numbers and lists only."""
    from numpy.lib import format as npformat

    if not path.is_file():
        raise InputError(f"{path}: not found")
    try:
        with open(path, "rb") as fh:
            version = npformat.read_magic(fh)
            read_header = (
                npformat.read_array_header_1_0
                if version == (1, 0)
                else npformat.read_array_header_2_0
            )
            _, _, dtype = read_header(fh)
            if not dtype.hasobject:
                return np.load(path, allow_pickle=False)
            arr = _NumpyOnlyUnpickler(fh, encoding="latin1").load()
    except (ValueError, OSError, EOFError, pickle.UnpicklingError) as exc:
        raise InputError(f"{path}: not a readable .npy array ({exc})") from None
    if not isinstance(arr, np.ndarray):
        raise InputError(f"{path}: holds a {type(arr).__name__}, not an array")
    return arr


# -- ground truth ----------------------------------------------------------------------------
def _index(value: Any, n: int, where: str, what: str) -> int:
    try:
        i = int(value)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {what} index {value!r} is not an integer") from None
    if not (0 <= i < n):
        raise InputError(f"{where}: {what} index {i} is past the end ({n} {what} images)")
    return i


def matches_from_npy(path: Path, n_query: int, n_ref: int) -> list[set[int]]:
    """VPR-Bench rows ``[query index, [reference indices]]``, or a Q × R 0/1 matrix."""
    arr = load_npy(path)
    out: list[set[int]] = [set() for _ in range(n_query)]
    if arr.dtype != object and arr.ndim == 2 and arr.shape != (n_query, 2):
        if arr.shape != (n_query, n_ref):
            raise InputError(
                f"{path}: a {arr.shape[0]} × {arr.shape[1]} matrix, but there are {n_query} "
                f"queries and {n_ref} references"
            )
        for q, r in zip(*np.nonzero(_nonzero(arr, path, "the match matrix")), strict=True):
            out[int(q)].add(int(r))
        return out
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InputError(
            f"{path}: expected rows [query index, [reference indices]] (an N × 2 array) or a "
            f"{n_query} × {n_ref} matrix, got shape {arr.shape}"
        )
    seen = set()
    for k, (q, refs) in enumerate(arr):
        where = f"{path}: row {k}"
        qi = _index(q, n_query, where, "query")
        if qi in seen:
            raise InputError(f"{where}: query {qi} appears twice")
        seen.add(qi)
        for r in np.atleast_1d(np.asarray(refs, dtype=object)).ravel():
            out[qi].add(_index(r, n_ref, where, "reference"))
    return out


def matches_from_pairs(path: Path, queries: list[Path], refs: list[Path]) -> list[set[int]]:
    """A CSV with columns ``query,ref``: indices, or file names inside the two folders."""
    if not path.is_file():
        raise InputError(f"{path}: not found")
    qname = {p.name: k for k, p in enumerate(queries)}
    rname = {p.name: k for k, p in enumerate(refs)}
    out: list[set[int]] = [set() for _ in queries]
    names, rows = csv_rows(path, (), ("query", "ref"), InputError, "pairs CSV")
    if not {"query", "ref"} <= set(names):
        raise InputError(f"{path}: needs a header with columns 'query' and 'ref'")
    for lineno, row in enumerate(rows, start=2):
        where = f"{path}:{lineno}"
        q = qname.get(row["query"])
        q = q if q is not None else _index(row["query"], len(queries), where, "query")
        r = rname.get(row["ref"])
        r = r if r is not None else _index(row["ref"], len(refs), where, "reference")
        out[q].add(r)
    return out


def positions_from_csv(path: Path, images: list[Path]) -> np.ndarray:
    """N × 3 positions from a CSV with ``image`` (file name or index) and ``x, y`` (metres, e.g.
    UTM easting/northing) and optional ``z``, or ``lat, lon`` (WGS84 degrees, converted once to
    UTM metres: :func:`positions_from_latlon`); every image needs one."""
    if not path.is_file():
        raise InputError(f"{path}: not found")
    names = {p.name: k for k, p in enumerate(images)}
    pos = np.full((len(images), 3), np.nan)
    cols, rows = csv_rows(
        path, (), ("image", "x", "y", "z", "lat", "lon"), InputError, "positions CSV"
    )
    latlon = {"lat", "lon"} <= set(cols) and not {"x", "y"} <= set(cols)
    if not ({"image", "x", "y"} <= set(cols) or latlon and "image" in cols):
        raise InputError(
            f"{path}: needs a header with columns 'image', 'x', 'y' [, 'z'] or 'image', 'lat', 'lon'"
        )
    keys = ("lat", "lon") if latlon else ("x", "y")
    for lineno, row in enumerate(rows, start=2):
        where = f"{path}:{lineno}"
        k = names.get(row["image"])
        k = k if k is not None else _index(row["image"], len(images), where, "image")
        try:
            pos[k] = [float(row[keys[0]]), float(row[keys[1]]), float(row.get("z") or 0.0)]
        except ValueError:
            raise InputError(f"{where}: {', '.join(keys)} must be numbers") from None
    missing = np.flatnonzero(~np.isfinite(pos).all(axis=1))
    if len(missing):
        raise InputError(
            f"{path}: no position for {images[missing[0]].name} ({len(missing)} images)"
        )
    if latlon:
        return positions_from_latlon(pos[:, 0], pos[:, 1], str(path))
    return pos


def positions_from_latlon(lat: np.ndarray, lon: np.ndarray, where: str) -> np.ndarray:
    """N × 3 UTM metres (easting, northing, 0) of WGS84 latitudes / longitudes, all in the zone
    of the first point (a route spans one zone; distances stay metric across its edge)."""
    import utm

    lat, lon = np.asarray(lat, float), np.asarray(lon, float)
    bad = ~(np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= 84) & (np.abs(lon) <= 180))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise InputError(
            f"{where}: position {k} is not a latitude / longitude ({lat[k]}, {lon[k]})"
        )
    _, _, zone, letter = utm.from_latlon(float(lat[0]), float(lon[0]))
    e, n, _, _ = utm.from_latlon(lat, lon, force_zone_number=zone, force_zone_letter=letter)
    return np.stack([e, n, np.zeros_like(e)], axis=1)


def positions_from_names(images: list[Path]) -> np.ndarray:
    """UTM easting/northing from names like ``@0584057.92@4477338.36@...`` (the Pittsburgh /
    Tokyo / deep-visual-geo-localization-benchmark convention)."""
    pos = np.zeros((len(images), 3))
    for k, p in enumerate(images):
        m = _UTM.search(p.name)
        if m is None:
            raise InputError(f"{p}: file name has no @easting@northing@ UTM fields")
        pos[k, :2] = float(m.group(1)), float(m.group(2))
    return pos


def matches_within(q_pos: np.ndarray, r_pos: np.ndarray, radius: float) -> list[set[int]]:
    from scipy.spatial import cKDTree

    tree = cKDTree(r_pos[:, :2])
    return [set(map(int, tree.query_ball_point(p[:2], radius))) for p in q_pos]


def widen(matches: list[set[int]], frames: int, n_ref: int) -> list[set[int]]:
    """Every match extended by ±``frames`` reference indices (VPR-Bench-style frame tolerance)."""
    if frames <= 0:
        return matches
    return [
        {j for i in m for j in range(max(0, i - frames), min(n_ref, i + frames + 1))}
        for m in matches
    ]


# -- the route graph -------------------------------------------------------------------------
def _headings(pos: np.ndarray) -> np.ndarray:
    """Direction of travel at each image (central differences), 0 where not moving."""
    if len(pos) < 2:
        return np.zeros(len(pos))
    d = np.gradient(pos[:, :2], axis=0)
    return np.where(np.linalg.norm(d, axis=1) > 0, np.arctan2(d[:, 1], d[:, 0]), 0.0)


def route_graph(
    images: list[Path],
    gdir: Path,
    group: int,
    segments: list[int] | None = None,
    positions: np.ndarray | None = None,
    extra_edges: list[tuple[int, int]] | None = None,
    source: str = "<import>",
) -> TopoGraph:
    """Macro nodes of ``group`` consecutive images (never across a ``segments`` break: the
    image index where a new stretch of the route starts), odometry edges between consecutive
    macro nodes of a stretch, plus ``extra_edges`` given as image-index pairs. Images are copied
    into ``gdir/images``; micro node k is image k."""
    n = len(images)
    starts = sorted({0, *(segments or [])})
    macro_of = np.zeros(n, dtype=np.int64)
    m, edges = -1, {}
    for s, s_end in zip(starts, [*starts[1:], n], strict=True):
        first = m + 1
        for k in range(s, s_end):
            if (k - s) % group == 0:
                m += 1
            macro_of[k] = m
        for a in range(first, m):
            edges[(a, a + 1)] = None
    for i, j in extra_edges or []:
        a, b = sorted((int(macro_of[i]), int(macro_of[j])))
        if a != b:
            edges.setdefault((a, b), None)
    yaw = _headings(positions) if positions is not None else np.zeros(n)
    macros = []
    for i in range(m + 1):
        members = np.flatnonzero(macro_of == i)
        centre = (
            positions[members].mean(axis=0)
            if positions is not None
            else np.array([float(members.mean()), 0.0, 0.0])
        )
        views = [
            MicroNode(
                id=int(k),
                macro=i,
                yaw=float(yaw[k]),
                image="images/" + copy_image(images[k], gdir / "images", f"{k:06d}"),
            )
            for k in members
        ]
        macros.append(
            MacroNode(id=i, position=tuple(float(v) for v in centre), kind="keyframe", views=views)
        )
    pos = np.array([mm.position for mm in macros])
    out_edges = [
        Edge(a, b, float(np.linalg.norm(pos[a] - pos[b])), kind="odometry")
        for a, b in sorted(edges)
    ]
    meta = {
        "builder": "route",
        "group": group,
        "units": "metres" if positions is not None else "frames (positions are image indices)",
    }
    graph = TopoGraph(macros, out_edges, meta=meta, root=gdir, source=source)
    save_graph(graph, gdir)
    return graph


# -- writing ---------------------------------------------------------------------------------
@dataclass
class QueryTraversal:
    images: list[Path]
    matches: list[set[int]]  # true map images per query (micro ids)
    positions: np.ndarray | None = None


def representative(matches: set[int], q_pos=None, r_pos=None) -> int:
    """The match a single-label metric uses: the nearest one where positions are known, else
    the middle of the sorted set."""
    ids = sorted(matches)
    if q_pos is not None and r_pos is not None:
        return ids[int(np.argmin(np.linalg.norm(r_pos[ids, :2] - q_pos[:2], axis=1)))]
    return ids[len(ids) // 2]


def write_place_recognition(
    out: Path,
    name: str,
    record: dict[str, Any],
    map_images: list[Path],
    query: QueryTraversal,
    group: int = 1,
    map_positions: np.ndarray | None = None,
    segments: list[int] | None = None,
    extra_edges: list[tuple[int, int]] | None = None,
    query_set: str = "test",
    recall_radius: float | None = 1.0,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Write the dataset: one environment (the map traversal's graph) and one query sequence."""
    if group < 1:
        raise InputError("--group must be >= 1")
    env, seq = "env-000", "seq-000"
    no_match = sum(1 for m in query.matches if not m)
    # every image must decode; several sizes are fine (each backend resizes to its input
    # policy), and said in the record
    sizes = image_sizes([*map_images, *query.images])
    record = {**record, "group": group, "queries": len(query.images), "no_match_queries": no_match}
    if len(sizes) > 1:
        record["image_sizes"] = {f"{w}x{h}": n for (h, w), n in sorted(sizes.items())}
    with atomic_directory(out, overwrite=overwrite, command="import") as tmp:
        writer = DatasetWriter(tmp, name, recall_radius_m=recall_radius)
        gdir = writer.env_dir(env) / "graph"
        graph = route_graph(
            map_images, gdir, group, segments, map_positions, extra_edges, source=str(out)
        )
        writer.add_environment(env)
        sdir = writer.sequence_dir(env, seq)
        rows = []
        for k, img in enumerate(query.images):
            qp = query.positions[k] if query.positions is not None else None
            m = query.matches[k]
            micro = representative(m, qp, map_positions) if m else None
            rows.append(
                {
                    "frame": k,
                    "t": float(k),
                    "x": None if qp is None else float(qp[0]),
                    "y": None if qp is None else float(qp[1]),
                    "z": None if qp is None else float(qp[2]),
                    "yaw": None if qp is None else 0.0,  # headings unknown: position only
                    "rgb": "rgb/" + copy_image(img, sdir / "rgb", f"{k:06d}"),
                    "gt_micro": micro,
                    "gt_macro": None if micro is None else int(graph.macro_of[micro]),
                    "gt_matches": tuple(sorted(m)),
                }
            )
        writer.add_sequence(env, seq, query_set, rows)
        writer.doc["meta"]["import"] = record
        writer.doc["ground_truth"] = {
            "policy": "given-matches",
            "unmatched": "both",
            "tolerance": record.get("tolerance", {}),
        }
        writer.finish(macro_nodes=graph.n_macro, micro_nodes=graph.n_micro)
    return record


def split_loop_closures(same: np.ndarray, min_gap: int) -> tuple[np.ndarray, list[set[int]]]:
    """(is_map per frame, true map frames of each frame) of a single traversal: frame i revisits
    a place when it matches an earlier *map* frame at least ``min_gap`` frames back (closer
    pairs are the same stretch of route, not a loop closure)."""
    n = len(same)
    same = np.asarray(same, dtype=bool)
    same = same | same.T
    is_map = np.ones(n, dtype=bool)
    matches: list[set[int]] = [set() for _ in range(n)]
    for i in range(n):
        end = max(0, i - min_gap + 1)  # frames at least min_gap back
        earlier = np.flatnonzero(same[i, :end] & is_map[:end])
        if len(earlier):
            is_map[i] = False
            matches[i] = set(map(int, earlier))
    return is_map, matches


def read_same_place_matrix(path: Path, n: int) -> np.ndarray:
    """An N × N same-place matrix from ``.npy`` (non-zero = same place) or an image (non-zero
    pixels)."""
    if path.suffix.lower() == ".npy":
        arr = load_npy(path)
    else:
        from topocli.core.images import read_rgb

        if not path.is_file():
            raise InputError(f"{path}: not found")
        try:
            arr = read_rgb(path).max(axis=2)
        except Exception as exc:  # noqa: BLE001 - any decoder failure is bad input
            raise InputError(f"{path}: not a readable image ({exc})") from None
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise InputError(f"{path}: the same-place matrix must be square, got shape {arr.shape}")
    if arr.shape[0] != n:
        raise InputError(f"{path}: a {arr.shape[0]} × {arr.shape[0]} matrix for {n} frames")
    return _nonzero(arr, path, "the same-place matrix")


def _nonzero(arr: np.ndarray, path: Path, what: str) -> np.ndarray:
    """A numeric 0 / non-0 matrix as booleans; NaN, infinities and non-numbers are errors."""
    try:
        vals = np.asarray(arr, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{path}: {what} must be numeric") from None
    bad = np.argwhere(~np.isfinite(vals))
    if len(bad):
        raise InputError(
            f"{path}: {what} has a non-finite value at {tuple(int(i) for i in bad[0])}"
        )
    return vals != 0


def import_vpr(
    ref_dir: Path,
    query_dir: Path,
    out: Path,
    name: str,
    gt: Path | None = None,
    pairs: Path | None = None,
    positions: tuple[Path, Path] | None = None,
    utm_from_names: bool = False,
    radius_m: float | None = None,
    tolerance_frames: int = 0,
    group: int = 1,
    query_set: str = "test",
    recall_radius: float | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """A two-traversal dataset: exactly one of ``gt``, ``pairs``, ``positions`` /
    ``utm_from_names`` (with ``radius_m``) gives the correspondences."""
    given = [gt is not None, pairs is not None, positions is not None or utm_from_names]
    if sum(given) != 1:
        raise InputError(
            "give the ground truth one way: --gt FILE.npy, --pairs FILE.csv, or positions "
            "(--map-positions/--query-positions or --utm-from-names) with --radius-m"
        )
    if positions is not None and utm_from_names:
        raise InputError(
            "--utm-from-names and --map-positions/--query-positions exclude each other"
        )
    if tolerance_frames < 0:
        raise InputError("--tolerance-frames must be >= 0")
    if given[2] and (radius_m is None or not radius_m > 0):
        raise InputError("positions as ground truth need --radius-m (metres, > 0)")
    refs = list_images(ref_dir, "reference")
    queries = list_images(query_dir, "query")
    r_pos = q_pos = None
    if positions is not None:
        r_pos = positions_from_csv(positions[0], refs)
        q_pos = positions_from_csv(positions[1], queries)
    elif utm_from_names:
        r_pos, q_pos = positions_from_names(refs), positions_from_names(queries)
    tolerance: dict[str, Any] = {}
    if gt is not None:
        matches, source = matches_from_npy(gt, len(queries), len(refs)), str(gt)
    elif pairs is not None:
        matches, source = matches_from_pairs(pairs, queries, refs), str(pairs)
    else:
        matches = matches_within(q_pos, r_pos, radius_m)
        source = "positions in file names" if utm_from_names else f"{positions[0]}, {positions[1]}"
        tolerance["metres"] = radius_m
    if tolerance_frames:
        matches = widen(matches, tolerance_frames, len(refs))
        tolerance["frames"] = tolerance_frames
    record = {
        "layout": "vpr",
        "reference": str(ref_dir),
        "query": str(query_dir),
        "ground_truth": source,
        "tolerance": tolerance,
        "references": len(refs),
    }
    rho = recall_radius or radius_m or 1.0
    return write_place_recognition(
        out,
        name,
        record,
        refs,
        QueryTraversal(queries, matches, q_pos),
        group=group,
        map_positions=r_pos,
        query_set=query_set,
        recall_radius=rho,
        overwrite=overwrite,
    )


# Fewer revisit queries than this and `import loops` warns: Recall@1 on 30 queries has a 95 %
# interval about ±0.17 wide at 0.5.
FEW_QUERIES = 30


def import_loops(
    frames_dir: Path,
    matrix: Path,
    out: Path,
    name: str,
    min_gap: int = 50,
    group: int = 1,
    query_set: str = "test",
    overwrite: bool = False,
) -> dict[str, Any]:
    """A single traversal with a same-place matrix: first visits → graph, revisits → queries."""
    if min_gap < 1:
        raise InputError("--min-gap must be >= 1")
    frames = list_images(frames_dir, "frame")
    same = read_same_place_matrix(matrix, len(frames))
    is_map, matches = split_loop_closures(same, min_gap)
    map_idx = np.flatnonzero(is_map)
    if not (~is_map).any():
        raise InputError(
            f"{matrix}: no frame revisits an earlier place at least {min_gap} frames back "
            "(nothing to query; lower --min-gap?)"
        )
    to_map = {int(f): k for k, f in enumerate(map_idx)}
    q_idx = np.flatnonzero(~is_map)
    if len(q_idx) < FEW_QUERIES:
        logging.getLogger("topocli").warning(
            f"{matrix}: --min-gap {min_gap} leaves {len(q_idx)} revisit queries of "
            f"{len(frames)} frames; a result on so few is noisy (lower --min-gap for more)"
        )
    # Each revisit's true matches as map (micro) ids, and the place it revisits.
    on_map = {int(i): {to_map[j] for j in matches[i]} for i in q_idx}
    place = {i: representative(m) for i, m in on_map.items()}
    # Stretches of the map walk: a new one starts after each run of revisits; the run's ends
    # join the map frames before and after it to the places revisited (the robot went there).
    segments, extra = [], []
    for k in range(1, len(map_idx)):
        a, b = int(map_idx[k - 1]), int(map_idx[k])
        if b - a > 1:
            segments.append(k)
            extra += [(k - 1, place[a + 1]), (k, place[b - 1])]
    if not is_map[-1]:  # ends on a run of revisits: join its first to the last map frame
        extra.append((len(map_idx) - 1, place[int(map_idx[-1]) + 1]))
    record = {
        "layout": "loops",
        "frames": str(frames_dir),
        "matrix": str(matrix),
        "min_gap": min_gap,
        "tolerance": {"frames_min_gap": min_gap},
        "map_frames": [int(i) for i in map_idx],
        "query_frames": [int(i) for i in q_idx],
    }
    return write_place_recognition(
        out,
        name,
        record,
        [frames[i] for i in map_idx],
        QueryTraversal([frames[i] for i in q_idx], [on_map[int(i)] for i in q_idx]),
        group=group,
        segments=segments,
        extra_edges=extra,
        query_set=query_set,
        recall_radius=None,  # frames without positions: no metric recall
        overwrite=overwrite,
    )
