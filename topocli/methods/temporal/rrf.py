"""The multi-view Bayes filter of Yoshida et al., "Classification and Embedding of Semantic Scene
Graphs for Active Cross-Domain Self-Localization" §3.2, as a wrapper for any backend (``name+rrf``,
or ``--fusion rrf`` on ``localize`` and ``compare``).

The S2G paper fuses each new view into a belief over places with a Bayes filter whose motion model is
noise-free (a forward move along the route shifts the belief exactly, no marginalisation) and
whose Bayes-rule update is replaced by reciprocal rank fusion (Cormack, Clarke & Büttcher,
"Reciprocal rank fusion outperforms Condorcet and individual rank learning methods", SIGIR 2009:
``RRF(d) = Σ_r 1 / (k + r(d))``, k = 60). Its belief lives on a finer grid than the classifier's
places and is marginalised to places to read it.

Here the belief lives on a grid finer than the places, as the S2G paper's: states every
``resolution`` metres near the places at ``headings`` headings, plus the micro nodes themselves;
each state reads out as the micro node it sees (the nearest place's view with the nearest
heading), and the belief is marginalised to the micro nodes, which every backend scores, by
taking each one's best state (a classifier's place scores reach all the views of a place alike).
For the current frame t and each of the last ``length`` − 1 viewpoints τ kept (each at least
``spacing`` metres of travel from the previous one, the S2G paper's episodes of n = 4 views after
moves of 1–10 m), the noise-free motion model carries every state s back to where it implies
the camera was at τ: s's position plus the odometry displacement from t to τ expressed in s's
heading, s's heading turned by the odometry's change of yaw, and π_τ(s) the micro node seen
from there. The fused score of s is

    1 / (k + rank_t(m(s))) + Σ_τ 1 / (k + rank_τ(π_τ(s)))

with ranks 1 = best (ties share the best rank), so a hypothesis that the earlier views, moved
by the odometry, also ranked high wins. Odometry is the frames' relative poses only (the change
from one frame to the next, never a position on the map); frames without a pose, or
``motion="none"``, keep every hypothesis where it is (plain rank fusion over time).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from topocli.api import Localizer
from topocli.data.model import Frame
from topocli.graph.model import TopoGraph
from topocli.methods.temporal.wrapper import ScoreWrapper

MOTIONS = ("odometry", "none")
HEADING_BINS = 72  # 5° bins of the motion model's heading lookup


@dataclass
class RRFConfig:
    k: float = 60.0  # Cormack et al.'s constant
    length: int = 4  # viewpoints fused, the current one included (the S2G paper's n = 4)
    # metres of travel between fused viewpoints (the S2G paper's 1 m step); 0: all
    spacing: float = 1.0
    motion: str = "odometry"  # "odometry": noise-free motion from frame poses; "none": stay put
    radius: float | None = None  # farthest implied position from a place; None: 1.5 × median edge
    resolution: float = 0.5  # metres between the filter's grid states (finer than the places)
    headings: int = 8  # headings per grid state

    def __post_init__(self) -> None:
        if self.k < 0:
            raise ValueError("k must be >= 0")
        if self.length < 1:
            raise ValueError("length must be >= 1")
        if self.spacing < 0:
            raise ValueError("spacing must be >= 0 metres")
        if self.motion not in MOTIONS:
            raise ValueError(f"motion must be one of {', '.join(MOTIONS)}")
        if self.radius is not None and self.radius <= 0:
            raise ValueError("radius must be > 0 metres")
        if self.resolution <= 0 or self.headings < 1:
            raise ValueError("resolution > 0 metres and headings >= 1 required")


def reciprocal_ranks(scores: np.ndarray, k: float) -> np.ndarray:
    """``1 / (k + rank)`` per item, rank 1 = the highest score, tied items sharing the best rank
    of their tie (so a place classifier's equal view scores are not ordered by id)."""
    from scipy.stats import rankdata

    return 1.0 / (k + rankdata(-np.asarray(scores, dtype=np.float64), method="min"))


def rrf(rank_lists: list[np.ndarray], k: float = 60.0) -> np.ndarray:
    """Reciprocal rank fusion of score vectors over the same items: Σ_r 1 / (k + rank_r)."""
    return np.sum([reciprocal_ranks(s, k) for s in rank_lists], axis=0)


class MotionModel:
    """Noise-free motion over a fine state space (the S2G paper's Bayes-filter grid, finer than the
    places): states are cells of ``resolution`` metres within ``radius`` of a place, each at
    ``headings`` headings, plus every micro node itself (its place's position and its heading).
    Each state reads out as one micro node — the nearest place's view with the nearest heading
    — and :meth:`implied` carries every state back by a relative pose to the micro node the
    camera would have seen from there; :meth:`marginal` reads a state vector out per micro node
    (the best state of each, the S2G paper's marginalisation to the classifier's places)."""

    def __init__(
        self,
        graph: TopoGraph,
        radius: float | None = None,
        resolution: float = 0.5,
        headings: int = 8,
    ):
        from scipy.spatial import cKDTree

        self.xy = np.zeros((graph.n_macro, 2))  # indexed by macro id
        for m in graph.macro_nodes:
            self.xy[m.id] = m.position[:2]
        self.tree = cKDTree(self.xy)
        self.micro_yaw = graph.micro_yaw
        if radius is None:
            lengths = [e.length for e in graph.edges if e.length > 0]
            radius = 1.5 * float(np.median(lengths)) if lengths else np.inf
        self.radius = radius
        width = max(len(m.views) for m in graph.macro_nodes)
        self.members = np.full((graph.n_macro, width), -1, dtype=np.int64)
        for m in graph.macro_nodes:
            ids = [v.id for v in m.views]
            self.members[m.id, : len(ids)] = ids
        # The states: every micro node, then grid cells near the places at every heading.
        pos = [self.xy[graph.macro_of]]
        yaw = [graph.micro_yaw]
        reach = radius / 2 if np.isfinite(radius) else 4 * resolution  # where a camera can be
        lo, hi = self.xy.min(0) - reach, self.xy.max(0) + reach
        gx, gy = np.meshgrid(
            *(np.arange(a, b + 1e-9, resolution) for a, b in zip(lo, hi, strict=True))
        )
        cells = np.stack([gx.ravel(), gy.ravel()], axis=1)
        cells = cells[self.tree.query(cells)[0] <= reach]
        turn = 2 * np.pi * np.arange(headings) / headings
        pos.append(np.repeat(cells, headings, axis=0))
        yaw.append(np.tile(turn, len(cells)))
        self.pos = np.concatenate(pos)
        self.yaw = np.concatenate(yaw)
        self._build_lookup()
        self.state_micro = self._micro_at(self.pos, self.yaw)
        self.n_micro = graph.n_micro

    def _build_lookup(self) -> None:
        """Rasters for :meth:`_micro_at`: the nearest place of every ``cell`` × ``cell`` square
        over the map (−1 farther than ``radius``; at most ~4 M cells, 0.1 m on maps up to
        200 m across) and, per place and heading bin (``HEADING_BINS`` = 5° each), its view
        with the nearest heading — lookups instead of a tree query per state and frame."""
        margin = self.radius if np.isfinite(self.radius) else 1.0
        self.lo = self.xy.min(0) - margin
        span = self.xy.max(0) + margin - self.lo
        self.cell = max(0.1, float(np.sqrt(span[0] * span[1] / 4e6)))
        shape = np.maximum(np.ceil(span / self.cell).astype(int), 1)
        cx, cy = np.meshgrid(
            *((np.arange(n) + 0.5) * self.cell + o for n, o in zip(shape, self.lo, strict=True)),
            indexing="ij",
        )
        dist, place = self.tree.query(np.stack([cx.ravel(), cy.ravel()], axis=1))
        place[dist > self.radius] = -1
        self.cell_place = place.reshape(shape).astype(np.int32)
        centres = 2 * np.pi * np.arange(HEADING_BINS) / HEADING_BINS
        cand = self.members  # (places, views)
        diff = np.abs(
            np.angle(
                np.exp(
                    1j * (self.micro_yaw[np.maximum(cand, 0)][:, None, :] - centres[None, :, None])
                )
            )
        )
        diff[np.broadcast_to(cand[:, None, :] < 0, diff.shape)] = np.inf
        self.place_heading = np.take_along_axis(cand, diff.argmin(axis=2), axis=1)  # (places, bins)

    def _micro_at(self, pos: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """The micro node seen from each (position, heading): the nearest place's view with the
        nearest heading (to the raster's 0.1 m and 5°); −1 farther than ``radius`` from every
        place or off the raster."""
        idx = np.floor((pos - self.lo) / self.cell).astype(np.int64)
        shape = np.array(self.cell_place.shape)
        inside = ((idx >= 0) & (idx < shape)).all(axis=1)
        idx = np.where(inside[:, None], idx, 0)
        place = np.where(inside, self.cell_place[idx[:, 0], idx[:, 1]], -1)
        hb = np.rint(yaw / (2 * np.pi / HEADING_BINS)).astype(np.int64) % HEADING_BINS
        return np.where(place >= 0, self.place_heading[np.maximum(place, 0), hb], -1)

    def implied(self, dx: float, dy: float, dyaw: float) -> np.ndarray:
        """Per state, the micro node seen at relative pose (dx, dy, dyaw) of the state's camera
        frame (−1: off the map)."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        pos = self.pos + np.stack([c * dx - s * dy, s * dx + c * dy], axis=1)
        return self._micro_at(pos, self.yaw + dyaw)

    def marginal(self, state_scores: np.ndarray) -> np.ndarray:
        """The best state's score for each micro node (every micro node is a state itself)."""
        out = np.full(self.n_micro, -np.inf)
        ok = self.state_micro >= 0
        np.maximum.at(out, self.state_micro[ok], state_scores[ok])
        return out


def relative_pose(now: tuple, then: tuple) -> tuple[float, float, float]:
    """``then`` in the camera frame of ``now`` (x forward along yaw, y to the left), and the
    change of yaw from now to then; poses are (x, y, z, yaw)."""
    c, s = np.cos(now[3]), np.sin(now[3])
    dx, dy = then[0] - now[0], then[1] - now[1]
    return c * dx + s * dy, -s * dx + c * dy, then[3] - now[3]


def fuse_views(
    motion: MotionModel | None, pose: tuple | None, rr: np.ndarray, past: list[tuple]
) -> np.ndarray:
    """The filter's micro-node scores for the current view (pose, reciprocal ranks ``rr``) and
    earlier ones ``past`` [(pose, rr), …]: each state's reciprocal ranks summed over the views,
    the earlier ones moved by the odometry, then each micro node's best state. Without a motion
    model or a current pose, the views' reciprocal ranks are summed as they are."""
    if motion is None or pose is None:
        return rr + sum((then_rr for _, then_rr in past), np.zeros_like(rr))
    here = np.maximum(motion.state_micro, 0)
    fused = np.where(motion.state_micro >= 0, rr[here], 0.0)
    for then_pose, then_rr in past:
        if then_pose is None:  # no odometry to that view: its hypotheses stay where they are
            fused += np.where(motion.state_micro >= 0, then_rr[here], 0.0)
            continue
        src = motion.implied(*relative_pose(pose, then_pose))
        fused += np.where(src >= 0, then_rr[np.maximum(src, 0)], 0.0)
    return motion.marginal(fused)


class RRFLocalizer(ScoreWrapper):
    """Any Localizer with the S2G paper's multi-view Bayes filter (noise-free motion, RRF update)."""

    name = "rrf"
    Config = RRFConfig

    def __init__(self, inner: Localizer, config: RRFConfig | None = None):
        super().__init__(inner, config)
        if self.config.motion == "odometry":
            # The motion model reads each frame's pose: refuse pose-free data before any work
            # (without odometry every hypothesis would stay on its node while the camera moves).
            self.modalities = frozenset(self.modalities | {"pose"})
        self.motion: MotionModel | None = None
        self._views: deque = deque(maxlen=max(self.config.length - 1, 0))
        self._last_pose = None
        self._travel = 0.0

    def prepare(self, graph: TopoGraph) -> None:
        self.motion = MotionModel(
            graph, self.config.radius, self.config.resolution, self.config.headings
        )
        super().prepare(graph)

    def clear(self) -> None:
        self._views.clear()
        self._last_pose = None
        self._travel = 0.0

    def fuse(self, scores: np.ndarray, frame: Frame) -> np.ndarray:
        c = self.config
        rr = reciprocal_ranks(scores, c.k)
        pose = frame.pose
        mm = self.motion if c.motion == "odometry" else None
        fused = fuse_views(mm, pose, rr, list(self._views))
        # Travel since the last kept viewpoint decides whether this one is kept.
        if pose is not None and self._last_pose is not None:
            self._travel += float(
                np.hypot(pose[0] - self._last_pose[0], pose[1] - self._last_pose[1])
            )
        self._last_pose = pose
        if self._views.maxlen and (not self._views or pose is None or self._travel >= c.spacing):
            self._views.appendleft((pose, rr))
            self._travel = 0.0
        return fused
