"""The aerial cross-view world: layout rules, the top-down tiles agree with the painted ground,
drone labels are the tile under the view centre, seasons change colours and keep geometry, and
a dataset is written in the native format, byte-identical per seed."""

import math

import numpy as np
import pytest
from helpers import tree_digest

from topocli.sim.aerial import (
    AerialPreset,
    generate_aerial_dataset,
    generate_town,
    label,
    paint_ground,
    render_drone,
    render_tile,
    scene_spec,
    spiral_flight,
    straight_flight,
    tile_of,
    view_centre,
)

TINY = AerialPreset(
    image_size=32,
    train_worlds=1,
    test_worlds=1,
    world_m=100.0,
    tile_m=50.0,
    train_frames=6,
    eval_frames=4,
)


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    a = a.astype(float).ravel() - a.mean()
    b = b.astype(float).ravel() - b.mean()
    return float(a @ b / np.sqrt((a @ a) * (b @ b)))


def test_town_layout_keeps_buildings_off_roads_and_out_of_the_river():
    for seed in range(4):
        lay = generate_town(np.random.default_rng(seed), 400.0)
        assert len(lay.buildings) > 20 and len(lay.trees) > 20
        assert {b["use"] for b in lay.blocks} >= {"town", "field"}
        for b in lay.buildings:
            x0, y0, x1, y1 = b["rect"]
            assert x1 - x0 > 2 and y1 - y0 > 2 and 3.5 <= b["height"] <= 60
            for r in lay.roads:  # no overlap with any road rectangle
                assert x1 <= r[0] or x0 >= r[2] or y1 <= r[1] or y0 >= r[3]


def test_top_down_tiles_show_the_painted_ground_north_up():
    """The reference camera 4 km up sees the ground raster of its tile, north at the top (the
    raster's row 0 is y = 0, so the image is the crop flipped upside down) — and not a mirrored
    or another tile's ground."""
    import cv2

    from topocli.sim.render import PybulletScene

    p = AerialPreset(world_m=200.0, tile_m=50.0, image_size=64)
    lay = generate_town(np.random.default_rng(3), p.world_m)
    lay.buildings, lay.trees, lay.cars = [], [], []  # the ground alone
    ground = paint_ground(lay, "summer", p.gsd_m)
    tpx = int(p.tile_m / p.gsd_m)
    scores = []
    with PybulletScene(scene_spec(lay, "summer", p.gsd_m, p.tile_m)) as scene:
        for j in range(4):
            for i in range(4):
                img = render_tile(scene, i, j, p)
                crop = ground[j * tpx : (j + 1) * tpx, i * tpx : (i + 1) * tpx]
                crop = cv2.resize(crop, (64, 64), interpolation=cv2.INTER_AREA)
                other = ground[
                    ((j + 2) % 4) * tpx : ((j + 2) % 4 + 1) * tpx, i * tpx : (i + 1) * tpx
                ]
                other = cv2.resize(other, (64, 64), interpolation=cv2.INTER_AREA)
                scores.append(
                    [_corr(img, c) for c in (crop[::-1], crop, crop[:, ::-1], other[::-1])]
                )
    right, unflipped, mirrored, elsewhere = np.mean(scores, axis=0)
    assert right > 0.8
    assert right > max(unflipped, mirrored, elsewhere) + 0.2


def test_labels_are_the_tile_under_the_view_centre():
    pose = (10.0, 20.0, 50.0, 0.0, math.radians(45))  # looking east, 45° down
    assert view_centre(pose) == pytest.approx((60.0, 20.0))
    p = AerialPreset(world_m=200.0, tile_m=50.0)
    assert tile_of((60.0, 20.0), 200.0, 50.0) == 1 and tile_of((60.0, 60.0), 200.0, 50.0) == 5
    assert tile_of((-1.0, 20.0), 200.0, 50.0) == -1 and tile_of((60.0, 200.5), 200.0, 50.0) == -1
    assert label(pose, p) == (1, 1)
    assert label((10.0, 20.0, 50.0, math.pi, math.radians(45)), p) == (-1, -1)  # off the map
    p4 = AerialPreset(world_m=200.0, tile_m=50.0, headings=4)
    # micro views of a tile: image-up north (yaw π/2), then rotated by 90° steps
    assert label(pose, p4) == (1 * 4 + 3, 1)  # heading east = up rotated by 270°
    north = (60.0, 0.0, 50.0, math.pi / 2, math.radians(45))
    assert label(north, p4) == (5 * 4 + 0, 5)


