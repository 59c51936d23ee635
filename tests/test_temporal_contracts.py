"""The temporal wrappers' contracts, each expectation worked out by hand: the settings they
refuse, SeqSLAM's inputs and the ends of its contrast enhancement, the multi-view filter's
state grid, its raster lookups and odometry, the fusion of views without a pose, and what a
wrapper hands to the backend inside it."""

import math

import numpy as np
import pytest
from helpers import Replay

from topocli.core.errors import BackendError
from topocli.data.model import Frame
from topocli.graph.model import Edge, MacroNode, MicroNode, TopoGraph
from topocli.methods.temporal import RRFConfig, RRFLocalizer, SequenceLocalizer
from topocli.methods.temporal.rrf import (
    MotionModel,
    fuse_views,
    reciprocal_ranks,
    relative_pose,
    rrf,
)
from topocli.methods.temporal.seqslam import (
    SeqConfig,
    SequenceMatcher,
    contrast_enhance,
    difference_from_scores,
)

RAD = math.pi / 180


def graph_at(positions, views=4, edges=None, yaws=None):
    """Places at ``positions`` (x, y), ``views`` each at 0, 90, 180, 270° (or ``yaws`` per
    place), ``edges`` as (a, b, length)."""
    macros, mid = [], 0
    for i, (x, y) in enumerate(positions):
        ys = yaws[i] if yaws else [2 * math.pi * k / views for k in range(views)]
        vs = []
        for yaw in ys:
            vs.append(MicroNode(id=mid, macro=i, yaw=yaw))
            mid += 1
        macros.append(MacroNode(id=i, position=(x, y, 0.0), kind="keyframe", views=vs))
    return TopoGraph(macros, [Edge(a, b, length) for a, b, length in edges or []], meta={})


# -- settings ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"k": -0.1}, "k must be >= 0"),
        ({"length": 0}, "length must be >= 1"),
        ({"spacing": -0.1}, "spacing must be >= 0 metres"),
        ({"motion": "imu"}, "motion must be one of odometry, none"),
        ({"radius": 0.0}, "radius must be > 0 metres"),
        ({"resolution": 0.0}, "resolution > 0 metres and headings >= 1 required"),
        ({"headings": 0}, "resolution > 0 metres and headings >= 1 required"),
    ],
)
def test_rrf_settings_are_refused_with_their_reason(kwargs, message):
    with pytest.raises(ValueError, match=f"^{message}$"):
        RRFConfig(**kwargs)


def test_rrf_settings_at_their_limits_are_accepted():
    for kwargs in ({"k": 0.0}, {"k": 0.5}, {"length": 1}, {"spacing": 0.0}, {"radius": 0.5},
                   {"resolution": 0.01, "headings": 1}, {"motion": "none"}):  # fmt: skip
        RRFConfig(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"length": 0}, "length must be >= 1"),
        ({"v_min": -0.1}, "velocities must satisfy 0 <= v_min <= v_max"),
        ({"v_min": 1.3, "v_max": 1.2}, "velocities must satisfy 0 <= v_min <= v_max"),
        ({"n_velocities": 0}, "n_velocities must be >= 1"),
        ({"n_velocities": 1}, "one velocity needs v_min == v_max"),
        ({"window": 1}, r"window must be 0 \(off\) or >= 2"),
        ({"window": -2}, r"window must be 0 \(off\) or >= 2"),
    ],
)
def test_sequence_settings_are_refused_with_their_reason(kwargs, message):
    with pytest.raises(ValueError, match=f"^{message}$"):
        SeqConfig(**kwargs)


def test_sequence_settings_at_their_limits_are_accepted():
    SeqConfig(length=1)
    SeqConfig(v_min=0.0, v_max=0.0, n_velocities=1)  # a camera standing still
    assert SequenceMatcher().config == SeqConfig() == SequenceMatcher(None).config


# -- SeqSLAM's inputs -------------------------------------------------------------------------
def test_difference_vectors_are_float64_and_need_one_dimension():
    d = difference_from_scores(np.array([3, 1, 2]))  # integer scores
    assert d.dtype == np.float64 and d.tolist() == [0.0, 2.0, 1.0]
    assert difference_from_scores([5.0]).tolist() == [0.0]  # a map of one reference
    for bad in (np.zeros((2, 3)), np.zeros(0)):
        with pytest.raises(ValueError, match=r"^scores must be a non-empty 1-D array$"):
            difference_from_scores(bad)


