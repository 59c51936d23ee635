"""The pybullet indoor simulator: occupancy agrees with rendered depth, flights are collision
free, labels are the nearest visible node, outputs are byte-identical per seed."""

import json
import math

import numpy as np
import pytest
from conftest import tree_digest

from topocli.data.native import load_dataset
from topocli.graph.voxels import _segment_blocked
from topocli.sim.flight import FlightPlanner
from topocli.sim.indoor import IndoorPreset, generate_indoor_dataset
from topocli.sim.render import Camera, PybulletScene
from topocli.sim.scene import CLASSES, STYLES, generate_scene, scene_occupancy
from topocli.sim.textures import marker_image

TINY = IndoorPreset(
    image_size=32,
    train_scenes=1,
    tra_scenes=1,
    test_scenes=1,
    frames_per_scene=12,
    trt_frames=6,
    eval_frames=8,
    shift_frames=8,
)


@pytest.fixture(scope="module")
def indoor_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("indoor") / "ds"
    generate_indoor_dataset(out, TINY, seed=0, workers=1, markers=True)
    return out


def _march(occ, eye, direction, max_d=30.0):
    step = occ.voxel_size / 4
    d = np.arange(step, max_d, step)
    pts = eye[None] + d[:, None] * direction[None]
    ijk = np.floor((pts - occ.origin) / occ.voxel_size).astype(int)[:, ::-1]
    inside = np.all((ijk >= 0) & (ijk < np.array(occ.occupied.shape)), axis=1)
    hit = ~inside
    hit[inside] = occ.occupied[tuple(ijk[inside].T)]
    k = int(np.argmax(hit))
    return d[k] if hit[k] else np.inf


@pytest.mark.parametrize("style", ["A", "B", "C"])
def test_occupancy_matches_rendered_depth(style):
    """Per sampled pixel ray away from depth edges (silhouettes, where a ray grazes a thin part
    and voxelisation decides): no occupied voxel before the rendered surface, and an occupied
    voxel within a voxel diagonal of the rendered surface point. "Before" uses the strict
    (centre-sampled) voxels, "surface" the conservative ones the planner and graphs use."""
    from scipy import ndimage as ndi

    rng = np.random.default_rng(7)
    spec = generate_scene(rng, STYLES[style])
    cam = Camera(48)
    with PybulletScene(spec) as scene:
        occ = scene_occupancy(spec)
        strict = scene_occupancy(spec, conservative=False)
        vs = occ.voxel_size
        to_solid = (
            ndi.distance_transform_edt(~occ.occupied) * vs
        )  # metres to the nearest occupied voxel
        tol = vs * math.sqrt(3)
        poses = FlightPlanner(occ).fly(rng, 6)
        agree, total, edges = 0, 0, 0
        for x, y, z, yaw in poses:
            eye = np.array([x, y, z])
            _, depth, sem = scene.render((x, y, z, yaw), cam)
            spread = ndi.maximum_filter(depth, size=3) - ndi.minimum_filter(depth, size=3)
            fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
            right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
            up = np.array([0.0, 0.0, 1.0])
            for v in range(2, 48, 6):
                for u in range(2, 48, 6):
                    assert sem[v, u] != CLASSES["none"], "closed rooms: every ray hits something"
                    if spread[v, u] > 0.25:
                        edges += 1
                        continue
                    ray = fwd + (u + 0.5 - 24) / cam.focal * right - (v + 0.5 - 24) / cam.focal * up
                    rendered = depth[v, u] * np.linalg.norm(ray)
                    direction = ray / np.linalg.norm(ray)
                    hit = eye + direction * rendered
                    ijk = tuple(np.floor((hit - occ.origin) / vs).astype(int)[::-1])
                    surface_in_map = to_solid[ijk] <= tol
                    nothing_before = _march(strict, eye, direction) >= rendered - tol
                    total += 1
                    agree += bool(surface_in_map and nothing_before)
    assert edges < (total + edges) / 3
    assert agree / total >= 0.97, (style, agree, total, edges)


def test_flights_are_collision_free_and_labels_are_nearest_visible_nodes(indoor_dataset):
    ds = load_dataset(indoor_dataset)
    from topocli.data.occupancy import load_occupancy

    for env in ds.environments.values():
        occ = load_occupancy(env.occupancy_path)
        g = env.graph
        for seq in env.sequences:
            for r in seq.records:
                p = np.array(r.pose[:3])
                ijk = np.floor((p - occ.origin) / occ.voxel_size).astype(int)[::-1]
                assert not occ.occupied[tuple(ijk)], (env.id, r.index)
                # Nearest macro node with an obstacle-free line of sight:
                order = np.argsort(np.linalg.norm(g.positions - p, axis=1), kind="stable")
                visible = [
                    m
                    for m in order
                    if not _segment_blocked(
                        occ.occupied, occ.origin, occ.voxel_size, p, g.positions[m]
                    )
                ]
                assert visible and r.gt_macro == visible[0], (env.id, r.index)
                views = [v for v in g.macro_nodes[r.gt_macro].views]
                best = min(views, key=lambda v: abs(math.remainder(v.yaw - r.pose[3], 2 * math.pi)))
                assert r.gt_micro == best.id


def test_dataset_counts_sets_and_markers(indoor_dataset):
    doc = json.loads((indoor_dataset / "dataset.json").read_text())
    per_set = doc["counts"]["per_set"]
    assert per_set["train"]["frames"] == 12 and per_set["tr-t"]["frames"] == 6
    assert per_set["test"]["frames"] == 8 and per_set["test-shift"]["environments"] == 1
    styles = {e["id"]: e["style"] for e in doc["environments"]}
    assert styles == {"train-000": "A", "tra-000": "A", "test-000": "B", "shift-000": "C"}
    scene = json.loads((indoor_dataset / "envs" / "test-000" / "scene.json").read_text())
    assert scene["markers"] and all(0 <= m["id"] < 512 for m in scene["markers"])
    g = load_dataset(indoor_dataset).environments["test-000"].graph
    assert g.meta["source"] == "voxels" and g.modalities == frozenset({"rgb", "depth", "semantics"})
    assert all(len(m.views) == 4 for m in g.macro_nodes)


def test_same_seed_byte_identical_whatever_the_workers(indoor_dataset, tmp_path):
    generate_indoor_dataset(tmp_path / "again", TINY, seed=0, workers=2, markers=True)
    assert tree_digest(tmp_path / "again") == tree_digest(indoor_dataset)


def test_marker_encodes_nine_bits():
    img = marker_image(0b101000011, px=96)[:, :, 0]
    u = 96 / 16
    centres = [
        (int(6 * u + (r + 0.5) * 4 * u / 3), int(6 * u + (c + 0.5) * 4 * u / 3))
        for r in range(3)
        for c in range(3)
    ]
    bits = "".join("1" if img[y, x] == 0 else "0" for y, x in centres)
    assert bits == "101000011"
    # Three concentric rings: along the middle row, the outer 7 units alternate black and white.
    row = img[48, : int(7 * u)]
    assert (
        (row[int(1.5 * u)] == 0)
        and (row[int(2.5 * u)] == 255)
        and (row[int(3.5 * u)] == 0)
        and (row[int(5.5 * u)] == 0)
    )
