"""build-graph: voxel skeleton graphs on hand-made maps of known topology, trajectory region
graphs, grid graphs, and the CLI."""

import csv
import math
from collections import Counter

import networkx as nx
import numpy as np
import pytest
from helpers import make_graph
from scipy.spatial import cKDTree

from topocli.core.errors import GraphError
from topocli.core.images import write_rgb
from topocli.core.occupancy import Occupancy
from topocli.graph.grid import GridGraphParams, build_grid_graph
from topocli.graph.io import load_graph
from topocli.graph.model import Edge, TopoGraph
from topocli.graph.poses import PoseRecord, quaternion_yaw, read_trajectory
from topocli.graph.trajectory import TrajectoryGraphParams, build_trajectory_graph
from topocli.graph.voxels import (
    VoxelGraphParams,
    build_voxel_graph,
    free_space,
    skeletonize_free_space,
)

VS = 0.1


def _map(nx_, ny, nz, *boxes):
    """Occupied everywhere except the given free boxes (x0, x1, y0, y1, z0, z1) in metres."""
    occ = np.ones((nz, ny, nx_), dtype=bool)
    for x0, x1, y0, y1, z0, z1 in boxes:
        occ[
            round(z0 / VS) : round(z1 / VS),
            round(y0 / VS) : round(y1 / VS),
            round(x0 / VS) : round(x1 / VS),
        ] = False
    return Occupancy(occ, VS, np.zeros(3))


MAPS = {
    "corridor": lambda: _map(80, 30, 24, (1, 7, 1, 2.2, 0.2, 2.2)),
    "tee": lambda: _map(80, 80, 24, (1, 7, 5.4, 6.6, 0.2, 2.2), (3.4, 4.6, 1, 6.6, 0.2, 2.2)),
    "loop": lambda: _map(
        80,
        80,
        24,
        (1, 7, 1, 2.2, 0.2, 2.2),
        (1, 7, 5.8, 7, 0.2, 2.2),
        (1, 2.2, 1, 7, 0.2, 2.2),
        (5.8, 7, 1, 7, 0.2, 2.2),
    ),
    "lturn": lambda: _map(80, 80, 24, (1, 7, 1, 2.2, 0.2, 2.2), (5.8, 7, 1, 7, 0.2, 2.2)),
    "rooms": lambda: _map(
        100,
        50,
        28,
        (0.5, 4.5, 0.5, 4.5, 0.2, 2.6),
        (5.5, 9.5, 0.5, 4.5, 0.2, 2.6),
        (4.4, 5.6, 2.0, 3.0, 0.2, 2.2),
    ),
    "shaft": lambda: _map(
        80, 30, 50, (1, 7, 1, 2.2, 0.2, 1.4), (1, 7, 1, 2.2, 3.2, 4.4), (5.8, 7, 1, 2.2, 0.2, 4.4)
    ),
}
TOPO = VoxelGraphParams(clearance=0.3, merge_radius=1.0, max_edge_length=0)


def _graph(name, params=TOPO):
    occ = MAPS[name]()
    return occ, build_voxel_graph(occ, params)


def _segment_clear(occ, a, b):
    """Independent check, 20 samples per voxel along the segment."""
    n = int(np.linalg.norm(b - a) / (VS / 20)) + 2
    pts = a[None] + np.linspace(0, 1, n)[:, None] * (b - a)[None]
    ijk = np.floor((pts - occ.origin) / VS).astype(int)[:, ::-1]
    return not occ.occupied[tuple(ijk.T)].any()


@pytest.mark.parametrize("name", sorted(MAPS))
def test_every_edge_is_an_obstacle_free_straight_segment(name):
    occ, g = _graph(name, VoxelGraphParams())
    assert nx.is_connected(g.to_networkx())
    for e in g.edges:
        a, b = g.positions[e.source], g.positions[e.target]
        assert _segment_clear(occ, a, b), (name, e)
        assert e.length == pytest.approx(np.linalg.norm(a - b))
    assert g.n_micro == 4 * g.n_macro
    assert sorted(np.degrees(v.yaw) for v in g.macro_nodes[0].views) == [0, 90, 180, 270]


@pytest.mark.parametrize("name", sorted(MAPS))
def test_free_space_is_covered_within_the_stated_distance(name):
    p = VoxelGraphParams()
    occ, g = _graph(name, p)
    safe, _ = free_space(occ, p)
    pts = (np.argwhere(safe)[:, ::-1] + 0.5) * VS
    d, _ = cKDTree(g.positions).query(pts)
    bound = p.coverage_radius + max(p.max_edge_length / 2, p.merge_radius) + VS
    assert d.max() <= bound, (name, d.max(), bound)
    assert g.meta["coverage_max_m"] <= bound