def test_contrast_enhancement_at_the_ends_of_the_vector_by_hand():
    """Window 2 (one reference either side), clipped at the ends; sample standard deviation."""
    d = np.array([1.0, 2.0, 4.0, 8.0, 16.0])
    expect = []
    for i in range(5):
        w = d[max(0, i - 1) : i + 2]
        mean = sum(w) / len(w)
        std = math.sqrt(sum((x - mean) ** 2 for x in w) / (len(w) - 1))
        expect.append((d[i] - mean) / std)
    assert contrast_enhance(d, 2) == pytest.approx(expect, rel=1e-12)
    assert expect[0] == pytest.approx(-1 / math.sqrt(2)) and expect[4] == pytest.approx(
        1 / math.sqrt(2)
    )
    off = contrast_enhance(np.array([3, 1]), 0)
    assert off.dtype == np.float64 and off.tolist() == [3.0, 1.0]
    with pytest.raises(ValueError, match=r"^d must be a 1-D array$"):
        contrast_enhance(np.zeros((2, 2)), 2)
    with pytest.raises(ValueError, match=r"^window must be 0 \(off\) or >= 2$"):
        contrast_enhance(d, 1)


def test_sequence_matcher_checks_what_it_is_pushed():
    m = SequenceMatcher(SeqConfig(length=3, window=0))
    assert m.push(np.array([2.0])).tolist() == [-2.0]  # one reference: minus its difference
    m.reset()
    for bad in (np.zeros((2, 2)), np.zeros(0)):
        with pytest.raises(
            ValueError, match=r"^a difference vector must be a non-empty 1-D array$"
        ):
            m.push(bad)
    m.push(np.zeros(5))  # one earlier frame, then another map's size
    with pytest.raises(ValueError) as e:
        m.push(np.zeros(4))
    assert str(e.value) == (
        "difference vector has 4 references, earlier frames had 5: reset() between maps"
    )


# -- the multi-view filter's state grid ---------------------------------------------------------
def line3(**kw):
    return graph_at([(0, 0), (1, 0), (2, 0)], edges=[(0, 1, 1.0), (1, 2, 1.0)], **kw)


def cells_of(mm):
    return {(round(x, 6), round(y, 6)) for x, y in mm.pos[mm.n_micro :]}


def test_state_grid_by_hand():
    """Places at x = 0, 1, 2 with 1-m edges: radius 1.5 m, states within 0.75 m of a place,
    on a 0.5-m grid from (-0.75, -0.75), at 8 headings — the defaults."""
    g = line3()
    mm = MotionModel(g)
    assert mm.radius == 1.5
    # x = -0.75 + 0.5 k; y = -0.75 + 0.5 k: only y = ±0.25 with x within 0.71 m of a place
    xs, ys = [-0.25, 0.25, 0.75, 1.25, 1.75, 2.25], [-0.25, 0.25]
    assert cells_of(mm) == {(x, y) for x in xs for y in ys}
    assert len(mm.pos) == g.n_micro + 12 * 8
    assert np.allclose(np.unique(mm.yaw[g.n_micro :]), 2 * np.pi * np.arange(8) / 8)
    # a cell exactly 0.75 m from a place (x = -0.75 on a 0.25-m grid) is a state too
    fine = MotionModel(g, resolution=0.25, headings=3)
    assert {(-0.75, 0.0), (2.75, 0.0)} <= cells_of(fine)  # both ends of the grid
    assert (-1.0, 0.0) not in cells_of(fine)
    assert np.allclose(np.unique(fine.yaw[g.n_micro :]), 2 * np.pi * np.arange(3) / 3)
    assert max(np.hypot(*(np.array(c) - (min(2, max(0, round(c[0]))), 0))) for c in
               cells_of(fine)) == pytest.approx(0.75)  # fmt: skip


def test_radius_from_the_median_positive_edge_and_infinite_without_edges():
    two = graph_at([(0, 0), (2, 0), (2, 0.0)], edges=[(0, 1, 2.0), (1, 2, 0.0)])
    assert MotionModel(two).radius == 3.0  # the zero-length edge does not count
    lone = graph_at([(0, 0), (4, 0)])
    mm = MotionModel(lone, resolution=0.5, headings=1)
    assert mm.radius == math.inf
    # without a radius the states reach 4 cells (2 m) from a place
    assert (-2.0, 0.0) in cells_of(mm) and (-2.5, 0.0) not in cells_of(mm)


def test_members_pad_places_with_fewer_views_with_minus_one():
    g = graph_at([(0, 0), (1, 0)], yaws=[[0.0, math.pi], [0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi]],
                 edges=[(0, 1, 1.0)])  # fmt: skip
    mm = MotionModel(g)
    assert mm.members.tolist() == [[0, 1, -1, -1], [2, 3, 4, 5]]
    # a view is always read from the real ones: 85° at place 0 is its 0° view, not padding
    assert mm.implied(0.0, 0.0, 85 * RAD)[0] == 0


