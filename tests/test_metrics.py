"""Metric definitions on hand-built graphs; every expectation worked out here."""

import math

import numpy as np
import pytest
from helpers import make_graph

from topocli.api import rank_scores
from topocli.eval import metrics as M
from topocli.eval.runner import SequenceRun, env_metrics


def test_hop_distances_path_cycle_and_disconnected():
    path = make_graph(4, [(0, 1), (1, 2), (2, 3)])
    assert path.hop_distances[0].tolist() == [0, 1, 2, 3]
    cycle = make_graph(5, [(0, 1), (1, 2), (2, 3), (3, 4), (4, 0)])
    # On a 5-cycle, node 0 reaches 2 and 3 in two hops either way round.
    assert cycle.hop_distances[0].tolist() == [0, 1, 2, 2, 1]
    split = make_graph(4, [(0, 1), (2, 3)])
    assert math.isinf(split.hop_distances[0, 2]) and split.hop_distances[2, 3] == 1


def test_mna_oha_on_path_graph():
    hops = make_graph(4, [(0, 1), (1, 2), (2, 3)]).hop_distances
    gt = np.array([0, 1, 2, 3])
    pred = np.array([0, 2, 0, 3])  # right, 1 hop off, 2 hops off, right
    assert M.macro_node_accuracy(pred, gt) == pytest.approx(2 / 4)
    assert M.one_hop_accuracy(pred, gt, hops) == pytest.approx(3 / 4)


def test_oha_disconnected_component_counts_as_miss():
    hops = make_graph(4, [(0, 1), (2, 3)]).hop_distances
    # Frame at 1 predicted at 2: unreachable (inf hops) is never within one hop.
    assert M.one_hop_accuracy(np.array([2, 0]), np.array([1, 1]), hops) == pytest.approx(0.5)


def test_hop_recall_at_n_on_cycle():
    hops = make_graph(6, [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 0)]).hop_distances
    ranked = np.array(
        [
            [3, 2, 1],  # gt 0: 3 hops, 2 hops, then 1 is a neighbour -> hit at rank 3
            [5, 0, 0],  # gt 0: 5 is a neighbour on the cycle -> hit at rank 1
            [3, 3, 3],  # gt 0: never within one hop
        ]
    )
    gt = np.array([0, 0, 0])
    r = M.hop_recall_at_n(ranked, gt, hops, [1, 2, 3, 10])
    assert r == {
        1: pytest.approx(1 / 3),
        2: pytest.approx(1 / 3),
        3: pytest.approx(2 / 3),
        10: pytest.approx(2 / 3),
    }
    # R@1 is OHA by definition.
    assert r[1] == M.one_hop_accuracy(ranked[:, 0], gt, hops)


def test_metric_recall_at_n_by_metres():
    macro_pos = np.array([[0.0, 0, 0], [2.0, 0, 0], [4.0, 0, 0]])
    frames = np.array([[1.9, 0, 0], [3.2, 0, 0], [np.nan, np.nan, np.nan]])
    ranked = np.array([[0, 1], [0, 2], [0, 1]])
    r = M.metric_recall_at_n(ranked, frames, macro_pos, 1.0, [1, 2])
    # Frame 0: node 0 is 1.9 m away (miss), node 1 0.1 m (hit at 2); frame 1: node 2 0.8 m (hit at 2);
    # frame 2 has no position and is excluded.
    assert r == {1: 0.0, 2: 1.0}
    assert M.metric_recall_at_n(ranked, frames, macro_pos, 2.0, [1]) == {1: 0.5}


def test_micro_and_top1_place_accuracy():
    assert M.micro_accuracy(np.array([4, 5, 6]), np.array([4, 7, 6])) == pytest.approx(2 / 3)
    assert M.top1_place_accuracy(np.array([1, 1, 2, 3]), np.array([1, 2, 2, 0])) == pytest.approx(
        0.5
    )