def test_straight_corridor_two_ends_one_edge():
    _, g = _graph("corridor")
    assert Counter(m.kind for m in g.macro_nodes) == {"end": 2}
    assert len(g.edges) == 1 and g.edges[0].length > 3.0


def test_t_junction_three_ends_one_branch():
    _, g = _graph("tee")
    kinds = Counter(m.kind for m in g.macro_nodes)
    assert kinds == {"end": 3, "branch": 1}
    branch = next(m.id for m in g.macro_nodes if m.kind == "branch")
    assert sorted(g.neighbors(branch).tolist()) == sorted(
        m.id for m in g.macro_nodes if m.kind == "end"
    )


def test_corridor_loop_is_a_cycle():
    _, g = _graph("loop")
    nxg = g.to_networkx()
    assert len(nx.cycle_basis(nxg)) == 1
    assert all(d == 2 for _, d in nxg.degree())
    assert g.n_macro >= 3


def test_l_turn_has_a_corner():
    _, g = _graph("lturn")
    assert Counter(m.kind for m in g.macro_nodes) == {"end": 2, "corner": 1}
    corner = next(m for m in g.macro_nodes if m.kind == "corner")
    assert corner.position[0] > 5.5 and corner.position[1] < 2.5  # at the turn
    assert len(g.neighbors(corner.id)) == 2


def test_two_rooms_joined_through_the_door():
    _, g = _graph("rooms")
    left = {m.id for m in g.macro_nodes if m.position[0] < 4.5}
    right = {m.id for m in g.macro_nodes if m.position[0] > 5.5}
    assert left and right
    crossing = [e for e in g.edges if {e.source, e.target} & left and {e.source, e.target} & right]
    door = [m for m in g.macro_nodes if 4.4 <= m.position[0] <= 5.6]
    assert crossing or door
    assert nx.is_connected(g.to_networkx())


def test_multi_storey_shaft_connects_both_floors_in_3d():
    _, g = _graph("shaft")
    z = g.positions[:, 2]
    assert (z < 1.4).any() and (z > 3.2).any()
    nxg = g.to_networkx()
    low = [m.id for m in g.macro_nodes if m.position[2] < 1.4 and m.position[0] < 3]
    high = [m.id for m in g.macro_nodes if m.position[2] > 3.2 and m.position[0] < 3]
    assert low and high and nx.has_path(nxg, low[0], high[0])


def test_thinning_that_erases_a_prism_is_repaired():
    # A straight prism with a 6 x 6 voxel cross-section: scikit-image's Lee thinning returns an
    # empty skeleton for it (scikit-image issue #3757); the repair must restore a connected one.
    safe = np.zeros((12, 12, 60), dtype=bool)
    safe[3:9, 3:9, 5:55] = True
    from scipy import ndimage as ndi

    edt = ndi.distance_transform_edt(safe) * VS
    skel, repaired = skeletonize_free_space(safe, edt, reach_vox=20)
    assert skel.any() and ndi.label(skel, structure=np.ones((3, 3, 3)))[1] == 1
    xs = np.argwhere(skel)[:, 2]
    assert xs.min() <= 5 + 20 and xs.max() >= 55 - 20  # reaches both ends within reach
    assert repaired >= 1


def test_waypoints_split_long_paths():
    long = _map(160, 30, 24, (0.5, 15.5, 1, 2.2, 0.2, 2.2))
    g = build_voxel_graph(long, VoxelGraphParams(max_edge_length=4.0))
    kinds = Counter(m.kind for m in g.macro_nodes)
    assert kinds["end"] == 2 and kinds["waypoint"] >= 3
    assert max(e.length for e in g.edges) <= 4.0 + 1e-6
    assert len(g.edges) == g.n_macro - 1


def test_height_band_restricts_nodes():
    occ = MAPS["shaft"]()
    g = build_voxel_graph(occ, VoxelGraphParams(height_band=(0.0, 1.5), max_edge_length=0))
    assert (g.positions[:, 2] <= 1.5).all()


