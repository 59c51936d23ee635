"""``topocli import``: users' recordings in the native dataset format (docs/dataset-format.md).

A recording is a *map* walk (the reference traversal the topological graph is built from, or a
graph the user already has) and *query* walks (the evaluation sequences). Layouts:

- **posed folder**: a CSV of poses per walk (``t``/``timestamp``, ``x, y, z``, ``yaw`` or a
  quaternion ``qx, qy, qz, qw``, ``image``/``rgb``, optional ``depth`` and ``semantics`` paths
  relative to the CSV), the format of :func:`topocli.graph.poses.read_pose_csv`;
- **TUM RGB-D**: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` (Sturm et al., IROS 2012); each
  RGB image takes the pose and the depth image nearest in time within ``max_dt`` seconds; depth
  is stored as 5000 units per metre and converted to the native millimetres.

The graph comes from the map walk by :func:`topocli.graph.trajectory.build_trajectory_graph`
(a place every ``spacing`` metres, loop closures merged, one view per heading bin), or is a
given graph directory. Each query frame's ground truth is the nearest place — with an
obstacle-free line of sight when an occupancy map is given, as the simulator labels — and that
place's view closest in heading; a frame farther than ``max_distance`` from every place has no
ground truth and is marked as having no true match: metrics are reported over the matched
frames and, with those counting as failures, over all frames (their count is recorded). Images
are copied (the source folder is never modified); everything is written to a temporary
directory and renamed.
"""

from __future__ import annotations

import csv
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from topocli.core.errors import InputError
from topocli.core.images import check_image_sizes, read_depth, read_modality, write_depth
from topocli.core.occupancy import load_occupancy
from topocli.core.storage import atomic_directory, csv_rows
from topocli.data.labels import label_pose, views_per_macro
from topocli.data.native import DatasetWriter
from topocli.graph.io import load_graph, save_graph
from topocli.graph.poses import (
    PoseRecord,
    associate_stamps,
    nearest_within,
    quaternion_yaw,
    read_pose_csv,
    read_tum_poses,
    tum_lines,
    tum_stamps,
)
from topocli.graph.trajectory import TrajectoryGraphParams, build_trajectory_graph

TUM_DEPTH_PER_M = 5000.0
GT_COLS = ("gt_micro", "gt_macro")  # optional given ground truth in a pose CSV


@dataclass
class Walk:
    """One recorded walk: its poses (with image paths) and where it came from."""

    name: str
    poses: list[PoseRecord]
    source: str
    depth_per_m: float = 1000.0  # units of the depth PNGs per metre (1000: the native mm)
    dropped: int = 0  # frames left out by the reader (e.g. no pose within max_dt)
    labels: list[tuple[int | None, int | None]] | None = None  # given (gt_micro, gt_macro)


@dataclass
class ImportParams:
    spacing: float = 1.0
    merge_radius: float = 0.5
    views: int = 4
    max_distance: float | None = None  # metres; farther query frames get no ground truth
    recall_radius: float = 1.0
    query_set: str = "test"
    extra: dict[str, Any] = field(default_factory=dict)


def read_posed_walk(csv_path: Path) -> Walk:
    if not csv_path.is_file():
        raise InputError(f"{csv_path}: pose CSV not found")
    poses = read_pose_csv(csv_path)
    if not poses:
        raise InputError(f"{csv_path}: no poses")
    for k, p in enumerate(poses):
        if p.rgb is None:
            raise InputError(f"{csv_path}:{k + 2}: frame has no image (column 'image' or 'rgb')")
    return Walk(
        csv_path.parent.name or csv_path.stem, poses, str(csv_path), labels=_labels(csv_path)
    )