def test_ties_rank_lower_id_first():
    scores = np.array([0.5, 0.9, 0.9, 0.1, 0.9], dtype=np.float32)
    assert rank_scores(scores, 4).tolist() == [1, 2, 4, 0]


def test_mean_std_is_population_std():
    mean, std = M.mean_std({"a": 0.5, "b": 1.0, "c": 0.0})
    assert mean == pytest.approx(0.5)
    assert std == pytest.approx(math.sqrt(((0.0) ** 2 + 0.5**2 + 0.5**2) / 3))
    assert M.mean_std([0.7]) == (pytest.approx(0.7), 0.0)
    # a missing value (NaN, or None as JSON's null reads back) is left out, not counted as 0
    assert M.mean_std({"a": 0.5, "b": None, "c": float("nan")}) == (0.5, 0.0)
    for nothing in ([], [float("nan")], {"a": None}):
        assert all(math.isnan(v) for v in M.mean_std(nothing))


def test_latency_summary():
    s = M.latency_summary([0.01, 0.02, 0.03, 0.04, 1.0])
    assert s["median"] == pytest.approx(0.03)
    assert s["p95"] == pytest.approx(0.04 + 0.8 * (1.0 - 0.04))
    assert s["n"] == 5
    assert M.latency_summary([0.25]) == {"median": 0.25, "p95": 0.25, "n": 1}
    empty = M.latency_summary([])
    assert set(empty) == {"median", "p95", "n"} and empty["n"] == 0
    assert math.isnan(empty["median"]) and math.isnan(empty["p95"])


def test_metric_inputs_are_checked():
    with pytest.raises(AssertionError):
        M.macro_node_accuracy(np.array([1, 2]), np.array([1]))
    with pytest.raises(AssertionError):
        M.macro_node_accuracy(np.array([]), np.array([]))


def _per_frame_metrics():
    """Every per-frame metric as f(first, second) over two per-frame arrays of equal length."""
    hops = make_graph(3, [(0, 1), (1, 2)]).hop_distances
    pos = np.zeros((3, 3))
    return {
        "mna": lambda a, b: M.macro_node_accuracy(a, b),
        "oha": lambda a, b: M.one_hop_accuracy(a, b, hops),
        "micro": lambda a, b: M.micro_accuracy(a, b),
        "top1 place": lambda a, b: M.top1_place_accuracy(a, b),
        "hop R@N": lambda a, b: M.hop_recall_at_n(a[:, None], b, hops, [1]),
        "place R@N": lambda a, b: M.place_recall_at_n(a[:, None], b, [1]),
        "metric R@N": lambda a, b: M.metric_recall_at_n(
            a[:, None], np.zeros((len(b), 3)), pos, 1.0, [1]
        ),
        "match R@N": lambda a, b: M.match_recall_at_n(a[:, None], [(0,)] * len(b), [1]),
        "PR": lambda a, b: M.precision_recall_points(a > 0, b.astype(float)),
    }


@pytest.mark.parametrize("name", list(_per_frame_metrics()))
def test_every_metric_refuses_arrays_of_unequal_length_either_way_round(name):
    """One length-1 array beside a length-3 one would broadcast silently: each metric checks
    both of its per-frame inputs, whichever is the short one."""
    f = _per_frame_metrics()[name]
    one, three = np.array([1]), np.array([1, 0, 2])
    assert 0 <= np.mean(list(np.atleast_1d(_values(f(three, three))))) <= 1
    for a, b in ((one, three), (three, one)):
        with pytest.raises(AssertionError, match=r"^per-frame arrays must have equal length$"):
            f(a, b)


def _values(out):
    if isinstance(out, dict):
        return list(out.values())
    if isinstance(out, tuple):
        return np.concatenate(out)
    return out


