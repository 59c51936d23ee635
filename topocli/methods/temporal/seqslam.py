"""Sequence matching in the manner of SeqSLAM (Milford & Wyeth, "SeqSLAM: Visual route-based
navigation for sunny summer days and stormy winter nights", ICRA 2012), as a streaming wrapper
over any backend's per-frame scores (docs/architecture.md, 'Temporal wrappers').

Per frame, the backend's scores become a difference vector over the references (the micro nodes,
in id order), contrast-enhanced over a local window of references (Eq. (3) of the paper). The
sequence score of reference i is the smallest sum of enhanced differences along a straight line
through the (frame, reference) matrix that *ends* at (current frame, i) and reaches back over the
last ``length`` frames at one of a range of velocities (references per frame), the paper's
trajectory search (§III-C, Eqs. (4)–(5)), made causal: SeqSLAM centres its search window on the
frame it matches, which needs the frames after it; here only frames up to the current one are
used, so every output can be produced online.

The reference order is the micro-node id order. It means "along the route" for route maps
(imported traversals, whose node ids follow the route), which is what SeqSLAM assumes; on a map
whose ids do not follow a path the lines connect unrelated places and the wrapper can only hurt.
The velocity range covers the ratio between the query frame rate and the reference spacing (how
many references the camera passes per frame): 1 when the query runs at the rate the map was
sampled.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from topocli.api import Localizer
from topocli.methods.temporal.wrapper import ScoreWrapper

STD_FLOOR = 1e-12  # a flat window (all differences equal) enhances to 0, not to 0 / 0


@dataclass
class SeqConfig:
    """Sequence-matching settings. ``v_min`` and ``n_velocities`` are OpenSeqSLAM's defaults
    (Sünderhauf et al., ``defaultParameters.m``: vmin = 0.8, vmax = 1.2 in steps of 0.1);
    ``v_max`` = 1.25 = 1 / 0.8 makes the range symmetric in speed ratio. Two defaults differ
    from OpenSeqSLAM's, measured on routes driven twice (docs/backends/seq.md): the local
    contrast enhancement (its R = 10) is off, ``window`` = 0 — on a 40-reference real loop it
    turned a gain into a loss at every length and image size (netvlad:kmeans R@1 0.909 → 0.864
    with it, → 1.000 without) and never helped on 400-frame simulated traversals; and the
    length follows the map: 10 frames (its ds), but at most a quarter of the map's references
    (``length=None``: min(10, max(2, n // 4))), since lines longer than the stretch of route a
    revisit covers cost strong backends recall (L 15 and 20 on that loop: 0.977, 0.932)."""

    length: int | None = None  # L: frames per sequence, current one included; None: the rule
    v_min: float = 0.8  # slowest velocity searched, references per frame
    v_max: float = 1.25  # fastest velocity searched
    n_velocities: int = 5  # velocities evenly spaced over [v_min, v_max]
    window: int = 0  # contrast-enhancement window in references (SeqSLAM's R: 10); 0: off
    reverse: bool = False  # also search negative velocities (a route traversed backwards)

    def __post_init__(self) -> None:
        if self.length is not None and self.length < 1:
            raise ValueError("length must be >= 1")
        if not 0 <= self.v_min <= self.v_max:
            raise ValueError("velocities must satisfy 0 <= v_min <= v_max")
        if self.n_velocities < 1:
            raise ValueError("n_velocities must be >= 1")
        if self.n_velocities == 1 and self.v_min != self.v_max:
            raise ValueError("one velocity needs v_min == v_max")
        if self.window < 0 or self.window == 1:
            raise ValueError("window must be 0 (off) or >= 2")

    def length_for(self, n_refs: int) -> int:
        """The sequence length on a map of ``n_refs`` references: ``length``, or by default
        10 frames but at most a quarter of the references (and at least 2)."""
        if self.length is not None:
            return self.length
        return min(10, max(2, n_refs // 4))

    def velocities(self) -> np.ndarray:
        """The searched velocities, references per frame (negated copies with ``reverse``)."""
        v = np.linspace(self.v_min, self.v_max, self.n_velocities)
        return np.concatenate([v, -v]) if self.reverse else v


def difference_from_scores(scores: np.ndarray) -> np.ndarray:
    """One frame's difference vector: ``max(scores) - scores`` (0 at the best reference,
    larger is worse), float64.

    Backends' scores have no common scale (cosine, minus SAD, log-probabilities), so the only
    assumption is "higher is better". Contrast enhancement then removes any positive affine
    rescaling of a frame's scores, so with ``window`` > 0 the result does not depend on the
    backend's scale at all.
    """
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 1 or s.size == 0:
        raise ValueError("scores must be a non-empty 1-D array")
    return s.max() - s


def contrast_enhance(d: np.ndarray, window: int) -> np.ndarray:
    """SeqSLAM's local contrast enhancement of one frame's difference vector, Eq. (3):
    ``(d_i - mean_l) / std_l`` over the references i - window // 2 … i + window // 2, clipped
    at the ends of the vector (so an even ``window`` spans window + 1 references, as
    OpenSeqSLAM's R = 10 does). ``std_l`` is the sample standard deviation (MATLAB's ``std``,
    as in OpenSeqSLAM), floored at ``STD_FLOOR``; ``window`` = 0 returns ``d`` unchanged.
    """
    d = np.asarray(d, dtype=np.float64)
    if d.ndim != 1:
        raise ValueError("d must be a 1-D array")
    if window == 0:
        return d.copy()
    if window < 2:
        raise ValueError("window must be 0 (off) or >= 2")
    half = window // 2
    padded = np.pad(d - d.mean(), half, constant_values=np.nan)  # centred: better conditioned
    win = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)  # (n, 2 half + 1)
    inside = ~np.isnan(win)
    count = inside.sum(axis=1)
    vals = np.where(inside, win, 0.0)
    mean = vals.sum(axis=1) / count
    sq = np.where(inside, (win - mean[:, None]) ** 2, 0.0).sum(axis=1)
    std = np.sqrt(sq / np.maximum(count - 1, 1))
    return (d - d.mean() - mean) / np.maximum(std, STD_FLOOR)


class SequenceMatcher:
    """Streaming SeqSLAM trajectory search over pushed difference vectors.

    ``push(d)`` contrast-enhances ``d`` (one frame, one value per reference), keeps the last
    ``length`` enhanced vectors, and returns, for the frame just pushed, the sequence score of
    every reference i: minus the smallest, over the velocities v, of

        sum_{m=0}^{M-1} D̂[t - m, i - round(v · m)]

    with M = min(frames pushed, length) and round half away from zero. A line that would leave
    the references is held at the end it reaches (indices clipped to [0, n - 1], as if the
    camera had waited there), so every line sums exactly M terms and scores compare across
    references. Higher is better.
    """

    def __init__(self, config: SeqConfig | None = None):
        self.config = config if config is not None else SeqConfig()
        self._n: int | None = None  # the map's reference count the offsets are made for
        self._offsets = np.zeros((0, 0), np.int64)
        self._frames: deque[np.ndarray] = deque()

    @property
    def length(self) -> int | None:
        """The sequence length in use (set by the first vector pushed: it follows the map)."""
        return None if self._n is None else self._frames.maxlen

    def _setup(self, n: int) -> None:
        length = self.config.length_for(n)
        v = self.config.velocities()
        m = np.arange(length)
        # offsets[j, m]: how many references behind the end the line at velocity j is m frames back
        self._offsets = (np.sign(v)[:, None] * np.floor(np.abs(v)[:, None] * m + 0.5)).astype(
            np.int64
        )
        self._frames = deque(maxlen=length)
        self._n = n

    def reset(self) -> None:
        self._frames.clear()
        self._n = None

    def push(self, d: np.ndarray) -> np.ndarray:
        d = np.asarray(d, dtype=np.float64)
        if d.ndim != 1 or d.size == 0:
            raise ValueError("a difference vector must be a non-empty 1-D array")
        if self._frames and d.shape != self._frames[-1].shape:
            raise ValueError(
                f"difference vector has {d.size} references, earlier frames had "
                f"{self._frames[-1].size}: reset() between maps"
            )
        if self._n != d.size:
            self._setup(d.size)
        self._frames.append(contrast_enhance(d, self.config.window))
        n = d.size
        refs = np.arange(n)
        best = np.full(n, np.inf)
        for offsets in self._offsets:
            total = np.zeros(n)
            # m frames back is self._frames[-1 - m]
            for m, enhanced in enumerate(reversed(self._frames)):
                total += enhanced[np.clip(refs - offsets[m], 0, n - 1)]
            np.minimum(best, total, out=best)
        return -best


class SequenceLocalizer(ScoreWrapper):
    """Any Localizer with SeqSLAM sequence matching over its per-frame scores (``name+seq``).

    The inner backend does all the image work; this wrapper turns each of its predictions into a
    difference vector, pushes it through a :class:`SequenceMatcher` and ranks by the sequence
    scores. Only frames up to the current one are used. Training, weights and checkpoints are
    the inner backend's: sequence matching learns nothing.
    """

    name = "seq"
    Config = SeqConfig

    def __init__(self, inner: Localizer, config: SeqConfig | None = None):
        super().__init__(inner, config)
        self.matcher = SequenceMatcher(self.config)

    def clear(self) -> None:
        self.matcher.reset()

    def fuse(self, scores: np.ndarray, frame) -> np.ndarray:
        return self.matcher.push(difference_from_scores(scores))
