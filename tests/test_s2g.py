"""Semantic scene graphs (topocli.features.scene_graph), the s2g place classifiers and the
multi-view Bayes filter with reciprocal rank fusion (topocli.methods.temporal.rrf)."""

import dataclasses
import json
import math
import warnings

import numpy as np
import pytest
from helpers import Replay, make_graph, spy_calls

from topocli.backends import create_backend
from topocli.core.images import write_semantics
from topocli.data.model import Frame
from topocli.features.scene_graph import (
    N_CODES,
    SceneGraphConfig,
    build_scene_graph,
    category_lookup,
    graph_arrays,
    histogram,
    node_features,
)
from topocli.graph.io import save_graph
from topocli.graph.model import Edge, MacroNode, MicroNode, TopoGraph
from topocli.methods.temporal import RRFConfig, RRFLocalizer, reciprocal_ranks, rrf
from topocli.methods.temporal.rrf import MotionModel, relative_pose

INDOOR = category_lookup("indoor")
WALL, FLOOR, CEILING, DOOR, TABLE, PLANT, PICTURE = 1, 2, 3, 4, 5, 9, 11


def label_image() -> np.ndarray:
    """90 × 90: ceiling on top (rows 0–29), wall in the middle band with a door in its left third
    and a picture in its right third, floor below (rows 60–89) with a table blob."""
    img = np.full((90, 90), WALL, dtype=np.int32)
    img[:30] = CEILING
    img[60:] = FLOOR
    img[30:60, 0:30] = DOOR
    img[35:55, 65:85] = PICTURE
    img[70:80, 40:50] = TABLE
    return img


def test_scene_graph_of_a_label_image_has_the_expected_nodes_edges_and_codes():
    sg = build_scene_graph(label_image(), INDOOR, SceneGraphConfig(merge=False))
    cats = ["sky", "tree", "building", "pole", "road", "sign", "other"]
    by_cat = {cats[c]: k for k, c in enumerate(sg.category)}
    # ceiling→sky, wall→building, door→sign, picture→sign (two regions), floor→road, table→other
    assert sorted(cats[c] for c in sg.category) == [
        "building", "other", "road", "sign", "sign", "sky"
    ]  # fmt: skip
    area = dict(zip([cats[c] for c in sg.category], sg.area, strict=True))
    assert area["sky"] == 2700 and area["road"] == 2700 - 100 and area["other"] == 100
    # Range bins from the area share (150 K / 50 K of 616 × 808 = 30.1 % / 10.0 %):
    # sky 33 % → short (0); the door 900 px = 11 % → medium (1); the table 1.2 % → long (2)
    assert sg.range_bin[by_cat["sky"]] == 0 and sg.range_bin[by_cat["other"]] == 2
    door = [k for k in range(sg.n_nodes) if cats[sg.category[k]] == "sign" and sg.area[k] == 900]
    assert len(door) == 1 and sg.range_bin[door[0]] == 1
    # Bearing: centroid cell on the 3 × 3 grid (row-major)
    assert sg.bearing[by_cat["sky"]] == 1  # top middle
    assert sg.bearing[door[0]] == 3  # middle left
    assert sg.bearing[by_cat["other"]] == 7  # bottom middle
    # BRS code = category × 27 + range × 9 + bearing
    assert sg.codes[by_cat["sky"]] == 0 * 27 + 0 * 9 + 1
    assert sg.codes[door[0]] == 5 * 27 + 1 * 9 + 3
    # Edges: sky–wall, sky–door, wall–door, wall–picture, wall–floor, door–floor, floor–table
    names = {k: cats[sg.category[k]] for k in range(sg.n_nodes)}
    names[door[0]] = "door"
    got = {tuple(sorted((names[a], names[b]))) for a, b in sg.edges}
    assert got == {
        ("building", "sky"), ("door", "sky"), ("building", "door"), ("building", "sign"),
        ("building", "road"), ("door", "road"), ("other", "road"),
    }  # fmt: skip
    assert sg.bits() == (8 * 6, 15)


