"""``topocli import``: convert users' recordings into the native dataset format."""

from __future__ import annotations

from pathlib import Path

import click

from topocli.cli.console import info
from topocli.cli.console import out as stdout
from topocli.data.importers import ImportParams, import_walks, read_posed_walk, read_tum_walk


def _options(*options):
    """Apply click options in the order given."""

    def wrap(fn):
        for opt in reversed(options):
            fn = opt(fn)
        return fn

    return wrap


_PATH = click.Path(path_type=Path)
_OUT = click.option("--out", type=_PATH, required=True, help="Dataset dir.")
_NAME = click.option("--name", default=None, help="Dataset name (default: the --out folder's).")
_SET = click.option(
    "--set", "query_set", default="test", show_default=True, help="Set of the queries."
)
_OVERWRITE = click.option("--overwrite", is_flag=True)

_common = _options(
    _OUT,
    _NAME,
    click.option(
        "--graph",
        "graph_dir",
        type=_PATH,
        default=None,
        help="Use this graph directory instead of building one from --map.",
    ),
    click.option(
        "--occupancy",
        type=_PATH,
        default=None,
        help="Voxel map (.npz): ground truth needs a line of sight, as the simulator's.",
    ),
    click.option("--spacing", type=float, default=1.0, show_default=True, help="m between places."),
    click.option("--merge-radius", type=float, default=0.5, show_default=True),
    click.option("--views", type=click.IntRange(1, 16), default=4, show_default=True),
    click.option(
        "--max-distance",
        type=float,
        default=None,
        help="m; farther query frames have no true match (scored both ways; default: none).",
    ),
    click.option(
        "--recall-radius",
        "radius",
        type=float,
        default=1.0,
        show_default=True,
        help="Recall@N@ρ radius in metres.",
    ),
    _SET,
    _OVERWRITE,
)

# Place-recognition layouts: a route graph from the map traversal.
_pr_common = _options(
    _OUT,
    _NAME,
    click.option(
        "--group",
        type=click.IntRange(1),
        default=1,
        show_default=True,
        help="Consecutive map images per macro node (place).",
    ),
    _SET,
    _OVERWRITE,
)


def _query_option(dest: str, help_text: str):
    return click.option(
        "--query", dest, type=click.Path(path_type=Path), multiple=True, required=True,
        help=help_text,
    )  # fmt: skip


def _check_out(out: Path, overwrite: bool, *inputs: Path | None) -> None:
    """``--out`` checked before anything is read: never one of the inputs or inside them."""
    from topocli.core.storage import check_replaceable

    reading = tuple(Path(p) for p in inputs if p is not None)
    check_replaceable(out, overwrite, reading, command="import")


def _run(layout, walks, map_walk, out_dir, name, graph_dir, occupancy, overwrite, **kw):
    params = ImportParams(
        spacing=kw["spacing"],
        merge_radius=kw["merge_radius"],
        views=kw["views"],
        max_distance=kw["max_distance"],
        recall_radius=kw["radius"],
        query_set=kw["query_set"],
        extra=kw.get("extra", {}),
    )
    rec = import_walks(
        out_dir,
        name or out_dir.name,
        layout,
        walks,
        params,
        map_walk=map_walk,
        graph_dir=graph_dir,
        occupancy=occupancy,
        overwrite=overwrite,
    )
    frames = sum(len(w.poses) for w in walks)
    far = sum(rec["unmatched_frames"].values())
    dropped = sum(rec["dropped_frames"].values())
    info(
        f"import: {len(walks)} sequence(s), {frames} frames ({far} without ground truth"
        + (f", {dropped} dropped without a pose" if dropped else "")
        + ")"
    )
    stdout.print(f"wrote {out_dir}")


@click.group("import")
def import_group() -> None:
    """Convert recordings (posed folders, TUM RGB-D, two-traversal VPR, loop closures) and the
    field's place-recognition layouts (gmberton folders, Patch-NetVLAD files, Mapillary SLS,
    Pittsburgh dbStruct, aligned traversals, unlabelled pairs) into a topocli dataset."""