def test_spirals_circle_their_point_and_passes_fly_straight():
    p = AerialPreset()
    rng = np.random.default_rng(0)
    spiral = spiral_flight(rng, p, 30)
    centres = np.array([view_centre(q) for q in spiral])
    assert np.ptp(centres, axis=0).max() < 1e-6  # aimed at one point all along
    assert spiral[0][2] == pytest.approx(p.altitude_m[1]) and spiral[-1][2] == pytest.approx(
        p.altitude_m[0]
    )
    pitches = np.degrees([q[4] for q in spiral])
    assert pitches.min() >= 30 - 1e-9 and pitches.max() <= 60 + 1e-9
    line = np.array(straight_flight(rng, p, 20))
    assert np.ptp(line[:, 2]) == 0 and np.ptp(line[:, 3]) == 0 and np.ptp(line[:, 4]) == 0
    step = np.diff(line[:, :2], axis=0)
    heading = np.arctan2(step[:, 1], step[:, 0])
    assert np.allclose(np.cos(heading - line[0, 3]), 1.0)  # looking along the track


def test_autumn_repaints_the_world_and_keeps_its_geometry():
    from topocli.sim.render import PybulletScene

    lay = generate_town(np.random.default_rng(1), 200.0)
    summer, autumn = (scene_spec(lay, s, 0.3125, 50.0) for s in ("summer", "autumn"))
    assert [q.corners.tolist() for q in summer.quads] == [q.corners.tolist() for q in autumn.quads]
    assert [p.centre for p in summer.parts] == [p.centre for p in autumn.parts]
    trees = [
        (a.rgb, b.rgb)
        for a, b in zip(summer.parts, autumn.parts, strict=True)
        if a.shape == "sphere"
    ]
    assert trees and all(a[1] > a[0] and b[0] > b[1] for a, b in trees)  # green → orange
    assert autumn.light_direction != summer.light_direction and autumn.ambient < summer.ambient
    pose = (100.0, 20.0, 60.0, math.pi / 2, math.radians(40))
    with PybulletScene(summer) as s1, PybulletScene(autumn) as s2:
        a, b = render_drone(s1, pose, 48), render_drone(s2, pose, 48)
    assert np.abs(a.astype(int) - b).mean() > 8  # the same view, another season


def test_aerial_dataset_is_native_and_byte_identical_per_seed(tmp_path):
    from topocli.data.native import load_dataset

    generate_aerial_dataset(tmp_path / "a", TINY, seed=0, workers=1)
    generate_aerial_dataset(tmp_path / "b", TINY, seed=0, workers=2)
    assert tree_digest(tmp_path / "a") == tree_digest(tmp_path / "b")
    ds = load_dataset(tmp_path / "a")
    assert set(ds.sets) == {"train", "tr-t", "test", "test-shift"}
    g = ds.environments["train-000"].graph
    assert g.n_macro == 4 and g.n_micro == 4 and len(g.edges) == 4  # 2 × 2 tiles, 4-neighbours
    assert all(e.kind == "adjacent" and e.length == 50.0 for e in g.edges)
    labelled = [r for s in ds.sequences(["train", "test"]) for r in s.records if r.gt_macro >= 0]
    assert len(labelled) >= 8
    for s in ds.sequences(["test-shift"]):
        assert s.env_id.startswith("test-")  # the unseen worlds, flown in autumn


def test_simulate_cli_aerial_presets_and_errors(cli, tmp_path):
    r = cli("simulate", "--world", "aerial", "--preset", "paper", "--out", str(tmp_path / "x"))
    assert r.code == 2 and "--world aerial has presets" in r.err and "Traceback" not in r.err
    r = cli("simulate", "--world", "aerial", "--markers", "--out", str(tmp_path / "y"))
    assert r.code == 2 and "indoor world" in r.err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
