"""The metric suite (docs/metrics.md), as pure numpy functions.

For frame k with ground-truth micro node g (macro G) and a ranking r1, r2, … of micro ids, with
``macro(r)`` the macro node of micro node r and ``hop(a, b)`` the hop distance on the macro graph
(unreachable = inf):

- MNA, macro-node accuracy: macro(r1) = G                      (the MAV paper, §IV-C)
- OHA, one-hop accuracy: hop(macro(r1), G) <= 1                (§IV-C)
- R@N, hop recall: some n <= N has hop(macro(rn), G) <= 1; R@1 = OHA   (§IV-C)
- Recall@N@ρ, metric recall: some n <= N has a macro position within ρ metres of the frame
- place-recognition Recall@N (datasets that give every true match M_k, e.g. VPR benchmarks):
  some n <= N has rn in M_k                                    (Arandjelović et al., NetVLAD §5)
- micro accuracy: r1 = g
- top-1 place accuracy (class-style datasets, as in Yoshida et al.): predicted place = true place

The MAV paper is Felicioni et al., "Vision-based Topological Localization for MAVs"; Yoshida et al.
is "Classification and Embedding of Semantic Scene Graphs for Active Cross-Domain Self-Localization"
(docs/references.md lists both).

Each function takes arrays for the frames of one environment and returns a fraction in [0, 1];
:func:`mean_std` then aggregates per-environment values as the papers do (population std).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np


def _frames(*arrays: np.ndarray) -> int:
    n = len(arrays[0])
    assert n > 0, "metrics need at least one frame"
    assert all(len(a) == n for a in arrays), "per-frame arrays must have equal length"
    return n


def macro_node_accuracy(pred_macro: np.ndarray, gt_macro: np.ndarray) -> float:
    """Fraction of frames whose top-1 macro node is the ground-truth macro node."""
    pred_macro, gt_macro = np.asarray(pred_macro), np.asarray(gt_macro)
    _frames(pred_macro, gt_macro)
    return float(np.mean(pred_macro == gt_macro))


def one_hop_accuracy(pred_macro: np.ndarray, gt_macro: np.ndarray, hops: np.ndarray) -> float:
    """Fraction of frames whose top-1 macro node is at most one hop from the ground truth."""
    pred_macro, gt_macro = np.asarray(pred_macro), np.asarray(gt_macro)
    _frames(pred_macro, gt_macro)
    return float(np.mean(_hops_at(hops, pred_macro, gt_macro) <= 1))


def _hops_at(hops, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hop counts at index pairs: ``hops`` is the M × M matrix or a function of (a, b), such as
    :meth:`TopoGraph.hops_between <topocli.graph.model.TopoGraph.hops_between>` for a graph
    too large for the matrix."""
    if callable(hops):
        return hops(a, b)
    assert hops.ndim == 2 and hops.shape[0] == hops.shape[1], "hops must be M x M"
    return hops[a, b]


def _recall_curve(hit: np.ndarray, ns: Iterable[int]) -> dict[int, float]:
    """{N: fraction of frames (rows) with a hit among their first N ranks} of a K × L hit
    matrix; N > L uses all L."""
    cum = np.logical_or.accumulate(hit, axis=1)
    return {n: float(np.mean(cum[:, min(n, cum.shape[1]) - 1])) for n in ns}


def hop_recall_at_n(
    ranked_macro: np.ndarray, gt_macro: np.ndarray, hops: np.ndarray, ns: Iterable[int]
) -> dict[int, float]:
    """R@N for each N in ``ns``: some of the top-N predictions is within one hop of the truth.

    ``ranked_macro`` is K × L (macro node of each ranked micro node); N > L uses all L.
    """
    ranked_macro, gt_macro = np.asarray(ranked_macro), np.asarray(gt_macro)
    _frames(ranked_macro, gt_macro)
    assert ranked_macro.ndim == 2 and ranked_macro.shape[1] >= 1
    return _recall_curve(_hops_at(hops, ranked_macro, gt_macro[:, None]) <= 1, ns)


def place_recall_at_n(
    ranked_macro: np.ndarray, gt_macro: np.ndarray, ns: Iterable[int]
) -> dict[int, float]:
    """Place R@N for each N in ``ns``: the true macro node itself is among the top-N predictions
    (the retrieval literature's R@N over places, e.g. the cross-view tile of the CSMG paper;
    P@1 is the MNA). ``ranked_macro`` is K × L; N > L uses all L."""
    ranked_macro, gt_macro = np.asarray(ranked_macro), np.asarray(gt_macro)
    _frames(ranked_macro, gt_macro)
    return _recall_curve(ranked_macro == gt_macro[:, None], ns)


