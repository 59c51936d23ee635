"""The pybullet indoor simulator: occupancy agrees with rendered depth, flights are collision
free, labels are the nearest visible node, outputs are byte-identical per seed."""

import json
import math

import numpy as np
import pytest
from helpers import tree_digest

from topocli.core.freespace import segment_blocked
from topocli.data.native import load_dataset
from topocli.markers import marker_image
from topocli.sim.flight import FlightPlanner
from topocli.sim.indoor import IndoorPreset, generate_indoor_dataset
from topocli.sim.render import Camera, PybulletScene
from topocli.sim.scene import CLASSES, STYLES, generate_scene, scene_occupancy

TINY = IndoorPreset(
    image_size=32,
    train_scenes=1,
    tra_scenes=1,
    test_scenes=1,
    frames_per_scene=12,
    trt_frames=6,
    eval_frames=8,
    shift_frames=8,
    ph_frames=6,
    condition_frames=4,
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


@pytest.mark.parametrize("style", ["A", "B", "C", "P", "R"])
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
    # enough rays away from depth edges to test (furnished rooms seen from 0.5 m have many edges)
    assert total >= 150 and edges < 0.6 * (total + edges), (total, edges)
    assert agree / total >= 0.97, (style, agree, total, edges)


def test_flights_are_collision_free_and_labels_are_nearest_visible_nodes(indoor_dataset):
    ds = load_dataset(indoor_dataset)
    from topocli.core.occupancy import load_occupancy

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
                    if not segment_blocked(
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
    assert per_set["test-ph"] == {"environments": 1, "sequences": 1, "frames": 6}
    # the condition sets fly in the test scenes: same environment, same map
    assert per_set["test-night"] == {"environments": 1, "sequences": 1, "frames": 4}
    assert per_set["test-season"] == {"environments": 1, "sequences": 1, "frames": 4}
    styles = {e["id"]: e["style"] for e in doc["environments"]}
    assert styles == {
        "train-000": "A",
        "tra-000": "A",
        "test-000": "B",
        "shift-000": "C",
        "ph-000": "P",
    }
    sets = [s["set"] for e in doc["environments"] if e["id"] == "test-000" for s in e["sequences"]]
    assert sets == ["test", "test-night", "test-season"]
    assert doc["sets"].index("test-ph") < doc["sets"].index("test-shift")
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


def test_night_frames_are_darker_than_the_map_views(indoor_dataset):
    """test-night flies in the test scene under dim light: its frames are far darker than the
    map views of the same scene; test flights under the map's light are not."""
    from topocli.core.images import read_rgb

    ds = load_dataset(indoor_dataset)
    env = ds.environments["test-000"]
    views = np.mean([read_rgb(env.graph.view_path(i)).mean() for i in range(env.graph.n_micro)])
    by_set = {s.split: np.mean([read_rgb(r.rgb).mean() for r in s.records]) for s in env.sequences}
    assert by_set["test-night"] < 0.6 * views, (by_set, views)
    assert by_set["test"] > 0.75 * views, (by_set, views)


def test_condition_variants_keep_the_layout_and_change_what_they_say():
    from topocli.sim.scene import FURNITURE_CLASSES, condition_variant

    rng = np.random.default_rng(3)
    spec = generate_scene(rng, STYLES["B"])
    night = condition_variant(spec, STYLES["B"], np.random.default_rng(1), "night")
    assert night.ambient < spec.ambient and night.diffuse < spec.diffuse
    assert night.parts is spec.parts and night.textures is spec.textures
    season = condition_variant(spec, STYLES["B"], np.random.default_rng(1), "season")
    assert season.rooms == spec.rooms and season.doors == spec.doors
    assert len(season.quads) == len(spec.quads) and len(season.textures) == len(spec.textures)
    changed = [
        float(np.abs(a.astype(int) - b).mean())
        for a, b in zip(season.textures, spec.textures, strict=True)
    ]
    assert min(changed) > 2.0  # every texture repainted
    furn = lambda s: sorted(p.centre for p in s.parts if p.cls in FURNITURE_CLASSES)  # noqa: E731
    assert furn(season) != furn(spec)  # furniture moved
    doors = lambda s: [p.centre for p in s.parts if p.cls == "door"]  # noqa: E731
    assert doors(season) == doors(spec)
    with pytest.raises(ValueError, match="unknown condition"):
        condition_variant(spec, STYLES["B"], rng, "fog")


def test_photographic_textures_are_real_crops_and_tile_seamlessly():
    from topocli.sim.textures import PHOTO_TILE_PX, _seamless, tile

    for fam in ("photo-brick", "photo-grass", "photo-gravel"):
        t = tile(fam, np.random.default_rng(0)).astype(float)
        assert t.shape == (PHOTO_TILE_PX, PHOTO_TILE_PX, 3)
        assert t.std() > 8  # real texture, not a flat colour
    pic = tile("photo-picture", np.random.default_rng(0))
    assert pic.shape[:2] == (PHOTO_TILE_PX, PHOTO_TILE_PX)
    # Offset-and-blend on a ramp (the worst case: its two ends differ by the whole range):
    # where the tile repeats, neighbours differ by about one ramp step, not by the range.
    ramp = np.tile(np.linspace(0.0, 1.0, 64)[None, :, None], (64, 1, 3))
    ramp = ramp + ramp.transpose(1, 0, 2)
    tiled = _seamless(ramp)
    step_x = np.abs(np.diff(tiled, axis=1)).max()
    step_y = np.abs(np.diff(tiled, axis=0)).max()
    assert max(step_x, step_y) < 0.15  # no jump inside the tile either
    assert np.abs(tiled[:, 0] - tiled[:, -1]).max() <= step_x
    assert np.abs(tiled[0] - tiled[-1]).max() <= step_y
    assert np.abs(ramp[:, 0] - ramp[:, -1]).max() > 0.99  # what a plain crop would show


def test_graph_density_lands_in_the_band():
    """Layouts are redrawn until the graph has the band's micro-node count (the paper's 70 ± 10
    a scene); with no band the first layout is kept."""
    from topocli.sim.indoor import _draw_layout

    rng = np.random.default_rng(11)
    _, _, g, tries = _draw_layout({"env": "t", "band": (56, 84)}, rng, STYLES["A"])
    assert 56 <= g.n_micro <= 84 and tries >= 1
    _, _, g, tries = _draw_layout({"env": "t", "band": (40, 56)}, rng, STYLES["P"])
    assert 40 <= g.n_micro <= 56
    _, _, _, tries = _draw_layout({"env": "t", "band": None}, rng, STYLES["A"])
    assert tries == 1


def test_randomised_style_draws_its_own_appearance_per_scene_from_pools_test_styles_lack():
    """Style R (the ``diverse`` preset's training scenes): each scene's style is a draw from R's
    pools — seeded, different between scenes — and never uses a texture family that only the
    test styles (B, C, P) use; a fixed style is returned as it is."""
    from topocli.sim.scene import draw_style

    R = STYLES["R"]
    draws = [draw_style(R, np.random.default_rng(s)) for s in range(30)]
    assert draws[0] == draw_style(R, np.random.default_rng(0))  # seeded
    assert len({(d.wall_families, d.light_colour, d.hue) for d in draws}) == 30
    test_only = (
        set().union(*(set(STYLES[k].wall_families) | set(STYLES[k].floor_families) for k in "BCP"))
        - set(STYLES["A"].wall_families)
        - set(STYLES["A"].floor_families)
    )
    assert test_only  # checker, marble, diagonal, dots, noise, photo-grass, ...
    for d in draws:
        assert not d.randomised and d.name == "R"
        assert set(d.wall_families) <= set(R.wall_families) and len(d.wall_families) >= 2
        assert set(d.floor_families) <= set(R.floor_families) and d.floor_families
        assert not (set(d.wall_families) | set(d.floor_families)) & test_only
        assert set(d.furniture) <= set(R.furniture) and len(d.furniture) >= 3
        assert 0 <= d.hue[0] < d.hue[1] <= 1 and 0.35 <= d.ambient <= 0.7
        assert max(d.light_colour) == 1.0 and min(d.light_colour) >= 0.7
    spread = np.array([d.ambient for d in draws])
    assert spread.std() > 0.05  # the light varies between scenes
    assert draw_style(STYLES["A"], np.random.default_rng(0)) is STYLES["A"]
    spec = generate_scene(np.random.default_rng(5), R)
    assert spec.style == "R" and spec.light_colour != STYLES["A"].light_colour


def test_diverse_preset_changes_the_training_scenes_and_keeps_every_test_scene():
    """``diverse`` = ``default`` with style-R training scenes: the same plan, seed for seed, and
    the tasks of test, test-ph, test-night/season and test-shift are identical, so the two
    datasets' test sets are the same frames (a paired comparison of two trainings)."""
    from topocli.sim.indoor import INDOOR_PRESETS, plan_environments

    a = plan_environments(INDOOR_PRESETS["default"], seed=0)
    b = plan_environments(INDOOR_PRESETS["diverse"], seed=0)
    assert [t["env"] for t in a] == [t["env"] for t in b]
    for ta, tb in zip(a, b, strict=True):
        assert ta["flights"] == tb["flights"] and ta["band"] == tb["band"]
        assert ta["seed"].entropy == tb["seed"].entropy
        assert ta["seed"].spawn_key == tb["seed"].spawn_key
        trains = ta["env"].startswith(("train-", "tra-"))
        assert (ta["style"], tb["style"]) == (("A", "R") if trains else (ta["style"],) * 2)
    assert sum(t["style"] == "R" for t in b) == 110


def test_randomised_training_scenes_leave_the_test_scenes_byte_identical(tmp_path):
    """Simulated, not only planned: a style-R preset's test, test-shift and test-ph environments
    are byte for byte those of the same preset with style-A training scenes."""
    from dataclasses import replace

    generate_indoor_dataset(tmp_path / "a", TINY, seed=0, workers=1)
    generate_indoor_dataset(tmp_path / "r", replace(TINY, train_style="R"), seed=0, workers=1)
    for env in ("test-000", "shift-000", "ph-000"):
        assert tree_digest(tmp_path / "a/envs" / env) == tree_digest(tmp_path / "r/envs" / env)
    for env in ("train-000", "tra-000"):
        assert tree_digest(tmp_path / "a/envs" / env) != tree_digest(tmp_path / "r/envs" / env)
    scene = json.loads((tmp_path / "r/envs/train-000/scene.json").read_text())
    assert scene["style"] == "R"
