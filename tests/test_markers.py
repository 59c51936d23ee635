"""The thesis's visual markers: one drawing for the simulator and the detector, the detector on
drawn and rendered markers, region-of-interest tracking, and the lazy-teacher labelling."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from topocli.core.images import read_rgb, write_rgb
from topocli.markers import marker_image
from topocli.markers.detect import DetectorConfig, MarkerTracker, detect_markers
from topocli.markers.label import label_walk, walk_frames
from topocli.markers.pattern import bits_id, id_bits


def _paste(marker_id: int, px: int, at=(50, 100), shape=(240, 320), seed=0) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    noise = rng.uniform(60, 200, (shape[0] // 8, shape[1] // 8, 3)).astype(np.uint8)
    img = cv2.resize(noise, shape[::-1], interpolation=cv2.INTER_CUBIC)  # a textured wall
    y, x = at
    img[y : y + px, x : x + px] = marker_image(marker_id, px=px)
    return img


def test_id_bits_round_trip_and_range():
    assert all(bits_id(id_bits(i)) == i for i in range(512))
    assert id_bits(256)[0, 0] == 1 and id_bits(256).sum() == 1  # top-left cell is the high bit
    with pytest.raises(ValueError):
        id_bits(512)


@pytest.mark.parametrize("px", [40, 64, 150])
def test_every_drawn_marker_reads_back_with_its_id(px):
    ids = range(0, 512, 7)
    found = [detect_markers(_paste(i, px, seed=i)) for i in ids]
    assert [[d.id for d in f] for f in found] == [[i] for i in ids]
    # Distance from apparent size: a marker of 0.4 m filling px pixels at focal 160 px.
    d = found[0][0]
    assert d.distance == pytest.approx(0.4 * 160 / px * math.hypot(1, 30 / 160, 50 / 160), 0.06)


def test_rotated_views_and_clutter_are_not_read_as_markers():
    rng = np.random.default_rng(1)
    for _ in range(20):  # random rectangles and nested boxes, no marker
        img = rng.uniform(80, 220, (240, 320, 3)).astype(np.uint8)
        for _ in range(12):
            x, y = rng.integers(0, 280), rng.integers(0, 200)
            s = int(rng.integers(10, 60))
            img[y : y + s, x : x + s] = rng.integers(0, 255)
        assert detect_markers(img) == []
    # Two nested squares only (not three rings): not a marker.
    img = np.full((200, 200, 3), 255, np.uint8)
    img[40:160, 40:160] = 0
    img[50:150, 50:150] = 255
    img[70:130, 70:130] = 0
    img[80:120, 80:120] = 255
    assert detect_markers(img) == []


def test_tracker_scans_fully_every_20_frames_and_follows_the_marker_between():
    tracker = MarkerTracker(DetectorConfig())
    ids = []
    for k in range(45):
        ids.append([d.id for d in tracker(_paste(77, 60, at=(40 + k, 60 + 2 * k), seed=k))])
    assert ids == [[77]] * 45
    assert tracker.full_scans == 3  # frames 0, 20 and 40
    # A marker that appears between full scans is found at the next one.
    tracker = MarkerTracker(DetectorConfig())
    blank = np.full((240, 320, 3), 128, np.uint8)
    seen = [bool(tracker(blank if k < 5 else _paste(9, 60, seed=k))) for k in range(25)]
    assert seen == [False] * 20 + [True] * 5


def _render_views(size: int, markers: bool, seed: int = 3):
    from topocli.sim.camera import Camera
    from topocli.sim.render import PybulletScene
    from topocli.sim.scene import STYLES, generate_scene

    spec = generate_scene(np.random.default_rng(seed), STYLES["A"], markers=markers)
    return spec, PybulletScene(spec), Camera(width=size)


def test_rendered_markers_are_read_at_several_distances_and_angles():
    spec, scene, cam = _render_views(480, True)
    results = []
    with scene:
        for m in spec.markers:
            px, py, pz = m["position"]
            for dist in (1.0, 1.5):
                for ang in (0, 30, 45):
                    a = m["normal_yaw"] + math.radians(ang)
                    x, y = px + dist * math.cos(a), py + dist * math.sin(a)
                    rgb, depth, _ = scene.render((x, y, pz, math.atan2(py - y, px - x)), cam)
                    if abs(depth[cam.size // 2, cam.size // 2] - dist) > 0.05:
                        continue  # a wall or furniture between: not a visible view
                    results.append((m["id"], dist, detect_markers(rgb)))
    assert len(results) >= 12
    wrong = [
        (mid, [d.id for d in found])
        for mid, _, found in results
        if found and [d.id for d in found] != [mid]
    ]
    assert wrong == []
    read = [(mid, dist, found[0]) for mid, dist, found in results if found]
    assert len(read) >= 0.9 * len(results)
    for _, dist, det in read:
        assert det.distance == pytest.approx(dist, rel=0.1)


def test_no_markers_in_marker_free_renders():
    spec, scene, cam = _render_views(480, False, seed=5)
    rng = np.random.default_rng(0)
    with scene:
        for _ in range(15):
            x0, y0, x1, y1 = spec.rooms[int(rng.integers(len(spec.rooms)))]
            pose = (
                rng.uniform(x0 + 0.3, x1 - 0.3),
                rng.uniform(y0 + 0.3, y1 - 0.3),
                1.4,
                rng.uniform(-math.pi, math.pi),
            )
            assert detect_markers(scene.render(pose, cam)[0]) == []


def test_label_walk_labels_each_frame_with_the_last_marker_seen(tmp_path):
    walk = tmp_path / "walk"
    walk.mkdir()
    blank = np.full((240, 320, 3), 140, np.uint8)
    frames = [blank, _paste(5, 60), blank, blank, _paste(300, 60), blank]
    for k, img in enumerate(frames):
        write_rgb(walk / f"{k + 1}.png", img)  # 1.png … 6.png: natural order, not 1, 10, 2
    rows = label_walk(walk_frames(walk), DetectorConfig(rescan_every=1))
    assert [r.label for r in rows] == [None, 5, 5, 5, 300, 300]
    assert [r.seen for r in rows] == [(), (5,), (), (), (300,), ()]
    # The real-time schedule (full scans every 20 frames) finds neither: both appear between.
    assert [r.label for r in label_walk(walk_frames(walk))] == [None] * 6


def test_markers_cli_make_detect_label(cli, tmp_path):
    m = tmp_path / "m.png"
    r = cli("markers", "make", "123", "--out", m, "--px", "200")
    assert r.code == 0 and read_rgb(m).shape == (200, 200, 3)
    assert np.array_equal(read_rgb(m), marker_image(123, px=200))
    scene = tmp_path / "scene.png"
    write_rgb(scene, _paste(123, 64))
    r = cli("markers", "detect", scene, "--json", "--fov", "60")
    found = [json.loads(line) for line in r.out.splitlines() if line.startswith("{")]
    assert r.code == 0 and [f["id"] for f in found] == [123]
    walk = tmp_path / "walk"
    walk.mkdir()
    for k, img in enumerate([np.full((240, 320, 3), 90, np.uint8), _paste(42, 60), _paste(7, 60)]):
        write_rgb(walk / f"f{k:02d}.png", img)
    out = tmp_path / "labelled"
    r = cli("markers", "label", walk, "--out", out, "--rescan-every", "1")
    assert r.code == 0, r.err
    rows = list(csv.DictReader((out / "labels.csv").open()))
    assert [row["label"] for row in rows] == ["", "42", "7"]
    names = sorted(p.name for p in out.iterdir())
    assert names == [".topocli-manifest.json", "42", "7", "labels.csv", "labels.json"]
    # Its own output is replaced on a rerun with --overwrite; a user's folder is not.
    assert cli("markers", "label", walk, "--out", out).code == 2
    assert cli("markers", "label", walk, "--out", out, "--overwrite").code == 0
    other = tmp_path / "mine"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    r = cli("markers", "label", walk, "--out", other)
    assert r.code == 2 and "holds keep.txt, which topocli did not write" in r.err
    r = cli("markers", "label", walk, "--out", other, "--overwrite")
    assert r.code == 2 and (other / "keep.txt").exists()


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda p: p.mkdir(), "no images"),
        (lambda p: None, "not found"),
        (lambda p: p.write_text("x"), "neither a folder of images nor a video"),
        (
            lambda p: p.with_suffix(".mp4").write_bytes(b"\0" * 64),
            "cannot open this video|no frames",
        ),
    ],
)
def test_bad_walks_are_one_line_errors(cli, tmp_path, make, message):
    import re

    src = tmp_path / "walk"
    make(src)
    if not src.exists() and (tmp_path / "walk.mp4").exists():
        src = tmp_path / "walk.mp4"
    r = cli("markers", "label", src, "--out", tmp_path / "out")
    assert r.code == 2 and re.search(message, r.err) and "Traceback" not in r.err
    assert not (tmp_path / "out").exists()