def metric_recall_at_n(
    ranked_macro: np.ndarray,
    frame_positions: np.ndarray,
    macro_positions: np.ndarray,
    radius_m: float,
    ns: Iterable[int],
) -> dict[int, float]:
    """Recall@N@ρ: some of the top-N predicted macro positions lies within ``radius_m`` metres.

    Frames without a position (NaN) are excluded; an all-NaN input returns NaN.
    """
    ranked_macro = np.asarray(ranked_macro)
    frame_positions = np.asarray(frame_positions, dtype=np.float64)
    _frames(ranked_macro, frame_positions)
    assert radius_m > 0
    ok = np.all(np.isfinite(frame_positions), axis=1)
    ns = list(ns)
    if not ok.any():
        return {n: float("nan") for n in ns}
    d = np.linalg.norm(macro_positions[ranked_macro[ok]] - frame_positions[ok][:, None, :], axis=2)
    return _recall_curve(d <= radius_m, ns)


def match_recall_at_n(
    ranking: np.ndarray, matches: list[tuple[int, ...]], ns: Iterable[int]
) -> dict[int, float]:
    """Place-recognition Recall@N: some of the top-N ranked micro nodes is one of the frame's
    true matches. ``ranking`` is K × L micro ids; every frame's match set must be non-empty."""
    ranking = np.asarray(ranking)
    _frames(ranking, np.empty(len(matches)))
    assert all(len(m) > 0 for m in matches), "frames without a true match are not scored here"
    return _recall_curve(
        np.array([np.isin(row, m) for row, m in zip(ranking, matches, strict=True)]), ns
    )


def over_all_queries(value: float, scored: int, no_match: int) -> float:
    """A fraction over the ``scored`` frames re-expressed over every frame whose truth is known,
    frames without any true match counting as failures (a backend that always answers cannot
    be right on them): the other denominator place-recognition papers use."""
    total = scored + no_match
    return float("nan") if total == 0 else value * scored / total


def micro_accuracy(pred_micro: np.ndarray, gt_micro: np.ndarray) -> float:
    """Fraction of frames whose top-1 micro node (place and heading) is the ground truth."""
    pred_micro, gt_micro = np.asarray(pred_micro), np.asarray(gt_micro)
    _frames(pred_micro, gt_micro)
    return float(np.mean(pred_micro == gt_micro))


def top1_place_accuracy(pred_place: np.ndarray, gt_place: np.ndarray) -> float:
    """Top-1 accuracy over place classes (e.g. grid cells): the top class is the true class."""
    pred_place, gt_place = np.asarray(pred_place), np.asarray(gt_place)
    _frames(pred_place, gt_place)
    return float(np.mean(pred_place == gt_place))


def mean_std(per_env: Mapping[str, float] | Iterable[float]) -> tuple[float, float]:
    """Mean and population standard deviation over environments (NaNs ignored)."""
    vals = np.array(
        list(per_env.values() if isinstance(per_env, Mapping) else per_env), dtype=np.float64
    )
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return float("nan"), float("nan")
    return float(vals.mean()), float(vals.std(ddof=0))


def latency_summary(seconds: Iterable[float]) -> dict[str, float]:
    """Median and 95th percentile (linear interpolation) of per-step latencies, in seconds."""
    s = np.asarray(list(seconds), dtype=np.float64)
    if s.size == 0:
        return {"median": float("nan"), "p95": float("nan"), "n": 0}
    return {"median": float(np.median(s)), "p95": float(np.percentile(s, 95)), "n": int(s.size)}


# -- uncertainty -----------------------------------------------------------------------------
BOOTSTRAP_REPS = 2000