def test_metrics_without_frames_and_malformed_inputs_say_what_is_wrong():
    with pytest.raises(AssertionError, match=r"^metrics need at least one frame$"):
        M.macro_node_accuracy([], [])
    with pytest.raises(AssertionError, match=r"^hops must be M x M$"):  # a 2 x 3 'matrix'
        M.one_hop_accuracy(np.array([0]), np.array([1]), np.zeros((2, 3)))
    with pytest.raises(AssertionError):  # one rank per frame must still be a K x L matrix
        M.hop_recall_at_n(np.array([0, 1]), np.array([0, 1]), np.zeros((2, 2)), [1])
    with pytest.raises(AssertionError, match=r"^frames without a true match are not scored here$"):
        M.match_recall_at_n(np.array([[0], [1]]), [(0,), ()], [1])
    with pytest.raises(AssertionError):
        M.metric_recall_at_n(np.array([[0]]), np.zeros((1, 3)), np.zeros((1, 3)), 0.0, [1])


def test_recall_with_a_single_rank_is_the_top_1_metric():
    """K x 1 rankings are allowed: R@1 is then OHA, place R@1 the MNA."""
    hops = make_graph(3, [(0, 1), (1, 2)]).hop_distances
    pred, gt = np.array([0, 2, 2]), np.array([0, 0, 1])
    assert M.hop_recall_at_n(pred[:, None], gt, hops, [1, 5]) == {
        1: pytest.approx(2 / 3),
        5: pytest.approx(2 / 3),
    }
    assert M.place_recall_at_n(pred[:, None], gt, [1]) == {1: pytest.approx(1 / 3)}


def test_metric_recall_counts_a_match_at_exactly_the_radius_and_nan_without_positions():
    macro = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    frames = np.array([[1.0, 0.0, 0.0], [5.0, 0.0, 0.0]])  # 1 m from node 0; 5 m from both
    ranked = np.array([[0, 1], [0, 1]])
    assert M.metric_recall_at_n(ranked, frames, macro, 1.0, [1, 2]) == {1: 0.5, 2: 0.5}
    assert M.metric_recall_at_n(ranked, frames, macro, 5.0, [1]) == {1: 1.0}
    lost = np.full((2, 3), np.nan)
    out = M.metric_recall_at_n(ranked, lost, macro, 1.0, [1, 2])
    assert set(out) == {1, 2} and all(math.isnan(v) for v in out.values())


def test_over_all_queries_re_expresses_a_fraction_over_every_frame_with_a_truth():
    assert M.over_all_queries(0.5, 3, 1) == pytest.approx(0.375)
    assert M.over_all_queries(0.5, 1, 0) == 0.5  # one scored frame and nothing else
    assert M.over_all_queries(1.0, 0, 2) == 0.0
    assert math.isnan(M.over_all_queries(0.5, 0, 0))


def test_top1_place_accuracy_by_hand():
    assert M.top1_place_accuracy([0, 1, 2], [0, 1, 0]) == pytest.approx(2 / 3)
    assert M.micro_accuracy([4, 1, 2, 2], [4, 0, 2, 1]) == pytest.approx(1 / 2)


def test_pr_auc_and_recall_at_full_precision_by_hand():
    # top-1 right/wrong by descending score: P/R = 1/⅓, ½/⅓, ⅔/⅔, ¾/1, ⅗/1
    right, score = [1, 0, 1, 1, 0], [0.9, 0.8, 0.7, 0.6, 0.5]
    # trapezoids over recall: ⅓·1 + ⅓·(½+⅔)/2 + ⅓·(⅔+¾)/2 = 0.763 888…
    assert M.pr_auc(right, score) == pytest.approx(
        1 / 3 + (1 / 2 + 2 / 3) / 6 + (2 / 3 + 3 / 4) / 6
    )
    assert M.recall_at_full_precision(right, score) == pytest.approx(1 / 3)
    assert M.recall_at_full_precision([0, 1], [0.9, 0.1]) == 0.0  # the best-scored is wrong
    assert M.pr_auc([1, 1], [0.2, 0.1]) == 1.0
    assert M.pr_auc([0, 0], [0.2, 0.1]) == 0.0
    assert math.isnan(M.pr_auc([], [])) and math.isnan(M.recall_at_full_precision([], []))
    # a missing score (NaN, or None) is the least confident: ranked after every real one, also
    # when the scores are negative (a negated distance)
    for missing in (np.nan, None):
        assert M.recall_at_full_precision([1, 0, 1], [missing, 0.5, 0.9]) == pytest.approx(0.5)
        assert M.recall_at_full_precision([1, 0, 1], [missing, -3.0, -1.0]) == pytest.approx(0.5)
    # with no score at all every threshold accepts all or nothing: precision 2/3 at recall 1
    assert M.recall_at_full_precision([1, 0, 1], [np.nan] * 3) == 0.0
    assert M.pr_auc([1, 0, 1], [np.nan] * 3) == pytest.approx((1 + 2 / 3) / 2)