def _labels(csv_path: Path) -> list[tuple[int | None, int | None]] | None:
    """Given ground truth (columns gt_micro, gt_macro; empty = none), or None without them."""
    from topocli.graph.poses import POSE_COLUMNS

    names, rows = csv_rows(csv_path, (), POSE_COLUMNS, InputError, "pose CSV")
    if not set(GT_COLS) <= set(names):
        return None
    out = []
    for k, row in enumerate(rows):
        try:
            pair = tuple(int(row[c]) if row[c] != "" else None for c in GT_COLS)
        except ValueError:
            raise InputError(f"{csv_path}:{k + 2}: gt_micro / gt_macro must be integers") from None
        out.append(pair)
    return out


def read_tum_walk(folder: Path, max_dt: float = 0.02) -> Walk:
    """RGB-centric TUM association: every rgb.txt image with a ground-truth pose within
    ``max_dt`` seconds becomes a frame (the others are dropped and counted); depth.txt images
    within ``max_dt`` are attached."""
    rgb_txt, gt_txt, depth_txt = (
        folder / "rgb.txt",
        folder / "groundtruth.txt",
        folder / "depth.txt",
    )
    for f in (rgb_txt, gt_txt):
        if not f.is_file():
            raise InputError(f"{f}: not found (a TUM RGB-D folder has rgb.txt and groundtruth.txt)")
    rgb_rows = tum_lines(rgb_txt, 2)
    if not rgb_rows:
        raise InputError(f"{rgb_txt}: lists no images")
    gt = read_tum_poses(gt_txt)
    rgb_t = tum_stamps(rgb_txt, rgb_rows)
    if len(gt) == 0:
        raise InputError(f"{gt_txt}: no poses")
    gt = gt[np.argsort(gt[:, 0])]
    depths = associate_stamps(rgb_t, depth_txt, max_dt)  # all None without depth.txt
    poses, dropped = [], 0
    for (_, (t_s, rel, *_)), t, depth in zip(rgb_rows, rgb_t, depths, strict=True):
        j = nearest_within(gt[:, 0], t, max_dt)
        if j is None:
            dropped += 1
            continue
        rgb = folder / rel
        if not rgb.is_file():
            raise InputError(f"{rgb_txt}: image {rel!r} (t = {t_s}) does not exist")
        if depth is not None and not depth.is_file():
            rel_d = str(depth.relative_to(folder))
            raise InputError(f"{depth_txt}: image {rel_d!r} does not exist")
        g = gt[j]
        poses.append(
            PoseRecord(
                t=float(t),
                x=float(g[1]),
                y=float(g[2]),
                z=float(g[3]),
                yaw=quaternion_yaw(*g[4:8], forward="z"),
                rgb=rgb,
                depth=depth,
            )
        )
    if not poses:
        raise InputError(
            f"{folder}: no rgb.txt image has a groundtruth.txt pose within {max_dt} s "
            f"({len(rgb_rows)} images, poses {gt[0, 0]:.3f}–{gt[-1, 0]:.3f} s)"
        )
    return Walk(folder.name, poses, str(folder), depth_per_m=TUM_DEPTH_PER_M, dropped=dropped)


def check_walk_images(walk: Walk) -> None:
    """Every colour image of a walk decodes whole as 8-bit and has the walk's one size, and
    every depth / semantics image decodes as its kind and has its colour image's size: a
    truncated, 16-bit or odd-sized image is an error naming it, before anything is written."""
    hw = check_image_sizes([p.rgb for p in walk.poses if p.rgb is not None], "the walk's")
    for p in walk.poses:  # every colour image has the walk's one size hw: no second decode
        if p.rgb is None:
            continue
        for kind, path in (("depth", p.depth), ("semantics", p.semantics)):
            if path is None:
                continue
            got = read_modality(path, kind).shape[:2]
            if got != hw:
                raise InputError(
                    f"{path}: {kind} image is {got[1]} × {got[0]}, its colour image "
                    f"{p.rgb.name} {hw[1]} × {hw[0]}"
                )