def two_level_bootstrap(per_env: list[np.ndarray], reps: int, seed: int) -> np.ndarray:
    """``reps`` draws of the mean over environments of per-environment means, each draw
    resampling the environments with replacement, then the frames inside each drawn one.

    Vectorised by environment: all ``reps`` draws of environments first, then, for each
    environment, the frames of every draw that picked it in one array (blocks of about a
    million indices; larger ones measured slower), so the work is a few numpy calls per
    environment rather than ``reps`` times the number of environments (benchmarks/bootstrap.py)."""
    rng = np.random.default_rng(seed)
    n = len(per_env)
    envs = rng.integers(0, n, size=(reps, n))
    stats = np.zeros(reps)
    for e, values in enumerate(per_env):
        rows = np.nonzero(envs == e)[0]  # one entry per time a draw picked e
        size = len(values)
        step = max(1, 1_000_000 // max(size, 1))
        for start in range(0, len(rows), step):
            chunk = rows[start : start + step]
            idx = rng.integers(0, size, size=(len(chunk), size))
            stats += np.bincount(chunk, values[idx].mean(axis=1), minlength=reps)
    return stats / n


def bootstrap_mean_ci(
    per_env_hits: list[np.ndarray], reps: int = BOOTSTRAP_REPS, seed: int = 0, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean-over-environments hit rate.

    Each draw resamples the environments with replacement and, inside each drawn environment,
    its frames with replacement (a two-level bootstrap: both the choice of scenes and the choice
    of frames are uncertain); the statistic is the mean of the per-environment rates, as the
    tables report it. With one environment only frames are resampled. Seeded: the same inputs
    give the same interval."""
    hits = [np.asarray(h, dtype=np.float64) for h in per_env_hits if len(h)]
    if not hits:
        return float("nan"), float("nan")
    stats = two_level_bootstrap(hits, reps, seed)
    a = (1 - level) / 2
    return float(np.quantile(stats, a)), float(np.quantile(stats, 1 - a))


def paired_difference(
    per_env_a: list[np.ndarray],
    per_env_b: list[np.ndarray],
    reps: int = BOOTSTRAP_REPS,
    seed: int = 0,
    level: float = 0.95,
) -> dict[str, float]:
    """Row A minus row B on the same frames: the mean-over-environments difference, its paired
    two-level bootstrap interval (the same environments and frames drawn for both rows), the
    bootstrap two-sided p-value of "no difference", and McNemar's exact test on the pooled
    frames (b = A right & B wrong, c = A wrong & B right; binomial on b of b + c)."""
    from scipy.stats import binomtest

    a = [np.asarray(x, dtype=np.float64) for x in per_env_a]
    b = [np.asarray(x, dtype=np.float64) for x in per_env_b]
    if [len(x) for x in a] != [len(x) for x in b]:
        raise ValueError("paired rows must cover the same frames")
    keep = [k for k, x in enumerate(a) if len(x)]
    a, b = [a[k] for k in keep], [b[k] for k in keep]
    d = [x - y for x, y in zip(a, b, strict=True)]
    diff = float(np.mean([x.mean() for x in d]))
    stats = two_level_bootstrap(d, reps, seed)
    lo, hi = np.quantile(stats, [(1 - level) / 2, 1 - (1 - level) / 2])
    p_boot = min(1.0, 2 * min((stats <= 0).mean(), (stats >= 0).mean()))
    pa, pb = np.concatenate(a), np.concatenate(b)
    only_a, only_b = int(((pa == 1) & (pb == 0)).sum()), int(((pa == 0) & (pb == 1)).sum())
    p_mcnemar = 1.0 if only_a + only_b == 0 else binomtest(only_a, only_a + only_b).pvalue
    return {
        "diff": diff,
        "ci_low": float(lo),
        "ci_high": float(hi),
        "p_bootstrap": float(p_boot),
        "a_only": only_a,
        "b_only": only_b,
        "p_mcnemar": float(p_mcnemar),
        "frames": int(len(pa)),
        "envs": len(a),
    }


def precision_recall_points(correct: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, ...]:
    """The precision–recall curve of accepting a query's top-1 match when its score clears a
    threshold, swept over every score (VPR-Bench's protocol: scikit-learn's
    ``precision_recall_curve`` of the top-1 hits against the top-1 scores; recall is over the
    queries whose top-1 is right). Returns (precision, recall), recall non-increasing and
    ending at (1, 0); empty arrays without frames, recall 0 throughout without a right one."""
    correct = np.asarray(correct, dtype=bool)
    scores = np.asarray(scores, dtype=np.float64)
    if not len(correct):
        return np.zeros(0), np.zeros(0)
    _frames(correct, scores)
    if not correct.any():
        return np.array([0.0, 1.0]), np.array([0.0, 0.0])
    finite = np.isfinite(scores)
    low = scores[finite].min() - 1.0 if finite.any() else 0.0
    scores = np.where(finite, scores, low)  # a missing score is the least confident
    from sklearn.metrics import precision_recall_curve

    precision, recall, _ = precision_recall_curve(correct, scores)
    return precision, recall


def pr_auc(correct: np.ndarray, scores: np.ndarray) -> float:
    """Area under :func:`precision_recall_points` (trapezoids over recall, scikit-learn's
    ``auc`` as VPR-Bench); NaN without frames, 0 without a right top-1."""
    precision, recall = precision_recall_points(correct, scores)
    if not len(precision):
        return float("nan")
    from sklearn.metrics import auc

    return float(auc(recall, precision))


def recall_at_full_precision(correct: np.ndarray, scores: np.ndarray) -> float:
    """The largest recall of :func:`precision_recall_points` at precision 1 (VPR-Bench's
    RecallAt100Precision): how many right matches a threshold keeps before the first wrong
    one; NaN without frames."""
    precision, recall = precision_recall_points(correct, scores)
    if not len(precision):
        return float("nan")
    full = precision >= 1.0
    return float(recall[full].max()) if full.any() else 0.0