def test_region_merging_drops_small_regions_and_scales_with_the_image():
    img = label_image()
    img[5:7, 5:7] = PLANT  # 4 px: above 100 / 497,728 of 8,100 px (1.6 px), below 1,000 (16 px)
    full = build_scene_graph(img, INDOOR, SceneGraphConfig(merge=False))
    merged = build_scene_graph(img, INDOOR, SceneGraphConfig(merge=True))
    assert full.n_nodes == 7 and merged.n_nodes == 6
    assert 1 in full.category and 1 not in merged.category  # the "tree" (plant) is gone
    # Thresholds are shares of the image: the same scene at 4 × the resolution, the same graph
    big = np.kron(img, np.ones((4, 4), dtype=np.int32))
    assert build_scene_graph(big, INDOOR, SceneGraphConfig(merge=True)).n_nodes == 6
    img[5:11, 5:11] = PLANT  # 36 px = 0.44 % of the image, above RM's 0.2 %: kept
    assert build_scene_graph(img, INDOOR, SceneGraphConfig(merge=True)).n_nodes == 7


def test_descriptors_and_topologies():
    sg = build_scene_graph(label_image(), INDOOR, SceneGraphConfig(merge=False))
    brs = node_features(sg, "brs")
    assert brs.shape == (6, N_CODES) and (brs.sum(1) == 1).all()
    assert (brs.argmax(1) == sg.codes).all()
    s = node_features(sg, "s")
    assert s.shape == (6, 7) and (s.argmax(1) == sg.category).all()
    brs3 = node_features(sg, "b-r-s")
    assert brs3.shape == (6, 19) and (brs3.sum(1) == 3).all()
    x, e = graph_arrays(sg, "brs", "image")
    assert x.shape == (1, N_CODES) and len(e) == 0
    assert (x[0] == histogram(sg, "brs")).all() and x.sum() == 6


def test_cityscapes_table_is_the_papers():
    lut = category_lookup("cityscapes")
    cats = ["sky", "tree", "building", "pole", "road", "sign", "other"]
    assert [cats[c] for c in lut[[0, 1, 2, 3, 5, 6, 7, 8, 9, 10, 13]]] == [
        "road", "road", "building", "other", "pole", "sign", "sign", "tree", "other", "sky",
        "other",
    ]  # fmt: skip


def test_rrf_of_two_rank_lists_equals_a_hand_computation():
    a = np.array([0.9, 0.5, 0.1, 0.7])  # ranks 1, 3, 4, 2
    b = np.array([0.2, 0.8, 0.6, 0.6])  # ranks 4, 1, 2, 2 (a tie shares the best rank)
    k = 60
    want = [1 / 61 + 1 / 64, 1 / 63 + 1 / 61, 1 / 64 + 1 / 62, 1 / 62 + 1 / 62]
    assert rrf([a, b], k) == pytest.approx(want)
    assert reciprocal_ranks(b, 0) == pytest.approx([1 / 4, 1, 1 / 2, 1 / 2])


def line_graph(n: int = 6, views: int = 4):
    """Places 1 m apart along x, each with views at 0, 90, 180, 270 degrees."""
    return make_graph(n, [(i, i + 1) for i in range(n - 1)], views=views)


def test_motion_model_moves_hypotheses_by_the_odometry_in_their_own_heading():
    g = line_graph()
    mm = MotionModel(g)
    # The camera was 2 m behind itself (dx = -2 in its frame), same heading.
    implied = mm.implied(-2.0, 0.0, 0.0)
    # a hypothesis at place 4 facing +x (micro 16) was at place 2 facing +x (micro 8)
    assert implied[16] == 8
    # at place 1 facing -x (micro 6: yaw 180°) it was at place 3, still facing -x (micro 14)
    assert implied[6] == 14
    # at place 0 facing +x it was 2 m off the map's end: beyond 1.5 × the 1 m edges, no source
    assert implied[0] == -1
    # a quarter turn: the camera then faced +90° relative to now
    turned = mm.implied(0.0, 0.0, math.pi / 2)
    assert (
        turned[mm.members[3, 0]] == mm.members[3, 1]
        and turned[mm.members[3, 3]] == mm.members[3, 0]
    )
    then = relative_pose((4.0, 0.0, 0.0, 0.0), (2.0, 0.0, 0.0, 0.0))
    assert then == pytest.approx((-2.0, 0.0, 0.0))