@import_group.command("posed")
@click.option(
    "--map",
    "map_csv",
    type=click.Path(path_type=Path),
    default=None,
    help="Pose CSV of the reference walk the graph is built from.",
)
@_query_option("query_csvs", "Pose CSV of a query walk (repeatable).")
@_common
def posed_cmd(map_csv, query_csvs, out, name, graph_dir, occupancy, overwrite, **kw) -> None:
    """Walks as pose CSVs (t, x, y, z, yaw or quaternion, image).

    Columns t, x, y, z, yaw (or qx, qy, qz, qw), image[, depth, semantics]."""
    _check_out(out, overwrite, map_csv and map_csv.parent, *[q.parent for q in query_csvs])
    map_walk = read_posed_walk(map_csv) if map_csv else None
    walks = [read_posed_walk(q) for q in query_csvs]
    _run("posed", walks, map_walk, out, name, graph_dir, occupancy, overwrite, **kw)


@import_group.command("tum")
@click.option(
    "--map", "map_dir", type=click.Path(path_type=Path), default=None, help="Reference recording."
)
@_query_option("query_dirs", "TUM RGB-D recording folder of a query walk (repeatable).")
@click.option(
    "--max-dt",
    type=float,
    default=0.02,
    show_default=True,
    help="Seconds: image-to-pose and image-to-depth association tolerance.",
)
@_common
def tum_cmd(map_dir, query_dirs, max_dt, out, name, graph_dir, occupancy, overwrite, **kw) -> None:
    """TUM RGB-D folders (rgb.txt, depth.txt, groundtruth.txt).

    Depth in 5000 units per metre."""
    _check_out(out, overwrite, map_dir, *query_dirs)
    map_walk = read_tum_walk(map_dir, max_dt) if map_dir else None
    walks = [read_tum_walk(q, max_dt) for q in query_dirs]
    _run(
        "tum",
        walks,
        map_walk,
        out,
        name,
        graph_dir,
        occupancy,
        overwrite,
        extra={"max_dt": max_dt},
        **kw,
    )


def _report_pr(rec: dict, out: Path) -> None:
    info(
        f"import: {rec['queries']} queries ({rec['no_match_queries']} without a true match), "
        f"map of {rec.get('references', len(rec.get('map_frames', [])))} images"
    )
    stdout.print(f"wrote {out}")


@import_group.command("vpr")
@click.option("--map", "ref_dir", type=_PATH, required=True, help="Reference (map) image folder.")
@click.option("--query", "query_dir", type=_PATH, required=True, help="Query image folder.")
@click.option("--gt", type=_PATH, default=None, help="VPR-Bench ground_truth_new.npy or Q×R .npy.")
@click.option("--pairs", type=_PATH, default=None, help="CSV with columns query,ref.")
@click.option(
    "--map-positions", "ref_positions", type=_PATH, default=None, help="CSV image,x,y[,z] of --map."
)
@click.option("--query-positions", type=_PATH, default=None, help="CSV image,x,y[,z] of --query.")
@click.option("--utm-from-names", is_flag=True, help="Positions from @easting@northing@ names.")
@click.option("--radius-m", type=float, default=None, help="m: positions this close match.")
@click.option(
    "--tolerance-frames",
    type=int,
    default=0,
    show_default=True,
    help="Also count references within ±N images of a true match.",
)
@click.option(
    "--recall-radius",
    type=float,
    default=None,
    help="Recall@N@ρ radius in metres (default --radius-m).",
)
@_pr_common
def vpr_cmd(
    ref_dir, query_dir, gt, pairs, ref_positions, query_positions, utm_from_names, radius_m,
    tolerance_frames, recall_radius, out, name, group, query_set, overwrite,
) -> None:  # fmt: skip
    """Two traversals (VPR-Bench: map, query, true matches).

    Reference and query folders with per-query true matches: a VPR-Bench .npy, a Q × R matrix,
    a CSV of pairs, or positions with a radius."""
    from topocli.data.place_recognition import import_vpr

    _check_out(out, overwrite, ref_dir, query_dir)

    if (ref_positions is None) != (query_positions is None):
        raise click.UsageError("give both --map-positions and --query-positions")
    rec = import_vpr(
        ref_dir,
        query_dir,
        out,
        name or out.name,
        gt=gt,
        pairs=pairs,
        positions=(ref_positions, query_positions) if ref_positions else None,
        utm_from_names=utm_from_names,
        radius_m=radius_m,
        tolerance_frames=tolerance_frames,
        group=group,
        query_set=query_set,
        recall_radius=recall_radius,
        overwrite=overwrite,
    )
    _report_pr(rec, out)