def test_precision_recall_points_edge_cases_by_hand():
    p, r = M.precision_recall_points([], [])
    assert p.shape == r.shape == (0,)
    p, r = M.precision_recall_points([0, 0, 0], [0.3, 0.2, 0.1])  # nothing right
    assert p.tolist() == [0.0, 1.0] and r.tolist() == [0.0, 0.0]
    # by score: wrong, right. Accept both: P ½, R 1; the wrong one only: P 0, R 0; none: (1, 0)
    p, r = M.precision_recall_points([0, 1], [0.9, 0.1])
    assert p.tolist() == [0.5, 0.0, 1.0] and r.tolist() == [1.0, 0.0, 0.0]


def test_env_metrics_maps_micro_to_macro_and_skips_frames_without_gt():
    # Path 0-1-2 with two views per macro node: micro 2k, 2k+1 belong to macro k.
    g = make_graph(3, [(0, 1), (1, 2)], views=2)
    ranking = np.full((3, 10), -1)
    ranking[:, :6] = [[1, 0, 2, 3, 4, 5], [5, 4, 3, 2, 1, 0], [0, 1, 2, 3, 4, 5]]
    run = SequenceRun(
        env_id="e",
        seq_id="s",
        split="test",
        frame=np.arange(3),
        t=np.zeros(3),
        ranking=ranking,
        scores=np.zeros((3, 10), np.float32),
        gt_micro=np.array([0, 2, -1]),
        gt_macro=np.array([0, 1, -1]),
        positions=np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]]),
    )
    m = env_metrics(g, [run], radius_m=0.5)
    # Frame 0: top-1 micro 1 -> macro 0 (MNA hit, micro miss); frame 1: micro 5 -> macro 2, one hop
    # from 1 (MNA miss, OHA hit); frame 2 has no ground truth.
    assert m["frames"] == 2
    assert m["mna"] == pytest.approx(0.5)
    assert m["oha"] == pytest.approx(1.0)
    assert m["micro"] == pytest.approx(0.0)
    assert m["recall@1@rho"] == pytest.approx(0.5)  # frame 1 predicted 1 m away
    assert m["recall@3@rho"] == pytest.approx(1.0)  # micro 3 (macro 1) at rank 3
    assert "top1" not in m  # only for class-style (cell) graphs


