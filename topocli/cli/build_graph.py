"""``topocli build-graph``: a TopoGraph from a voxel map, a posed trajectory or a grid."""

from __future__ import annotations

from pathlib import Path

import click

from topocli.cli.common import OVERWRITE_HELP, plot_option, plot_target
from topocli.cli.console import info, out
from topocli.core.errors import InputError
from topocli.core.storage import atomic_directory
from topocli.graph.io import save_graph


def _band(value: str | None) -> tuple[float, float] | None:
    if value is None:
        return None
    try:
        lo, hi = (float(v) for v in value.split(","))
    except ValueError:
        raise InputError(f"--height-band {value!r}: expected ZMIN,ZMAX in metres") from None
    if not lo < hi:
        raise InputError("--height-band: ZMIN must be below ZMAX")
    return lo, hi


@click.command("build-graph")
@click.option(
    "--voxels",
    type=click.Path(path_type=Path),
    default=None,
    help="Occupancy .npz (occupancy z-y-x bool, voxel_size, origin) or a .ply point cloud.",
)
@click.option("--voxel-size", type=float, default=None, help="Voxel size (m) for a point cloud.")
@click.option(
    "--trajectory",
    type=click.Path(path_type=Path),
    default=None,
    help="Pose CSV (x, y, z, yaw or quaternion, image) or a TUM groundtruth.txt.",
)
@click.option(
    "--grid",
    "grid_cell",
    type=float,
    default=None,
    help="Grid place classes of CELL_M metres (needs --trajectory).",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path),
    required=True,
    help="Graph directory to create.",
)
@click.option(
    "--views",
    type=click.IntRange(1, 64),
    default=None,
    help="Micro nodes per place (default 4; 8 for --trajectory region graphs, the thesis's).",
)
@click.option(
    "--clearance", type=float, default=0.3, show_default=True, help="Voxels: metres from obstacles."
)
@click.option("--height-band", default=None, help="Voxels: ZMIN,ZMAX metres (ground robots).")
@click.option(
    "--merge-radius",
    type=float,
    default=None,
    help="Merge radius in metres (voxels 1.0, trajectory 0.5).",
)
@click.option(
    "--max-edge-length",
    type=float,
    default=4.0,
    show_default=True,
    help="Voxels: waypoints on longer paths; 0 = off.",
)
@click.option(
    "--coverage-radius",
    type=float,
    default=2.0,
    show_default=True,
    help="Voxels: free space this close to the skeleton.",
)
@click.option(
    "--spacing",
    type=float,
    default=1.0,
    show_default=True,
    help="Trajectory: metres of travel between places.",
)
@plot_option("Also write graph.png (a top-down picture) into --out.")
@click.option("--overwrite", is_flag=True, help=OVERWRITE_HELP)
def build_graph_cmd(
    voxels,
    voxel_size,
    trajectory,
    grid_cell,
    out_dir,
    views,
    clearance,
    height_band,
    merge_radius,
    max_edge_length,
    coverage_radius,
    spacing,
    plot,
    overwrite,
) -> None:
    """Build a topological graph (graph.json + view images) from one of three sources."""
    from topocli.graph.plot import plot_graph
    from topocli.graph.voxels import file_fingerprint

    sources = [s for s in (voxels, trajectory) if s is not None]
    if len(sources) != 1:
        raise InputError(
            "give exactly one of --voxels FILE or --trajectory FILE (with --grid CELL_M for grids)"
        )
    if grid_cell is not None and trajectory is None:
        raise InputError("--grid partitions a trajectory's extent: give --trajectory FILE too")
    plot_path = plot_target(plot, out_dir, "graph.png", "build-graph")
    occ = None
    reading = tuple(sources)
    with atomic_directory(out_dir, overwrite, reading, command="build-graph") as tmp:
        if voxels is not None:
            from topocli.core.occupancy import load_occupancy
            from topocli.graph.voxels import VoxelGraphParams, build_voxel_graph, occupancy_from_ply

            if not voxels.is_file():
                raise InputError(f"{voxels}: voxel map not found")
            occ = (
                occupancy_from_ply(voxels, voxel_size, padding_m=clearance + voxel_size)
                if voxels.suffix.lower() == ".ply"
                else load_occupancy(voxels)
            )
            params = VoxelGraphParams(
                clearance=clearance,
                height_band=_band(height_band),
                merge_radius=1.0 if merge_radius is None else merge_radius,
                max_edge_length=max_edge_length,
                coverage_radius=coverage_radius,
                views=views or 4,
            )
            graph = build_voxel_graph(occ, params, source=str(voxels))
            occ.save(tmp / "occupancy.npz")
            t = graph.build_timings
            info("build-graph: " + ", ".join(f"{k} {v:.2f} s" for k, v in t.items()))
        else:
            from topocli.graph.poses import read_trajectory

            poses = read_trajectory(trajectory)
            if grid_cell is not None:
                from topocli.graph.grid import GridGraphParams, build_grid_graph

                graph = build_grid_graph(
                    poses, GridGraphParams(cell=grid_cell, views=views or 4), tmp, str(trajectory)
                )
            else:
                from topocli.graph.trajectory import TrajectoryGraphParams, build_trajectory_graph

                tp = TrajectoryGraphParams(
                    spacing=spacing,
                    merge_radius=0.5 if merge_radius is None else merge_radius,
                    views=views or 8,
                )
                graph = build_trajectory_graph(poses, tp, tmp, str(trajectory))
        src = voxels or trajectory
        graph.meta["input"] = {"path": str(src), "sha256_16": file_fingerprint(src)}
        graph.root = tmp
        save_graph(graph, tmp)
        if plot_path is not None:
            inside = plot_path.parent == out_dir
            plot_graph(graph, tmp / plot_path.name if inside else plot_path, occupancy=occ)
    kinds = {}
    for m in graph.macro_nodes:
        kinds[m.kind] = kinds.get(m.kind, 0) + 1
    out.print(
        f"wrote {out_dir}: {graph.n_macro} macro nodes ({', '.join(f'{k} {v}' for k, v in sorted(kinds.items()))}), "
        f"{graph.n_micro} micro nodes, {len(graph.edges)} edges"
    )


COMMANDS = [build_graph_cmd]