@import_group.command("loops")
@click.option("--frames", "frames_dir", type=_PATH, required=True, help="Image folder (one walk).")
@click.option(
    "--matrix", type=_PATH, required=True, help="N×N same-place matrix (.npy or an image)."
)
@click.option(
    "--min-gap",
    type=int,
    default=50,
    show_default=True,
    help="Frames: closer pairs are the same stretch, not a revisit.",
)
@_pr_common
def loops_cmd(frames_dir, matrix, min_gap, out, name, group, query_set, overwrite) -> None:
    """One traversal with loop closures (first visits = map).

    First visits to each place become the map, revisits the queries."""
    from topocli.data.place_recognition import import_loops

    _check_out(out, overwrite, frames_dir)

    rec = import_loops(
        frames_dir, matrix, out, name or out.name, min_gap, group, query_set, overwrite
    )
    _report_pr(rec, out)


_RADIUS = click.option(
    "--radius-m", type=float, default=None,
    help="m: database images this close to a query match it (default: the layout's).",
)  # fmt: skip


@import_group.command("folders")
@click.argument("root", type=_PATH)
@_RADIUS
@_pr_common
def folders_cmd(root, radius_m, out, name, group, query_set, overwrite) -> None:
    """gmberton folders (database/, queries/, UTM in names), 25 m.

    ROOT/database and ROOT/queries (or ROOT/images/test/…), positions as @easting@northing@ in
    the file names; a query matches the database images within --radius-m (25)."""
    from topocli.data.vpr_layouts import import_folders

    _check_out(out, overwrite, root)
    rec = import_folders(root, out, name or out.name, radius_m, group, query_set, overwrite)
    _report_pr(rec, out)


@import_group.command("pnv")
@click.option("--root", type=_PATH, required=True, help="Folder the image lists are relative to.")
@click.option("--index", type=_PATH, required=True, help="Database image list (one path a line).")
@click.option("--query", type=_PATH, required=True, help="Query image list.")
@click.option("--gt", type=_PATH, required=True, help=".npz with utmDb, utmQ, posDistThr.")
@_RADIUS
@_pr_common
def pnv_cmd(root, index, query, gt, radius_m, out, name, group, query_set, overwrite) -> None:
    """Patch-NetVLAD dataset files (image lists, .npz of UTM).

    The index and query lists (paths relative to --root) and the .npz with utmDb, utmQ and
    posDistThr (the radius, unless --radius-m)."""
    from topocli.data.vpr_layouts import import_pnv

    _check_out(out, overwrite, root, index.parent, query.parent, gt.parent)
    rec = import_pnv(
        root, index, query, gt, out, name or out.name, radius_m, group, query_set, overwrite
    )
    _report_pr(rec, out)


@import_group.command("msls")
@click.argument("root", type=_PATH)
@click.option(
    "--city", required=True, help="City folder (under ROOT, ROOT/train_val or ROOT/test)."
)
@click.option("--panoramas", is_flag=True, help="Keep panoramas (MSLS leaves them out).")
@_RADIUS
@_pr_common
def msls_cmd(root, city, panoramas, radius_m, out, name, group, query_set, overwrite) -> None:
    """Mapillary SLS, one city (database/, query/), 25 m.

    CITY/database and CITY/query, each with images/KEY.jpg, postprocessed.csv (key, easting,
    northing) and raw.csv (pano: panoramas are left out unless --panoramas)."""
    from topocli.data.vpr_layouts import import_msls

    _check_out(out, overwrite, root)
    rec = import_msls(
        root, city, out, name or out.name, radius_m, panoramas, group, query_set, overwrite
    )
    _report_pr(rec, out)