def test_rrf_wrapper_fuses_the_last_views_moved_by_the_odometry():
    g = line_graph()
    n = g.n_micro
    rng = np.random.default_rng(0)
    rows = rng.normal(size=(3, n))
    # Every frame faces +x and moves 1 m forward: places 1, 2, 3; micro 4 · place faces +x.
    poses = [(1.0 + t, 0.0, 0.0, 0.0) for t in range(3)]
    wrap = RRFLocalizer(Replay(rows), RRFConfig(length=3, spacing=0.5, resolution=100.0))
    wrap.prepare(g)
    wrap.reset()
    out = [
        wrap.step(Frame(rgb=np.zeros((1, 1, 3), np.uint8), pose=p, index=t))
        for t, p in enumerate(poses)
    ]
    rr = [reciprocal_ranks(r, 60) for r in rows]
    # Hypothesis "place 3 facing +x" (micro 12) was at place 2 (micro 8), then place 1 (micro 4)
    assert out[2].scores[12] == pytest.approx(rr[2][12] + rr[1][8] + rr[0][4], rel=1e-6)
    # Without motion, the same micro node's ranks are summed
    still = RRFLocalizer(Replay(rows), RRFConfig(length=3, spacing=0.0, motion="none"))
    still.prepare(g)
    still.reset()
    last = [still.step(Frame(rgb=np.zeros((1, 1, 3), np.uint8), pose=p)) for p in poses][-1]
    assert last.scores == pytest.approx(rrf(list(rows), 60).astype(np.float32), rel=1e-6)
    # length 1 is the backend's own ranking
    one = RRFLocalizer(Replay(rows), RRFConfig(length=1))
    one.prepare(g)
    assert one.step(Frame(rgb=np.zeros((1, 1, 3), np.uint8), pose=poses[0])).ranking[0] == int(
        np.argmax(rows[0])
    )


def test_rrf_wrapper_keeps_views_at_least_spacing_metres_apart():
    g = line_graph()
    rows = np.random.default_rng(1).normal(size=(5, g.n_micro))
    wrap = RRFLocalizer(Replay(rows), RRFConfig(length=4, spacing=1.0))
    wrap.prepare(g)
    for t in range(5):  # 0.4 m steps: views kept at 0, 1.2 (three steps), and the current one
        wrap.step(Frame(rgb=np.zeros((1, 1, 3), np.uint8), pose=(0.4 * t, 0.0, 0.0, 0.0)))
    assert [round(p[0], 1) for p, _ in wrap._views] == [1.2, 0.0]


def semantic_map(root, n_places: int = 4, size: int = 48, seed: int = 3) -> TopoGraph:
    """A line of places whose four views each show a different layout of regions."""
    rng = np.random.default_rng(seed)
    classes = [WALL, FLOOR, CEILING, DOOR, TABLE, PLANT, PICTURE, 10]
    macros = []
    for i in range(n_places):
        views = []
        for k in range(4):
            img = np.full((size, size), WALL, dtype=np.int32)
            for _ in range(4):
                y, x = rng.integers(0, size - 16, 2)
                h, w = rng.integers(8, 16, 2)
                img[y : y + h, x : x + w] = rng.choice(classes)
            rel = f"images/{4 * i + k:03d}_sem.png"
            write_semantics(root / rel, img)
            views.append(MicroNode(id=4 * i + k, macro=i, yaw=k * math.pi / 2, semantics=rel))
        macros.append(MacroNode(id=i, position=(float(i), 0.0, 0.0), kind="keyframe", views=views))
    g = TopoGraph(macros, [Edge(i, i + 1, 1.0) for i in range(n_places - 1)], root=root)
    save_graph(g, root)
    return g