def _convert_depth(src: Path, dst: Path, depth_per_m: float) -> None:
    """A 16-bit depth PNG in ``depth_per_m`` units per metre rewritten as native millimetres."""
    write_depth(dst, read_depth(src) * (1000.0 / depth_per_m))  # read_depth reads units as mm


def copy_image(src: Path, dst_dir: Path, stem: str, depth_per_m: float | None = None) -> str:
    """Copy (or, for depth in other units, convert) one image; returns its name in dst_dir."""
    dst_dir.mkdir(parents=True, exist_ok=True)
    if depth_per_m is not None and depth_per_m != 1000.0:
        name = f"{stem}.png"
        _convert_depth(src, dst_dir / name, depth_per_m)
        return name
    name = f"{stem}{src.suffix.lower()}"
    shutil.copyfile(src, dst_dir / name)
    return name


def _map_graph(walk: Walk, gdir: Path, params: ImportParams):
    """The graph of the map walk (views' depth converted to mm when needed)."""
    tp = TrajectoryGraphParams(
        spacing=params.spacing, merge_radius=params.merge_radius, views=params.views
    )
    graph = build_trajectory_graph(walk.poses, tp, graph_dir=gdir, source=walk.source)
    if walk.depth_per_m != 1000.0:
        for v in graph.micro_nodes:
            if v.depth:
                _convert_depth(gdir / v.depth, gdir / v.depth, walk.depth_per_m)
    save_graph(graph, gdir)
    return graph


def _given(walk: Walk, k: int, graph) -> tuple[int | None, int | None]:
    micro, macro = walk.labels[k]
    if micro is None or macro is None:
        return None, None
    if not (0 <= micro < graph.n_micro) or int(graph.macro_of[micro]) != macro:
        raise InputError(
            f"{walk.source}:{k + 2}: gt_micro {micro} / gt_macro {macro} is not a view of that "
            f"place in the graph ({graph.n_micro} micro nodes)"
        )
    return micro, macro


def export_posed(dataset, env_id: str, out: Path, overwrite: bool = False) -> Path:
    """One environment of a native dataset as a posed folder: ``graph/`` (copied),
    ``occupancy.npz`` when there is one, and per sequence ``<seq>/poses.csv`` with its images and
    the ground truth as given columns (re-imported with ``topocli import posed --graph``)."""
    if env_id not in dataset.environments:
        raise InputError(
            f"{dataset.root}: no environment {env_id!r} (has: {', '.join(dataset.environments)})"
        )
    env = dataset.environments[env_id]
    with atomic_directory(
        out, overwrite=overwrite, reading=(Path(dataset.root),), command="export"
    ) as tmp:
        shutil.copytree(env.graph_dir, tmp / "graph")
        if env.occupancy_path is not None:
            shutil.copyfile(env.occupancy_path, tmp / "occupancy.npz")
        for seq in env.sequences:
            sdir = tmp / seq.id
            sdir.mkdir(parents=True)
            with open(sdir / "poses.csv", "w", newline="", encoding="utf-8") as fh:
                w = csv.writer(fh, lineterminator="\n")
                w.writerow(["t", "x", "y", "z", "yaw", "image", "depth", "semantics", *GT_COLS])
                for r in seq.records:
                    files = [
                        f"{m}/" + copy_image(getattr(r, m), sdir / m, f"{r.index:05d}")
                        if getattr(r, m) is not None
                        else ""
                        for m in ("rgb", "depth", "semantics")
                    ]
                    pose = r.pose if r.pose is not None else (float("nan"),) * 4
                    gt = ["" if g < 0 else str(g) for g in (r.gt_micro, r.gt_macro)]
                    w.writerow([repr(float(v)) for v in (r.t, *pose)] + files + gt)
    return out