def test_env_metrics_scored_in_blocks_equal_scoring_every_frame_at_once(monkeypatch):
    """Long evaluations are scored a block of frames at a time (bounded temporaries): the
    metrics and per-frame hits must be exactly those of one pass, whatever the block size."""
    import topocli.eval.runner as R

    rng = np.random.default_rng(5)
    n_macro, views = 12, 2
    g = make_graph(n_macro, [(k, k + 1) for k in range(n_macro - 1)], views=views)
    runs = []
    for s in range(3):
        n = 37 + 11 * s
        gt_macro = rng.integers(0, n_macro, n)
        gt_macro[rng.random(n) < 0.1] = -1  # no ground truth
        gt_micro = np.where(gt_macro >= 0, gt_macro * views, -1)
        near = np.clip(gt_macro[:, None] + rng.integers(-2, 3, (n, 20)), 0, n_macro - 1)
        ranking = near * views + rng.integers(0, views, (n, 20))
        pos = np.c_[gt_macro + rng.normal(0, 0.4, n), np.zeros((n, 2))].astype(float)
        pos[rng.random(n) < 0.15] = np.nan  # frames without a pose
        matches = [(int(m),) if rng.random() < 0.7 else () for m in gt_micro]
        runs.append(
            SequenceRun(
                env_id="e",
                seq_id=f"s{s}",
                split="test",
                frame=np.arange(n),
                t=np.zeros(n),
                ranking=ranking,
                scores=np.zeros((n, 20), np.float32),
                gt_micro=gt_micro,
                gt_macro=gt_macro,
                positions=pos,
                matches=matches,
            )
        )
    whole_hits: dict = {}
    whole = env_metrics(g, runs, 0.5, whole_hits)
    assert 0 < whole["mna"] < whole["oha"] < 1 and "vpr@1/all" in whole
    for block in (1, 7, 50):
        monkeypatch.setattr(R, "SCORE_BLOCK", block)
        hits: dict = {}
        assert env_metrics(g, runs, 0.5, hits) == whole  # exact, not approximately
        assert list(hits) == list(whole_hits)
        assert all(np.array_equal(hits[k], whole_hits[k]) for k in hits)
    kept = np.concatenate([r.gt_macro for r in runs]) >= 0
    first = np.concatenate([r.ranking[:, 0] for r in runs])[kept] // views
    assert whole["mna"] == np.mean(first == np.concatenate([r.gt_macro for r in runs])[kept])


def test_place_recall_is_the_true_place_among_the_top_n():
    from topocli.eval.metrics import macro_node_accuracy, place_recall_at_n

    ranked = np.array([[3, 1, 2], [0, 2, 2], [1, 1, 1]])
    gt = np.array([1, 2, 0])
    r = place_recall_at_n(ranked, gt, (1, 2, 3, 10))
    assert r == {1: 0.0, 2: pytest.approx(2 / 3), 3: pytest.approx(2 / 3), 10: pytest.approx(2 / 3)}
    assert place_recall_at_n(ranked, ranked[:, 0], (1,))[1] == macro_node_accuracy(
        ranked[:, 0], ranked[:, 0]
    )


def test_scoring_a_sequence_at_a_time_in_any_order_equals_scoring_all(monkeypatch):
    """SetScorer (compare's streaming path) fed the runs one by one, shuffled, gives exactly
    env_results: the same rates and the per-frame hits in (sequence id, frame) order."""
    from topocli.eval.runner import SetScorer, env_results

    rng = np.random.default_rng(3)
    views = 2
    g = make_graph(30, [(k, k + 1) for k in range(29)], views=views)
    runs = []
    for s in range(6):
        n = int(rng.integers(5, 40))
        gt_micro = rng.integers(0, 60, n)
        gt_micro[rng.random(n) < 0.1] = -1
        runs.append(
            SequenceRun(
                env_id="e",
                seq_id=f"s{5 - s}",  # ids unique in an environment, as datasets require
                split="test" if s % 2 else "night",
                frame=np.arange(n),
                t=np.zeros(n),
                ranking=rng.integers(0, 60, (n, 20)).astype(np.int32),
                scores=np.zeros((n, 20), np.float32),
                gt_micro=gt_micro,
                gt_macro=np.where(gt_micro >= 0, gt_micro // views, -1),
                positions=rng.normal(0, 5, (n, 3)),
                matches=[(int(m),) if rng.random() < 0.7 else () for m in gt_micro],
            )
        )
    whole = env_results(g, runs, ["test", "night", "absent"], 0.5)
    assert set(whole) == {"test", "night"}
    for order in (runs[::-1], [runs[k] for k in rng.permutation(len(runs))]):
        scorer = SetScorer(g, ["test", "night", "absent"], 0.5)
        for r in order:
            scorer.add(r)
        got = scorer.result()
        for split in whole:
            assert got[split][0] == whole[split][0]
            assert list(got[split][1]) == list(whole[split][1])
            assert all(np.array_equal(got[split][1][k], whole[split][1][k]) for k in got[split][1])