@pytest.mark.parametrize("spec", ["s2g", "s2g:knn", "s2g:nbnn", "s2g:s", "s2g:b-r-s", "s2g:image"])
def test_s2g_recognises_the_places_of_the_map_it_fitted_on(tmp_path, spec):
    g = semantic_map(tmp_path)
    loc = create_backend(spec, params={"s2g": {"epochs": 60}})
    loc.prepare(g)
    right = 0
    for i in range(g.n_micro):
        pred = loc.step(
            Frame(rgb=np.zeros((48, 48, 3), np.uint8), semantics=g.load_view(i, "semantics"))
        )
        right += g.macro_of[pred.ranking[0]] == g.macro_of[i]
    # 16 views of 4 places: the classifiers know their training views; chance is 4 of 16
    floor = {"s2g:nbnn": 8, "s2g:s": 8}.get(spec, 14)
    assert right >= floor, (spec, right)
    assert loc.stats.samples == g.n_micro * 16 and len(loc.stats.nodes) == g.n_micro


def test_s2g_gcn_is_deterministic_and_depends_on_the_edges(tmp_path):
    g = semantic_map(tmp_path)
    sem = g.load_view(5, "semantics")
    frame = Frame(rgb=np.zeros((48, 48, 3), np.uint8), semantics=sem)
    from topocli_s2g import localizer as s2g_localizer

    a, b = create_backend("s2g"), create_backend("s2g")
    a.prepare(g)
    s2g_localizer._MAP_FITS.clear()  # b fits anew (not the fit a left in the cache)
    b.prepare(g)
    assert np.array_equal(a.step(frame).scores, b.step(frame).scores)
    sg = a.scene_graph(sem)
    assert len(sg.edges) > 0
    from topocli_s2g.localizer import collate

    x, e = graph_arrays(sg)
    with_edges = a.net(*collate([(x, e)]))
    without = a.net(*collate([(x, np.zeros((0, 2), dtype=np.int64))]))
    assert not np.allclose(with_edges.detach().numpy(), without.detach().numpy())


def test_a_map_fitted_once_serves_every_row_with_the_same_settings(tmp_path, monkeypatch):
    """s2g and s2g+rrf in one compare fit each map once: the second row's fit is the first's
    (the same scores as a fit of its own), and a change of seed, setting or map fits anew."""
    from topocli_s2g import localizer as s2g_localizer

    monkeypatch.setattr(s2g_localizer, "_MAP_FITS", {})
    fits = spy_calls(monkeypatch, s2g_localizer.S2GLocalizer, "_fit_gcn", lambda self, _: self.seed)
    g = semantic_map(tmp_path / "a")
    frame = Frame(rgb=np.zeros((48, 48, 3), np.uint8), semantics=g.load_view(5, "semantics"))
    first, wrapped = create_backend("s2g"), create_backend("s2g+rrf")
    first.prepare(g)
    wrapped.prepare(g)
    assert fits == [0]
    assert wrapped.inner.stats == first.stats and wrapped.inner.net is not first.net
    assert np.array_equal(first.step(frame).scores, wrapped.inner.step(frame).scores)
    own = create_backend("s2g")
    s2g_localizer._MAP_FITS.clear()
    own.prepare(g)
    assert np.array_equal(own.step(frame).scores, first.step(frame).scores)
    create_backend("s2g", seed=1).prepare(g)
    create_backend("s2g", params={"s2g": {"hidden": 32}}).prepare(g)
    create_backend("s2g").prepare(semantic_map(tmp_path / "b", seed=1))
    assert fits == [0, 0, 1, 0, 0]
    assert len(s2g_localizer._MAP_FITS) == 4
    monkeypatch.setattr(s2g_localizer, "MAP_FITS_KEPT", 2)
    create_backend("s2g", seed=2).prepare(g)
    assert len(s2g_localizer._MAP_FITS) == 2  # the oldest go first


def test_crops_keep_class_ids(tmp_path):
    from topocli_s2g.localizer import crop_views

    img = label_image()
    crops = crop_views(img, 5, 0.7, np.random.default_rng(0))
    assert all(c.shape == img.shape and set(np.unique(c)) <= set(np.unique(img)) for c in crops)
    assert any(not np.array_equal(c, img) for c in crops)