def test_point_cloud_input(tmp_path):
    from plyfile import PlyData, PlyElement

    occ = MAPS["lturn"]()
    pts = (np.argwhere(occ.occupied)[:, ::-1] + 0.5) * VS
    surface = pts[::1]
    v = np.array([tuple(p) for p in surface], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    PlyData([PlyElement.describe(v, "vertex")]).write(str(tmp_path / "c.ply"))
    from topocli.graph.voxels import occupancy_from_ply

    occ2 = occupancy_from_ply(tmp_path / "c.ply", VS)
    g = build_voxel_graph(occ2, TOPO)
    assert Counter(m.kind for m in g.macro_nodes) == {"end": 2, "corner": 1}


def _loop_walk(laps=1.25, side=4.0, step=0.1):
    poses, t, perim = [], 0.0, 4 * side
    n = int(laps * perim / step)
    for k in range(n):
        s = (k * step) % perim
        leg, r = int(s // side), s % side
        x, y = [(r, 0), (side, r), (side - r, side), (0, side - r)][leg]
        yaw = [0, math.pi / 2, math.pi, -math.pi / 2][leg]
        poses.append(PoseRecord(t=t, x=x, y=y, z=1.0, yaw=yaw))
        t += 0.1
    return poses


def test_trajectory_loop_closes_and_respects_spacing():
    poses = _loop_walk()
    p = TrajectoryGraphParams(spacing=1.0, merge_radius=0.5)
    g = build_trajectory_graph(poses, p)
    nxg = g.to_networkx()
    assert len(nx.cycle_basis(nxg)) == 1, "the revisit must close the loop"
    assert g.n_macro == 16  # one place per metre of a 16 m loop, the second lap merged
    for e in g.edges:
        assert e.kind == "odometry" and 1.0 <= e.length < 1.0 + 0.1 + 1e-9
    assert all(m.kind == "region" for m in g.macro_nodes)
    # Consecutive places are about one spacing apart in space too.
    d = [np.linalg.norm(g.positions[e.source] - g.positions[e.target]) for e in g.edges]
    assert max(d) <= 1.0 + 1e-6


def test_trajectory_views_one_per_heading_bin():
    poses = []
    for k, yaw in enumerate(np.radians([0, 44, 90, 130, 180, 200, 270, 300])):
        poses.append(PoseRecord(t=k, x=0.01 * k, y=0.0, z=1.0, yaw=float(yaw)))
    g = build_trajectory_graph(poses, TrajectoryGraphParams(spacing=5.0, merge_radius=0.5, views=4))
    yaws = [round(np.degrees(v.yaw)) for v in g.macro_nodes[0].views]
    assert yaws == [0, 90, 180, 270]
    g8 = build_trajectory_graph(
        poses, TrajectoryGraphParams(spacing=5.0, merge_radius=0.5, views=8)
    )
    assert len(g8.macro_nodes[0].views) == 7  # 45° bins: 225° is empty (200° falls in the 180° bin)


def test_region_graph_is_the_thesis_map(tmp_path):
    """8 nodes a region by default, and each odometry connection names the node of each region
    facing the other (its starting node, thesis §2.4); the graph round-trips through graph.json."""
    from topocli.graph.io import save_graph

    poses = []
    for k in range(80):  # a 4 m square walked twice, turning on the spot at every corner
        leg, r = divmod(k % 40, 10)
        x, y = [(0.4 * r, 0), (4, 0.4 * r), (4 - 0.4 * r, 4), (0, 4 - 0.4 * r)][leg]
        for turn in range(8 if r == 0 else 1):
            yaw = [0, math.pi / 2, math.pi, -math.pi / 2][leg] + turn * math.pi / 4
            poses.append(PoseRecord(t=len(poses) * 0.1, x=x, y=y, z=1.0, yaw=yaw))
    g = build_trajectory_graph(poses, TrajectoryGraphParams(spacing=1.0, merge_radius=0.5))
    assert max(len(m.views) for m in g.macro_nodes) == 8
    assert all(e.views is not None for e in g.edges)
    for e in g.edges:
        a, b = g.macro_nodes[e.source], g.macro_nodes[e.target]
        bearing = math.atan2(b.position[1] - a.position[1], b.position[0] - a.position[0])
        yaw = next(v.yaw for v in a.views if v.id == e.views[0])
        off = abs(math.remainder(yaw - bearing, 2 * math.pi))
        best = min(abs(math.remainder(v.yaw - bearing, 2 * math.pi)) for v in a.views)
        assert off == pytest.approx(best)
    save_graph(g, tmp_path / "g")
    again = load_graph(tmp_path / "g")
    assert [e.views for e in again.edges] == [e.views for e in g.edges]


def test_edge_views_must_belong_to_their_ends():
    g = make_graph(2, [(0, 1)], views=2)
    with pytest.raises(GraphError, match="view 0 is not a micro node of 1"):
        TopoGraph(g.macro_nodes, [Edge(0, 1, 1.0, "odometry", (0, 0))])


def test_grid_graph_cells_and_adjacency():
    poses = _loop_walk(laps=1.0)
    g = build_grid_graph(poses, GridGraphParams(cell=2.0))
    assert all(m.kind == "cell" for m in g.macro_nodes)
    # A 4 m square walked along its border touches the 3 x 3 cells of [0, 6) except the centre.
    assert g.n_macro == 8
    assert all(e.kind == "adjacent" and e.length == 2.0 for e in g.edges)
    assert len(nx.cycle_basis(g.to_networkx())) == 1


def test_quaternion_yaw():
    half = math.radians(30)
    assert quaternion_yaw(0, 0, math.sin(half), math.cos(half)) == pytest.approx(math.radians(60))
    # A camera whose optical axis (z) looks along world +x, then turned 90° about world z.
    from scipy.spatial.transform import Rotation

    optical_to_world = Rotation.from_matrix([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    for deg in (0, 90, -135):
        q = (Rotation.from_euler("z", deg, degrees=True) * optical_to_world).as_quat()
        assert quaternion_yaw(*q, forward="z") == pytest.approx(math.radians(deg), abs=1e-9)


def _write_walk(tmp_path, poses):
    rng = np.random.default_rng(0)
    rows = []
    (tmp_path / "img").mkdir()
    for k, p in enumerate(poses):
        write_rgb(
            tmp_path / "img" / f"{k:04d}.png", rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
        )
        rows.append(
            {"t": p.t, "x": p.x, "y": p.y, "z": p.z, "yaw": p.yaw, "image": f"img/{k:04d}.png"}
        )
    with open(tmp_path / "poses.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return tmp_path / "poses.csv"


def test_cli_build_graph_from_trajectory_grid_and_voxels(cli, tmp_path):
    csv_path = _write_walk(tmp_path, _loop_walk(laps=1.0, step=0.25))
    assert len(read_trajectory(csv_path)) == 64
    r = cli("build-graph", "--trajectory", csv_path, "--out", tmp_path / "g", "--spacing", "1.0")
    assert r.code == 0, r
    g = load_graph(tmp_path / "g")
    assert g.modalities == frozenset({"rgb"}) and g.meta["input"]["sha256_16"]
    assert all((tmp_path / "g" / v.image).is_file() for v in g.micro_nodes)
    r = cli("build-graph", "--trajectory", csv_path, "--grid", "2.0", "--out", tmp_path / "cells")
    assert r.code == 0, r
    assert {m.kind for m in load_graph(tmp_path / "cells").macro_nodes} == {"cell"}
    MAPS["tee"]().save(tmp_path / "tee.npz")
    r = cli(
        "build-graph",
        "--voxels",
        tmp_path / "tee.npz",
        "--out",
        tmp_path / "vg",
        "--max-edge-length",
        "0",
        "--plot",
        tmp_path / "vg.png",
    )
    assert r.code == 0, r
    assert "branch 1, end 3" in r.out and "thinning" in r.err
    vg = load_graph(tmp_path / "vg")
    assert "timings_s" not in vg.meta  # wall-clock times would break byte-identical outputs
    for stage in ("distance_transform", "thinning", "classification", "edges"):
        assert stage in r.err
    assert cli("graph", "plot", tmp_path / "vg", "--3d", "--out", tmp_path / "vg3d.png").code == 0
    assert (tmp_path / "vg3d.png").stat().st_size > 5000


@pytest.mark.parametrize(
    "args, message",
    [
        (["--out", "{t}/x"], "give exactly one of --voxels FILE or --trajectory FILE"),
        (["--voxels", "{t}/nope.npz", "--out", "{t}/x"], "nope.npz: voxel map not found"),
        (
            ["--grid", "2", "--voxels", "{t}/nope.npz", "--out", "{t}/x"],
            "--grid partitions a trajectory",
        ),
        (
            ["--trajectory", "{t}/missing.csv", "--out", "{t}/x"],
            "missing.csv: trajectory file not found",
        ),
        (
            ["--voxels", "{t}/bad.npz", "--out", "{t}/x"],
            "bad.npz: not a readable .npz occupancy file",
        ),
        (
            ["--voxels", "{t}/full.npz", "--out", "{t}/x"],
            "full.npz: no free space at least 0.3 m from obstacles",
        ),
        (
            ["--voxels", "{t}/full.npz", "--out", "{t}/x", "--height-band", "3"],
            "expected ZMIN,ZMAX",
        ),
    ],
)
def test_cli_build_graph_errors(cli, tmp_path, args, message):
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    Occupancy(np.ones((5, 5, 5), bool), 0.1, np.zeros(3)).save(tmp_path / "full.npz")
    r = cli("build-graph", *[a.format(t=tmp_path) for a in args])
    assert r.code == 2, r
    assert message in r.err and "Traceback" not in r.err
    assert not (tmp_path / "x").exists()


def test_multi_room_two_storey_map():
    from topocli.sim.floorplan import multi_room_map

    occ = multi_room_map((40, 96, 96), 0.1, rooms=(2, 2), storeys=2, seed=3)
    g = build_voxel_graph(occ, VoxelGraphParams())
    assert nx.is_connected(g.to_networkx())
    z = g.positions[:, 2]
    assert (z < 2.0).any() and (z > 2.0).any()
    for e in g.edges:
        assert _segment_clear(occ, g.positions[e.source], g.positions[e.target])
