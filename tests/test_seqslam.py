"""SeqSLAM sequence matching (topocli.methods.temporal): contrast enhancement, the streaming trajectory
search, and the wrapper around any Localizer."""

import math

import numpy as np
import pytest
from helpers import assert_history_matters, make_graph

from topocli.api import Localizer, Prediction
from topocli.backends import create_backend
from topocli.data.model import Frame
from topocli.data.native import load_dataset
from topocli.eval.runner import run_backend
from topocli.methods.temporal import (
    SeqConfig,
    SequenceLocalizer,
    SequenceMatcher,
    contrast_enhance,
    difference_from_scores,
)

ONE_SPEED = {"window": 0, "v_min": 1.0, "v_max": 1.0, "n_velocities": 1}


def diagonal_with_a_distractor() -> np.ndarray:
    """6 frames × 6 references: the camera passes reference t at frame t (difference 1, else 5),
    but at the last frame reference 2 looks even better (difference 0)."""
    d = np.full((6, 6), 5.0)
    d[np.arange(6), np.arange(6)] = 1.0
    d[5, 2] = 0.0
    return d


def enhance_by_loops(row: np.ndarray, window: int) -> np.ndarray:
    """SeqSLAM's Eq. (3) written out, independently of ``contrast_enhance``: (D_i − mean) /
    sample std over references i − window // 2 … i + window // 2, clipped at the ends."""
    if window == 0:
        return np.asarray(row, dtype=np.float64)
    half = window // 2
    out = np.empty(len(row))
    for i in range(len(row)):
        w = np.asarray(row[max(0, i - half) : i + half + 1], dtype=np.float64)
        out[i] = (row[i] - w.mean()) / max(w.std(ddof=1), 1e-12)
    return out


def velocities_by_hand(cfg: SeqConfig) -> list[float]:
    """v_min, v_min + Δ, …, v_max (Δ = (v_max − v_min) / (n − 1)), negated copies too with
    ``reverse``, written out rather than taken from ``cfg.velocities()``."""
    n = cfg.n_velocities
    v = [cfg.v_min + k * (cfg.v_max - cfg.v_min) / max(n - 1, 1) for k in range(n)]
    return v + [-x for x in v] if cfg.reverse else v