# -- the raster lookups and the odometry ------------------------------------------------------
def test_lookup_takes_the_nearest_place_and_the_nearest_heading():
    g = graph_at([(0, 0), (2, 0)], edges=[(0, 1, 2.0)])  # radius 3 m
    mm = MotionModel(g, resolution=1.0, headings=1)
    at = mm.implied  # state 0 is micro 0: place 0 at the origin, facing 0°
    assert at(0.93, 0.0, 0.0)[0] == 0 and at(1.07, 0.0, 0.0)[0] == 4  # either side of x = 1
    assert at(0.0, 0.0, 80 * RAD)[0] == 1 and at(0.0, 0.0, 170 * RAD)[0] == 2
    assert at(0.0, 0.0, -100 * RAD)[0] == 3
    assert at(-2.5, 0.0, 0.0)[0] == 0  # 2.5 m behind place 0, inside the 3-m radius
    assert at(-3.5, 0.0, 0.0)[0] == -1  # beyond it, off the raster
    assert at(-2.5, -2.5, 0.0)[0] == -1  # beyond it in the raster's corner


def test_lookup_without_a_radius_covers_the_places_and_one_metre_around():
    g = graph_at([(0, 0), (4, 0)])  # no edges: no radius, a 1-m margin around the places
    mm = MotionModel(g, resolution=1.0, headings=1)
    assert mm.implied(-0.95, 0.0, 0.0)[0] == 0  # the raster's first column
    assert mm.implied(4.95, 0.0, 0.0)[0] == 4
    assert mm.implied(2.0, 1.5, 0.0)[0] == -1  # off the raster: 1.5 m beside the line
    assert mm.implied(2.0, 0.5, 0.0)[0] in (0, 4)


def test_raster_cells_grow_on_maps_over_200_metres():
    g = graph_at([(0, 0), (300, 0), (0, 200)], edges=[(0, 1, 300.0), (0, 2, 200.0)])
    mm = MotionModel(g, resolution=100.0, headings=1)
    margin = 1.5 * 250.0
    span = np.array([300.0, 200.0]) + 2 * margin
    assert mm.cell == pytest.approx(math.sqrt(span[0] * span[1] / 4e6), rel=1e-12)
    assert mm.cell > 0.1


def test_relative_pose_by_hand():
    assert relative_pose((0, 0, 0, 0.0), (1, 2, 0, 0.5)) == pytest.approx((1, 2, 0.5))
    # facing +y: a point at (1, 2) is 2 m ahead and 1 m to the right; then faced 180°
    assert relative_pose((0, 0, 0, math.pi / 2), (1, 2, 0, math.pi)) == pytest.approx(
        (2, -1, math.pi / 2)
    )


def test_implied_moves_each_state_in_its_own_frame():
    g = graph_at([(0, 0), (0, 2), (2, 0), (-2, 0), (0, -2)],
                 edges=[(0, k, 2.0) for k in range(1, 5)])  # fmt: skip
    mm = MotionModel(g, resolution=1.0, headings=1)
    left = mm.implied(0.0, 2.0, 0.0)  # 2 m to the left of each state's camera
    assert left[0] == 4  # facing 0°: left is +y, place 1's 0° view
    assert left[1] == 4 * 3 + 1  # facing 90°: left is -x, place 3's 90° view
    ahead = mm.implied(2.0, 0.0, 0.0)
    assert ahead[0] == 4 * 2 and ahead[1] == 4 * 1 + 1


def test_marginal_reads_out_the_best_state_of_each_micro_node_only():
    mm = MotionModel(line3(views=1), resolution=1.0, headings=1)
    mm.state_micro = np.array([0, 1, 2, -1, 1])
    mm.n_micro = 3
    assert mm.marginal(np.array([0.1, 0.2, 0.3, 9.0, 0.5])).tolist() == [0.1, 0.5, 0.3]


def test_views_without_a_pose_are_fused_where_they_are():
    g = line3()
    mm = MotionModel(g, resolution=1.0, headings=1)
    rng = np.random.default_rng(0)
    now, a, b, c = (rng.random(g.n_micro) for _ in range(4))
    here = mm.state_micro
    pose, then = (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0)
    src = mm.implied(*relative_pose(pose, then))
    moved = np.where(src >= 0, b[np.maximum(src, 0)], 0.0)
    expect = mm.marginal(now[here] + a[here] + moved + c[here])
    got = fuse_views(mm, pose, now, [(None, a), (then, b), (None, c)])
    assert got == pytest.approx(expect, rel=1e-12)
    alone = fuse_views(None, None, now, [])
    assert alone.dtype == np.float64 and alone.tolist() == now.tolist()
    assert fuse_views(mm, None, now, [(then, a)]) == pytest.approx(now + a)