def import_walks(
    out: Path,
    name: str,
    layout: str,
    queries: list[Walk],
    params: ImportParams,
    map_walk: Walk | None = None,
    graph_dir: Path | None = None,
    occupancy: Path | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Write a native dataset at ``out`` with one environment: the graph (built from
    ``map_walk`` or copied from ``graph_dir``) and one sequence per query walk. Returns the
    dataset's ``meta['import']`` record."""
    if (map_walk is None) == (graph_dir is None):
        raise InputError("give either a map walk (--map) or an existing graph (--graph)")
    if not queries:
        raise InputError("no query walks to import (--query)")
    occ = load_occupancy(occupancy) if occupancy is not None else None
    for walk in ([map_walk] if map_walk else []) + queries:
        check_walk_images(walk)
    env = "env-000"
    record: dict[str, Any] = {
        "layout": layout,
        "map": map_walk.source if map_walk else str(graph_dir),
        "queries": [q.source for q in queries],
        "occupancy": str(occupancy) if occupancy else None,
        "params": {k: v for k, v in asdict(params).items() if k != "extra"} | params.extra,
    }
    with atomic_directory(out, overwrite=overwrite, command="import") as tmp:
        writer = DatasetWriter(tmp, name, recall_radius_m=params.recall_radius)
        gdir = writer.env_dir(env) / "graph"
        if graph_dir is not None:
            shutil.copytree(graph_dir, gdir)
            graph = load_graph(gdir)
        else:
            graph = _map_graph(map_walk, gdir, params)
        if occ is not None:
            occ.save(writer.env_dir(env) / "occupancy.npz")
        writer.add_environment(env, has_occupancy=occ is not None)
        views = views_per_macro(graph)
        unmatched: dict[str, int] = {}
        for i, q in enumerate(queries):
            if q.labels is not None and graph_dir is None:
                raise InputError(
                    f"{q.source}: ground-truth columns refer to a graph: give it with --graph"
                )
            seq = f"seq-{i:03d}"
            sdir = writer.sequence_dir(env, seq)
            rows, far = [], 0
            for k, p in enumerate(q.poses):
                rgb = "rgb/" + copy_image(p.rgb, sdir / "rgb", f"{k:05d}")
                depth = (
                    "depth/" + copy_image(p.depth, sdir / "depth", f"{k:05d}", q.depth_per_m)
                    if p.depth
                    else None
                )
                sem = (
                    "semantics/" + copy_image(p.semantics, sdir / "semantics", f"{k:05d}")
                    if p.semantics
                    else None
                )
                if q.labels is not None:
                    micro, macro = _given(q, k, graph)
                    dist = 0.0
                else:
                    micro, macro, dist = label_pose(graph, occ, (p.x, p.y, p.z, p.yaw), views)
                no_match = params.max_distance is not None and dist > params.max_distance
                if no_match:  # known to be off the map: scored as a failure in "all queries"
                    micro = macro = None
                    far += 1
                rows.append(
                    {
                        "frame": k,
                        "t": p.t,
                        "x": p.x,
                        "y": p.y,
                        "z": p.z,
                        "yaw": p.yaw,
                        "rgb": rgb,
                        "depth": depth,
                        "semantics": sem,
                        "gt_micro": micro,
                        "gt_macro": macro,
                        "gt_matches": () if no_match else None,
                    }
                )
            writer.add_sequence(env, seq, params.query_set, rows)
            unmatched[seq] = far
        record["unmatched_frames"] = unmatched
        record["dropped_frames"] = {f"seq-{i:03d}": q.dropped for i, q in enumerate(queries)}
        writer.doc["meta"]["import"] = record
        given = all(q.labels is not None for q in queries)
        writer.doc["ground_truth"] = {
            "policy": "given"
            if given
            else ("nearest-visible-node" if occ is not None else "nearest-node"),
            # Frames past max_distance: scored over matched frames and over all frames.
            "unmatched": "both" if params.max_distance is not None else "excluded",
            "max_distance_m": params.max_distance,
        }
        writer.finish(macro_nodes=graph.n_macro, micro_nodes=graph.n_micro)
    return record