def test_compare_with_fusion_adds_fused_rows_and_a_segmenter_replaces_semantics(
    tiny_dataset, tmp_path, cli
):
    import json

    import torch

    r = cli("compare", tiny_dataset, "--backends", "s2g:knn,sad", "--fusion", "rrf",
            "--set", "test", "--format", "json", "--out", tmp_path / "cmp")  # fmt: skip
    assert r.code == 0, r
    rows = json.loads((tmp_path / "cmp" / "results.json").read_text())["backends"]
    assert [row["spec"] for row in rows] == ["s2g:knn", "s2g:knn+rrf", "sad", "sad+rrf"]

    class Seg(torch.nn.Module):  # walls where the image is bright, floor elsewhere
        def forward(self, x):
            return torch.where(x.mean(1) > 0.4, 1, 2)

    seg = tmp_path / "seg.pt"
    with warnings.catch_warnings():  # TorchScript is deprecated; users' models still come in it
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.save(torch.jit.script(Seg()), seg)
    r = cli("localize", "--backend", "s2g:knn", tiny_dataset, "--set", "test",
            "--segmenter", seg, "--out", tmp_path / "p")  # fmt: skip
    assert r.code == 0, r
    bad = tmp_path / "bad.pt"
    bad.write_text("not a model")
    r = cli("localize", "--backend", "s2g", tiny_dataset, "--set", "test", "--segmenter", bad)
    assert r.code == 2 and f"{bad}: not a TorchScript segmenter" in r.err
    r = cli("localize", "--backend", "sad", tiny_dataset, "--set", "test", "--segmenter", seg)
    assert r.code == 2 and "--segmenter: none of sad reads a segmenter" in r.err


def test_fused_row_uses_only_odometry_not_positions(tiny_dataset):
    """Shifting every pose of a sequence by a constant (the same odometry) changes nothing."""
    from topocli.data.native import load_dataset
    from topocli.eval.runner import run_backend

    ds = load_dataset(tiny_dataset)
    seq = ds.sequences(["test"])[0]
    base = run_backend(create_backend("sad+rrf"), ds, [seq]).sequences[0].ranking
    shifted = [
        dataclasses.replace(r, pose=(r.pose[0] + 7.0, r.pose[1] - 3.0, r.pose[2], r.pose[3]))
        for r in seq.records
    ]
    seq.records = shifted
    moved = run_backend(create_backend("sad+rrf"), ds, [seq]).sequences[0].ranking
    assert np.array_equal(base, moved)
    # every frame's top choice is a micro node of the map, and the odometry did move the
    # hypotheses (without it the rankings differ), so the invariance above is not vacuous
    assert ((base[:, 0] >= 0) & (base[:, 0] < ds.env_of(seq).graph.n_micro)).all()
    still = create_backend("sad+rrf", params={"rrf": {"motion": "none"}})
    assert not np.array_equal(base, run_backend(still, ds, [seq]).sequences[0].ranking)


def test_motion_model_carries_the_true_state_back_to_the_true_node(tiny_dataset_master):
    """The state nearest a frame's true pose, moved back by the odometry to a frame 5 steps
    earlier, sees that frame's ground-truth place (93 % on the tiny world; 83 % on the default
    benchmark's test set, whose places are 2.4 m apart)."""
    from scipy.spatial import cKDTree

    from topocli.data.native import load_dataset

    ds = load_dataset(tiny_dataset_master)
    hit = total = 0
    for seq in ds.sequences(["test", "tr-t", "tr-a"]):
        g = ds.env_of(seq).graph
        mm = MotionModel(g)
        states = cKDTree(np.c_[mm.pos, 0.3 * np.cos(mm.yaw), 0.3 * np.sin(mm.yaw)])
        for now, then in zip(seq.records[5:], seq.records[:-5], strict=True):
            x, y, _, yaw = now.pose
            k = states.query([x, y, 0.3 * np.cos(yaw), 0.3 * np.sin(yaw)])[1]
            src = mm.implied(*relative_pose(now.pose, then.pose))[k]
            hit += src >= 0 and g.macro_of[src] == then.gt_macro
            total += 1
    assert total > 40 and hit / total >= 0.85