def test_reciprocal_rank_fusion_uses_k_60_by_default():
    s = [np.array([0.9, 0.1, 0.5]), np.array([0.2, 0.8, 0.4])]
    assert rrf(s) == pytest.approx([1 / 61 + 1 / 63, 1 / 63 + 1 / 61, 1 / 62 + 1 / 62])
    assert reciprocal_ranks(np.array([1, 3, 3]), 0.0).tolist() == [1 / 3, 1.0, 1.0]


# -- the wrappers around a backend --------------------------------------------------------------
def test_a_wrapper_hands_everything_to_its_backend():
    inner = Replay([[0.0]], device="cuda:1", seed=7)
    w = SequenceLocalizer(inner)
    assert (w.device, w.seed, w.trainable, w.variant) == ("cuda:1", 7, True, "fast")
    assert w.name == "stub+seq"
    w.work_dir = "state-dir"
    assert w.fit("data", ["train", "val"], print) == "report"
    assert inner.calls[-1] == ("fit", "data", ["train", "val"], print, "state-dir")
    assert w.train_info == {"epochs": 3}
    w.load_state_dict({"w": 1})
    assert inner.calls[-1] == ("load", {"w": 1})
    assert w.save("ckpt", metrics={"mna": 0.5}) == "ckpt"
    assert inner.calls[-1] == ("save", "ckpt", {"mna": 0.5}, True)
    w.save("ckpt", overwrite=False)
    assert inner.calls[-1] == ("save", "ckpt", None, False)
    w.warm("seq")
    assert inner.calls[-1] == ("warm", "seq")
    with pytest.raises(BackendError) as e:
        SequenceLocalizer.load("ckpt")
    assert str(e.value) == (
        "a +seq checkpoint is its inner backend's: load that backend, then wrap it"
    )


def test_a_wrapper_adds_its_time_to_the_backends_localize_time():
    frame = Frame(rgb=np.zeros((1, 1, 3), np.uint8))
    bare = SequenceLocalizer(Replay([[0.0, 1.0]], timings={"extract": 0.25}))
    t = bare.step(frame).timings
    assert t["extract"] == 0.25 and 0 < t["localize"] < 0.5  # its own time only
    timed = SequenceLocalizer(Replay([[0.0, 1.0]], timings={"localize": 2.0}))
    assert 2.0 < timed.step(frame).timings["localize"] < 2.5


def _run(wrap, graph, poses):
    wrap.prepare(graph)
    return [wrap.step(Frame(rgb=np.zeros((1, 1, 3), np.uint8), pose=p, index=i)).scores
            for i, p in enumerate(poses)]  # fmt: skip


def test_the_filter_fuses_at_most_length_views():
    g = line3(views=1)
    rows = np.random.default_rng(2).normal(size=(3, g.n_micro))
    rr = [reciprocal_ranks(r, 60) for r in rows]
    poses = [(0.0, 0.0, 0.0, 0.0)] * 3
    two = _run(
        RRFLocalizer(Replay(rows), RRFConfig(length=2, spacing=0.0, motion="none")), g, poses
    )
    assert two[2] == pytest.approx((rr[2] + rr[1]).astype(np.float32), rel=1e-6)
    one = _run(RRFLocalizer(Replay(rows), RRFConfig(length=1, motion="none")), g, poses)
    assert one[2] == pytest.approx(rr[2].astype(np.float32), rel=1e-6)
    moving = [(float(i), 0.0, 0.0, 0.0) for i in range(3)]  # one view kept: travel is counted
    assert len(_run(RRFLocalizer(Replay(rows), RRFConfig(length=1)), g, moving)) == 3


def test_a_view_is_kept_once_the_camera_has_moved_spacing_metres():
    g = graph_at([(float(i), 0.0) for i in range(5)], views=1,
                 edges=[(i, i + 1, 1.0) for i in range(4)])  # fmt: skip
    rows = np.random.default_rng(3).normal(size=(4, g.n_micro))
    wrap = RRFLocalizer(Replay(rows), RRFConfig(length=4, spacing=1.0))
    _run(wrap, g, [(float(i), 0.0, 0.0, 0.0) for i in range(4)])  # exactly 1 m steps
    assert [p[0] for p, _ in wrap._views] == [3.0, 2.0, 1.0]


def test_the_filter_builds_its_motion_model_from_its_settings():
    g = line3()
    wrap = RRFLocalizer(Replay([[0.0] * g.n_micro]), RRFConfig(radius=2.5, resolution=0.25,
                                                               headings=4))  # fmt: skip
    wrap.prepare(g)
    mm = wrap.motion
    assert mm.radius == 2.5
    assert np.allclose(np.unique(mm.yaw[g.n_micro :]), 2 * np.pi * np.arange(4) / 4)
    xs = np.unique(np.round(mm.pos[g.n_micro :, 0], 6))
    assert np.allclose(np.diff(xs), 0.25)