@import_group.command("pitts")
@click.option("--mat", type=_PATH, required=True, help="dbStruct .mat (Pittsburgh, Tokyo 24/7).")
@click.option("--root", "db_root", type=_PATH, required=True, help="Folder of dbImageFns.")
@click.option(
    "--query-root", type=_PATH, default=None, help="Folder of qImageFns (default --root)."
)
@_RADIUS
@_pr_common
def pitts_cmd(mat, db_root, query_root, radius_m, out, name, group, query_set, overwrite) -> None:
    """Pittsburgh / Tokyo dbStruct .mat (names, UTM).

    dbImageFns, utmDb, qImageFns, utmQ and posDistThr (the radius, unless --radius-m)."""
    from topocli.data.vpr_layouts import import_pitts

    _check_out(out, overwrite, mat.parent, db_root, query_root)
    rec = import_pitts(
        mat, db_root, out, name or out.name, query_root, radius_m, group, query_set, overwrite
    )
    _report_pr(rec, out)


@import_group.command("aligned")
@click.option("--map", "ref_dir", type=_PATH, required=True, help="Reference traversal folder.")
@click.option("--query", "query_dir", type=_PATH, required=True, help="Query traversal folder.")
@click.option(
    "--tolerance-frames", type=int, default=0, show_default=True,
    help="Query i also matches references within ±N frames of i.",
)  # fmt: skip
@_pr_common
def aligned_cmd(ref_dir, query_dir, tolerance_frames, out, name, group, query_set, overwrite):
    """Aligned traversals (Nordland, Gardens Point), frame i = i.

    Query frame i matches map frame i, and those within ±--tolerance-frames."""
    from topocli.data.vpr_layouts import import_aligned

    _check_out(out, overwrite, ref_dir, query_dir)
    rec = import_aligned(
        ref_dir, query_dir, out, name or out.name, tolerance_frames, group, query_set, overwrite
    )
    _report_pr(rec, out)


@import_group.command("pair")
@click.option("--map", "ref_dir", type=_PATH, required=True, help="Reference image folder.")
@click.option("--query", "query_dir", type=_PATH, required=True, help="Query image folder.")
@_pr_common
def pair_cmd(ref_dir, query_dir, out, name, group, query_set, overwrite) -> None:
    """Two unlabelled folders: predictions only, no metrics."""
    from topocli.data.vpr_layouts import import_pair

    _check_out(out, overwrite, ref_dir, query_dir)
    rec = import_pair(ref_dir, query_dir, out, name or out.name, group, query_set, overwrite)
    _report_pr(rec, out)


@click.group("export")
def export_group() -> None:
    """Write a topocli dataset in a layout other tools (and `topocli import`) read."""


@export_group.command("posed")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--env", "env_id", required=True, help="Environment to export.")
@click.option("--out", type=click.Path(path_type=Path), required=True)
@click.option("--overwrite", is_flag=True)
def export_posed_cmd(dataset: Path, env_id: str, out: Path, overwrite: bool) -> None:
    """One environment as a posed folder: graph/, occupancy.npz, <seq>/poses.csv with images
    and ground-truth columns."""
    from topocli.core.storage import check_replaceable
    from topocli.data.importers import export_posed
    from topocli.data.native import load_dataset

    check_replaceable(out, overwrite, (dataset,), command="export")

    export_posed(load_dataset(dataset), env_id, out, overwrite)
    info(f"export: {env_id} of {dataset}")
    stdout.print(f"wrote {out}")


COMMANDS = [import_group, export_group]
