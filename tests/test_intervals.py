"""Confidence intervals and paired tests."""

import numpy as np
import pytest

from topocli.eval import metrics as M
from topocli.eval.runner import pack_hits, unpack_hits


def test_bootstrap_interval_is_seeded_contains_the_mean_and_shrinks_with_data():
    rng = np.random.default_rng(0)
    small = [rng.random(20) < 0.6 for _ in range(3)]
    big = [rng.random(2000) < 0.6 for _ in range(30)]
    lo, hi = M.bootstrap_mean_ci(small, reps=500, seed=1)
    assert (lo, hi) == M.bootstrap_mean_ci(small, reps=500, seed=1)
    mean = np.mean([h.mean() for h in small])
    assert lo <= mean <= hi
    blo, bhi = M.bootstrap_mean_ci(big, reps=300, seed=1)
    assert bhi - blo < (hi - lo) / 3 and blo < 0.6 < bhi
    # constant hits: a point interval
    assert M.bootstrap_mean_ci([np.ones(5, bool), np.ones(7, bool)], reps=50) == (1.0, 1.0)
    assert all(np.isnan(M.bootstrap_mean_ci([])))


def test_paired_difference_by_hand():
    # one environment, 10 frames: A right on 8, B on 5; A-only 4 frames, B-only 1 frame
    a = np.array([1, 1, 1, 1, 1, 1, 1, 1, 0, 0], bool)
    b = np.array([1, 1, 1, 1, 0, 0, 0, 0, 1, 0], bool)
    t = M.paired_difference([a], [b], reps=2000, seed=0)
    assert t["diff"] == pytest.approx(0.3) and (t["a_only"], t["b_only"]) == (4, 1)
    assert t["p_mcnemar"] == pytest.approx(0.375)  # binomial(5, 0.5): P(X<=1)+P(X>=4) = 12/32
    assert t["ci_low"] <= 0.3 <= t["ci_high"] and t["frames"] == 10 and t["envs"] == 1
    same = M.paired_difference([a], [a], reps=200)
    assert same["diff"] == 0 and same["p_mcnemar"] == 1.0 and same["ci_low"] == same["ci_high"] == 0
    with pytest.raises(ValueError):
        M.paired_difference([a], [b[:5]])


def test_a_clearly_better_row_gets_a_small_p_and_an_interval_above_zero():
    rng = np.random.default_rng(3)
    a = [rng.random(300) < 0.8 for _ in range(5)]
    b = [x & (rng.random(300) < 0.6) for x in a]  # B right only where A is, and less often
    t = M.paired_difference(a, b, reps=1000, seed=0)
    assert t["ci_low"] > 0 and t["p_bootstrap"] < 0.01 and t["p_mcnemar"] < 1e-10


def test_two_level_bootstrap_draws_environments_then_frames_by_hand():
    """Exact laws of tiny cases. Two environments, all right and all wrong: only the draw of
    environments varies, the mean is 1, ½ or 0 with probabilities ¼, ½, ¼. One environment
    [1, 0]: only frames vary, the same law. One environment [1, 0, 0, 0]: the mean of four
    frames drawn with replacement is Binomial(4, ¼) / 4, so 0 with probability (¾)⁴."""
    reps = 8000
    tol = 4 * np.sqrt(0.25 * 0.75 / reps)  # four standard errors of a frequency near ¼
    for per_env in ([np.ones(3), np.zeros(3)], [np.array([1.0, 0.0])]):
        stats = M.two_level_bootstrap(per_env, reps, seed=0)
        assert set(np.unique(stats)) <= {0.0, 0.5, 1.0}
        assert abs((stats == 1).mean() - 0.25) < tol and abs((stats == 0).mean() - 0.25) < tol
    stats = M.two_level_bootstrap([np.array([1.0, 0.0, 0.0, 0.0])], reps, seed=0)
    assert abs((stats == 0).mean() - 0.75**4) < tol
    assert abs(stats.mean() - 0.25) < 0.01  # the bootstrap is centred on the observed rate
    assert np.array_equal(stats, M.two_level_bootstrap([np.array([1.0, 0, 0, 0])], reps, seed=0))


def test_intervals_are_the_2_5_and_97_5_percentiles_of_the_draws():
    rng = np.random.default_rng(5)
    hits = [rng.random(30) < p for p in (0.2, 0.5, 0.9)]
    stats = M.two_level_bootstrap([h.astype(float) for h in hits], 700, seed=3)
    assert M.bootstrap_mean_ci(hits, reps=700, seed=3) == tuple(np.quantile(stats, [0.025, 0.975]))
    assert M.bootstrap_mean_ci(hits) == M.bootstrap_mean_ci(hits, seed=0)  # seed 0 by default
    other = [~h for h in hits]
    d = [a.astype(float) - b for a, b in zip(hits, other, strict=True)]
    stats = M.two_level_bootstrap(d, 700, seed=3)
    t = M.paired_difference(hits, other, reps=700, seed=3)
    assert (t["ci_low"], t["ci_high"]) == tuple(np.quantile(stats, [0.025, 0.975]))
    assert t["p_bootstrap"] == min(1.0, 2 * min((stats <= 0).mean(), (stats >= 0).mean()))
    assert M.paired_difference(hits, other) == M.paired_difference(hits, other, seed=0)
    assert M.paired_difference(hits, other, reps=300) == M.paired_difference(hits, other, reps=300)


def test_bootstrap_p_value_counts_draws_at_zero_on_both_sides():
    """A right on [1, 0], B on neither: the paired difference is [1, 0], whose bootstrap mean
    is 0 with probability ¼ (both frames drawn are the second), so the two-sided p-value is
    2 · ¼ = ½; B against A, mirrored, the same. Identical rows give p = 1, never more."""
    a, b = np.array([True, False]), np.array([False, False])
    for x, y in ((a, b), (b, a)):
        t = M.paired_difference([x], [y], reps=8000, seed=0)
        assert abs(t["p_bootstrap"] - 0.5) < 0.04
    assert M.paired_difference([a], [a], reps=100)["p_bootstrap"] == 1.0
    with pytest.raises(ValueError, match=r"^paired rows must cover the same frames$"):
        M.paired_difference([a], [a[:1]])


def test_hits_pack_round_trip():
    h = np.array([True, False, False, True])
    assert pack_hits(h) == "1001" and np.array_equal(unpack_hits("1001"), h)


def test_compare_records_intervals_and_report_paired(tiny_dataset, cli, tmp_path):
    import json

    out = tmp_path / "o"
    r = cli(
        "compare",
        str(tiny_dataset),
        "--backends",
        "sad,sad:nonorm",
        "--set",
        "test",
        "--out",
        str(out),
    )
    assert r.code == 0, r.err
    res = json.loads((out / "results.json").read_text())
    m = res["backends"][0]["sets"]["test"]["metrics"]["mna"]
    assert m["ci95"][0] <= m["mean"] <= m["ci95"][1]
    hits = res["backends"][0]["sets"]["test"]["hits"]
    frames = sum(len(h["mna"]) for h in hits.values())
    assert frames == res["backends"][0]["sets"]["test"]["n_frames_with_gt"]
    assert np.mean([unpack_hits(h["mna"]).mean() for h in hits.values()]) == pytest.approx(
        m["mean"]
    )
    p = cli("report", str(out / "results.json"), "--paired", "sad,sad:nonorm", "--format", "md")
    assert p.code == 0 and "Paired test: sad − sad:nonorm" in p.out and "McNemar" in p.out
    bad = cli("report", str(out / "results.json"), "--paired", "sad,nope")
    assert bad.code == 2 and "no row 'nope'" in bad.err