def test_rrf_with_odometry_refuses_frames_without_poses(cli, tiny_dataset):
    """Without poses the motion model would keep every hypothesis on its node while the camera
    moves (the real rtabmap loop: NetVLAD 0.48 → 0.11 MNA); refuse it before any work."""
    import csv

    for path in (tiny_dataset / "envs").glob("*/sequences/*/frames.csv"):
        rows = list(csv.DictReader(path.open()))
        for row in rows:
            row.update(x="", y="", z="", yaw="")
        with path.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    r = cli("localize", "--backend", "sad+rrf", tiny_dataset, "--set", "test",
            "--out", tiny_dataset.parent / "loc")  # fmt: skip
    assert r.code == 2 and "needs pose" in r.err and str(tiny_dataset) in r.err
    assert "Traceback" not in r.err and len(r.err.strip().splitlines()) <= 2
    # compare keeps the other rows and marks the fused one failed with the reason.
    out = tiny_dataset.parent / "cmp"
    r = cli(
        "compare",
        tiny_dataset,
        "--set",
        "test",
        "--backends",
        "sad",
        "--fusion",
        "rrf",
        "--out",
        out,
    )
    assert r.code == 1 and r.err.splitlines()[-1].startswith("error: 1 of 2 rows failed: sad+rrf")
    rows = {e["spec"]: e for e in json.loads((out / "results.json").read_text())["backends"]}
    assert rows["sad"]["status"] != "error"
    assert rows["sad+rrf"]["status"] == "error" and "needs pose" in rows["sad+rrf"]["error"]
    # Without the motion model (plain rank fusion over time) and without the wrapper it runs.
    for args in (("--param", "rrf.motion=none"), ()):
        backend = "sad+rrf" if args else "sad"
        out = tiny_dataset.parent / f"loc-{backend}"
        r = cli(
            "localize", "--backend", backend, tiny_dataset, "--set", "test", *args, "--out", out
        )
        assert r.code == 0, r.err


def test_knn_votes_and_breaks_ties_by_each_places_nearest_distance_by_hand():
    """k-NN votes, plus half a vote scaled by each place's nearest training histogram (1 at
    distance 0, 0 at the largest nearest distance or for a place without histograms); where
    every nearest distance is 0 each place gets the whole half vote."""
    import warnings

    from topocli.backends import create_backend

    b = create_backend("s2g:knn", params={"s2g": {"k": 1}})
    b.train_hist = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 2.0]])
    b.labels, b.n_classes = np.array([0, 1, 2]), 4
    d = np.array([0.0, np.sqrt(2.0), np.sqrt(5.0)])
    want = np.array([1.0, 0.0, 0.0, 0.0]) + 0.5 * (1 - np.append(d / np.sqrt(5.0), 1.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.allclose(b._knn(np.array([1.0, 0.0])), want)
        b.train_hist = np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
        b.labels, b.n_classes = np.array([0, 1, 2]), 3
        got = b._knn(np.array([1.0, 0.0]))
    assert got.sum() == 1.0 + 3 * 0.5 and np.all(got[got < 1] == 0.5)


def test_a_maps_fit_records_its_seconds_and_bad_settings_are_named(tmp_path, monkeypatch):
    import time

    from topocli_s2g import localizer as s2g_localizer
    from topocli_s2g.localizer import S2GConfig

    monkeypatch.setattr(s2g_localizer, "_MAP_FITS", {})  # a fit of its own, not a cached one
    g = semantic_map(tmp_path)
    loc = create_backend("s2g:knn")
    t0 = time.perf_counter()
    loc.prepare(g)
    assert 0.0 < loc.stats.fit_seconds <= time.perf_counter() - t0
    with pytest.raises(ValueError) as e:
        S2GConfig(method="svm")
    assert str(e.value) == "method must be one of " + ", ".join(s2g_localizer.METHODS)
    with pytest.raises(ValueError) as e:
        S2GConfig(k=0)
    assert str(e.value) == "layers, hidden, epochs, batch and k >= 1 and lr > 0 required"