def brute_force(d: np.ndarray, cfg: SeqConfig) -> np.ndarray:
    """The sequence score of every reference at the last row of ``d``, by explicit loops (no
    call into the code under test)."""
    t, n = d.shape[0] - 1, d.shape[1]
    enhanced = [enhance_by_loops(row, cfg.window) for row in d]
    out = np.empty(n)
    for i in range(n):
        best = math.inf
        for v in velocities_by_hand(cfg):
            total = 0.0
            length = cfg.length if cfg.length is not None else min(10, max(2, n // 4))
            for m in range(min(t + 1, length)):
                back = int(math.copysign(math.floor(abs(v) * m + 0.5), v))
                total += enhanced[t - m][min(max(i - back, 0), n - 1)]
            best = min(best, total)
        out[i] = -best
    return out


def push_all(matcher: SequenceMatcher, d: np.ndarray) -> list[np.ndarray]:
    return [matcher.push(row) for row in d]


def test_difference_is_distance_to_the_best_score():
    assert difference_from_scores(np.array([0.2, 0.9, 0.5])) == pytest.approx([0.7, 0.0, 0.4])
    with pytest.raises(ValueError):
        difference_from_scores(np.array([]))


def test_contrast_enhancement_by_hand():
    # window 3: references i-1 … i+1, clipped at the ends; sample standard deviation.
    d = np.array([1.0, 2.0, 4.0, 7.0, 11.0])
    expected = [
        (1 - 1.5) / math.sqrt(0.5),  # {1, 2}
        (2 - 7 / 3) / math.sqrt(7 / 3),  # {1, 2, 4}
        (4 - 13 / 3) / math.sqrt(19 / 3),  # {2, 4, 7}
        (7 - 22 / 3) / math.sqrt(37 / 3),  # {4, 7, 11}
        (11 - 9) / math.sqrt(8),  # {7, 11}
    ]
    assert contrast_enhance(d, 3) == pytest.approx(expected, abs=1e-12)
    # An even window spans window + 1 references (OpenSeqSLAM's R / 2 either side).
    assert contrast_enhance(d, 2) == pytest.approx(expected, abs=1e-12)
    assert contrast_enhance(d, 0).tolist() == d.tolist()


def test_contrast_enhancement_ignores_a_frames_scale_and_offset():
    d = np.random.default_rng(0).random(30)
    assert np.allclose(contrast_enhance(3.0 * d + 7.0, 10), contrast_enhance(d, 10))
    assert not contrast_enhance(np.full(8, 2.0), 4).any()  # flat windows give 0, not NaN


def test_sequence_fixes_a_wrong_single_frame_match():
    d = diagonal_with_a_distractor()
    assert d[5].argmin() == 2  # single-frame matching is wrong at the last frame
    out = push_all(SequenceMatcher(SeqConfig(length=3, **ONE_SPEED)), d)
    # Reference 5: 1 + 1 + 1; reference 2: d[5,2] + d[4,1] + d[3,0] = 0 + 5 + 5; the lines of
    # references 0 and 1 are held at reference 0 where they would leave the map.
    assert out[-1].tolist() == [-15, -15, -10, -15, -15, -3]
    for cfg in (SeqConfig(length=3, window=0), SeqConfig(length=3), SeqConfig()):
        assert push_all(SequenceMatcher(cfg), d)[-1].argmax() == 5, cfg


def test_velocity_two_is_found_when_searched():
    d = np.full((6, 12), 5.0)
    d[np.arange(6), 2 * np.arange(6)] = 1.0  # two references per frame
    d[5, 3] = 0.0
    slow = push_all(SequenceMatcher(SeqConfig(length=4, **ONE_SPEED)), d)[-1]
    assert slow.argmax() == 3 and slow[3] == -15 and slow[10] == -16
    both = SeqConfig(length=4, window=0, v_min=1.0, v_max=2.0, n_velocities=2)
    fast = push_all(SequenceMatcher(both), d)[-1]
    assert fast.argmax() == 10 and fast[10] == -4  # (5,10), (4,8), (3,6), (2,4)


def test_backward_traversal_needs_reverse():
    d = np.full((6, 6), 5.0)
    d[np.arange(6), 5 - np.arange(6)] = 1.0
    d[5, 3] = 0.0
    forward = push_all(SequenceMatcher(SeqConfig(length=3, **ONE_SPEED)), d)[-1]
    assert forward.argmax() == 3
    both = SequenceMatcher(SeqConfig(length=3, reverse=True, **ONE_SPEED))
    backward = push_all(both, d)[-1]
    assert backward.argmax() == 0 and backward[0] == -3


def test_fewer_frames_than_the_length_use_those_available():
    d = diagonal_with_a_distractor()
    m = SequenceMatcher(SeqConfig(length=10, **ONE_SPEED))
    assert m.push(d[0]).tolist() == (-d[0]).tolist()
    m.push(d[1])
    assert m.push(d[2]).tolist() == [-11, -11, -3, -15, -15, -15]


@pytest.mark.parametrize(
    "cfg",
    [
        SeqConfig(length=5, window=4),
        SeqConfig(length=4, window=0, v_min=0.5, v_max=2.0, n_velocities=4, reverse=True),
        SeqConfig(),
    ],
)
def test_vectorised_search_equals_the_loops(cfg):
    d = np.random.default_rng(1).random((14, 25))
    out = push_all(SequenceMatcher(cfg), d)
    for t in (0, 2, 7, 13):
        assert np.allclose(out[t], brute_force(d[: t + 1], cfg)), t


def test_streaming_uses_no_future_frames():
    cfg = SeqConfig(length=5, window=4, reverse=True)
    d = np.random.default_rng(2).random((15, 20))
    streamed = push_all(SequenceMatcher(cfg), d)
    for t in range(len(d)):
        alone = push_all(SequenceMatcher(cfg), d[: t + 1])[-1]
        assert np.array_equal(streamed[t], alone), t
    future = d.copy()
    future[8:] = np.random.default_rng(3).random((7, 20))
    changed = push_all(SequenceMatcher(cfg), future)
    assert all(np.array_equal(a, b) for a, b in zip(streamed[:8], changed[:8], strict=True))
    assert not np.array_equal(streamed[8], changed[8])


def test_reset_forgets_and_a_new_map_size_needs_it():
    d = diagonal_with_a_distractor()
    m = SequenceMatcher(SeqConfig(length=3))
    first = m.push(d[3])
    m.push(d[4])
    with pytest.raises(ValueError, match="reset"):
        m.push(np.zeros(7))
    m.reset()
    assert np.array_equal(m.push(d[3]), first)


@pytest.mark.parametrize(
    "bad",
    [
        {"length": 0},
        {"v_min": -0.1},
        {"v_min": 1.5, "v_max": 1.0},
        {"n_velocities": 0},
        {"n_velocities": 1},  # 0.8 != 1.25
        {"window": 1},
        {"window": -2},
    ],
)
def test_config_validation(bad):
    with pytest.raises(ValueError):
        SeqConfig(**bad)


class _Replay(Localizer):
    """Scores = minus a fixed difference matrix, row ``frame.index``; counts its calls."""

    name = "replay-test"
    modalities = frozenset({"rgb", "depth"})

    def __init__(self, rows: np.ndarray):
        super().__init__()
        self.rows = rows
        self.calls: list[str] = []

    def prepare(self, graph):
        self.calls.append(f"prepare {graph.n_micro}")

    def reset(self):
        self.calls.append("reset")

    def warm(self, seq):
        self.calls.append("warm")

    def step(self, frame):
        return Prediction.from_scores(-self.rows[frame.index], {"extract": 0.5, "localize": 0.25})


def test_sequence_localizer_wraps_any_backend():
    d = diagonal_with_a_distractor()
    inner = _Replay(d)
    loc = SequenceLocalizer(inner, SeqConfig(length=3, **ONE_SPEED))
    assert loc.name == "replay-test+seq" and loc.temporal and not inner.temporal
    assert loc.modalities == inner.modalities
    loc.prepare(make_graph(6, [(k, k + 1) for k in range(5)]))
    loc.warm(None)
    loc.reset()
    assert inner.calls == ["prepare 6", "warm", "reset"]
    frames = [Frame(rgb=np.zeros((2, 2, 3), np.uint8), index=k) for k in range(6)]
    preds = [loc.step(f) for f in frames]
    assert inner.step(frames[5]).ranking[0] == 2 and preds[-1].ranking[0] == 5
    # Differences are max(scores) - scores = d[t] - min(d[t]): 0 at t = 5, 1 at t = 3, 4.
    assert preds[-1].scores.tolist() == [-13, -13, -8, -13, -13, -1]
    assert preds[-1].timings["extract"] == 0.5
    assert 0.25 < preds[-1].timings["localize"] < 1.25
    loc.reset()
    assert np.array_equal(loc.step(frames[5]).scores, -(d[5] - d[5].min()))


def test_sequence_localizer_over_sad_on_the_tiny_dataset(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    loc = SequenceLocalizer(create_backend("sad"), SeqConfig(length=3))
    assert_history_matters(loc, ds, temporal=True)
    run = run_backend(loc, ds, ds.sequences(["test"])[:1])
    assert run.spec == "sad+seq"
    seq_run = run.sequences[0]
    assert (seq_run.ranking[:, 0] >= 0).all() and {"extract", "localize"} <= set(seq_run.timings)
