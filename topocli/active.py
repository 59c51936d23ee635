"""Active localisation: next-best-view planning by nearest-neighbour Q-learning, as in §3.3 of
Yoshida et al., "Classification and Embedding of Semantic Scene Graphs for Active Cross-Domain
Self-Localization", over any single-view backend.

An episode is ``views`` = 4 perception–plan–action steps along a route (a flight of the
dataset): at each viewpoint the backend's scores of the view become the state — the
class-specific reciprocal-rank vector over the map's places (1 / rank of each place, a place
scoring as its best view) — and, except at the last viewpoint, the planner picks an action, a
forward move of 1 … ``actions`` times ``step`` metres along the route (the seed: 1–10 m). The
views seen so far are fused by the S2G paper's Bayes filter (:func:`topocli.methods.temporal.rrf.fuse_views`:
noise-free odometry motion, reciprocal rank fusion); the reward, given at the final viewpoint,
is the reciprocal rank of the true place in that belief.

The planner is Q-learning with nearest neighbours (Shah & Xie, "Q-learning with Nearest
Neighbors", NeurIPS 2018, with the S2G paper's k = 4, γ = 0.9, α = 0.1): Q-values are kept at anchor
states — every state met in training (a state is a function of its frame, so one anchor per
frame) — and Q(s, ·) is the mean over the k anchors nearest to s (L2); an update moves the
action's value at those k anchors by α towards the target (the reward after the last action,
γ max Q of the next state before it). Exploration is ε-greedy (ε not stated by the seed: 0.1).

Views come from the recorded flights: a move of d metres lands on the first frame at least d
metres further along the route (frames are 0.14 m apart on the default benchmark; a move past
the route's end stays at its last frame). Rendering the same pose again would give the same
image, so this is the simulator's view after the action, without re-rendering it.

Training and test use different domains, as the S2G paper's seasons: e.g. the planner learns on the
day flights of the test scenes (``test``) and is tested on their night flights
(``test-night``); the classifier is fitted on the map in either case.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from topocli.methods.temporal.rrf import MotionModel, fuse_views, reciprocal_ranks


@dataclass
class ActiveConfig:
    views: int = 4  # n: viewpoints (perceptions) per episode; views − 1 actions between them
    actions: int = 10  # |A|: forward moves of 1 … actions × step metres
    step: float = 1.0  # metres per action unit (the seed: 1 m; scale it to short routes)
    gamma: float = 0.9
    alpha: float = 0.1
    k: int = 4  # NNQL's neighbourhood
    epsilon: float = 0.1  # ε-greedy exploration in training (not stated by the S2G paper)
    episodes: int = 10_000  # training episodes per environment (the S2G paper's, in its one campus)
    test_episodes: int = 1_000  # test episodes per environment
    rrf_k: float = 60.0  # the filter's reciprocal-rank constant (Cormack et al.)

    def __post_init__(self) -> None:
        if self.views < 2 or self.actions < 1 or self.k < 1:
            raise ValueError("views >= 2, actions >= 1 and k >= 1 required")
        if self.step <= 0 or not 0 < self.gamma < 1 or not 0 < self.alpha <= 1:
            raise ValueError("step > 0, gamma in (0, 1) and alpha in (0, 1] required")
        if not 0 <= self.epsilon <= 1 or self.episodes < 1 or self.test_episodes < 1:
            raise ValueError("epsilon in [0, 1], episodes >= 1 and test_episodes >= 1 required")


@dataclass
class Route:
    """One flight with the backend's scores of every frame."""

    poses: np.ndarray  # (F, 4) x, y, z, yaw
    scores: np.ndarray  # (F, micro nodes) the backend's scores, higher is better
    gt_macro: np.ndarray  # (F,) the true place of each frame (rewards and accuracy only)
    arc: np.ndarray = field(init=False)  # metres travelled at each frame

    def __post_init__(self) -> None:
        steps = np.hypot(*np.diff(self.poses[:, :2], axis=0).T) if len(self.poses) > 1 else []
        self.arc = np.concatenate([[0.0], np.cumsum(steps)])

    def advance(self, frame: int, metres: float) -> int:
        """The first frame at least ``metres`` further along the route (or the last one)."""
        j = int(np.searchsorted(self.arc, self.arc[frame] + metres - 1e-9))
        return min(j, len(self.arc) - 1)


def place_state(scores: np.ndarray, macro_of: np.ndarray, n_places: int) -> np.ndarray:
    """The class-specific reciprocal-rank vector: 1 / rank of every place (ties share the best
    rank), a place scoring as its best micro node."""
    return reciprocal_ranks(best_per_place(scores, macro_of, n_places), 0.0).astype(np.float32)


def best_per_place(scores: np.ndarray, macro_of: np.ndarray, n_places: int) -> np.ndarray:
    """Each place's score: the best of its micro nodes' scores."""
    best = np.full(n_places, -np.inf)
    np.maximum.at(best, macro_of, scores)
    return best


class NNQ:
    """Nearest-neighbour Q-learning over anchor states (see the module docstring)."""

    def __init__(self, dim: int, n_actions: int, k: int, alpha: float, gamma: float):
        self.dim, self.n_actions, self.k, self.alpha, self.gamma = dim, n_actions, k, alpha, gamma
        self.states = np.zeros((0, dim), dtype=np.float32)
        self.q = np.zeros((0, n_actions))
        self._keys: dict = {}

    def _near(self, s: np.ndarray) -> np.ndarray:
        d = ((self.states - s) ** 2).sum(axis=1)
        k = min(self.k, len(d))
        return np.argpartition(d, k - 1)[:k]

    def values(self, s: np.ndarray) -> np.ndarray:
        """Q(s, ·): the mean over the k nearest anchors (zeros before any anchor exists)."""
        if len(self.states) == 0:
            return np.zeros(self.n_actions)
        return self.q[self._near(s)].mean(axis=0)

    def anchor(self, s: np.ndarray, key=None) -> None:
        """Add ``s`` as an anchor (once per ``key``), its values initialised from its neighbours."""
        if key is not None and key in self._keys:
            return
        init = self.values(s)
        self.states = np.vstack([self.states, s[None].astype(np.float32)])
        self.q = np.vstack([self.q, init[None]])
        if key is not None:
            self._keys[key] = len(self.states) - 1

    def update(self, s: np.ndarray, a: int, target: float) -> None:
        near = self._near(s)
        self.q[near, a] += self.alpha * (target - self.q[near, a])

    def act(self, s: np.ndarray, rng: np.random.Generator, epsilon: float = 0.0) -> int:
        if rng.random() < epsilon or len(self.states) == 0:
            return int(rng.integers(self.n_actions))
        v = self.values(s)
        best = np.flatnonzero(v == v.max())
        return int(best[0] if len(best) == 1 else rng.choice(best))


class Environment:
    """One map with its routes, the backend's scores and the filter's motion model."""

    def __init__(self, graph, routes: list[Route], config: ActiveConfig):
        self.graph, self.routes, self.c = graph, routes, config
        self.macro_of = graph.macro_of
        self.motion = MotionModel(graph)
        self._states: dict = {}

    def state(self, r: int, f: int) -> np.ndarray:
        key = (r, f)
        if key not in self._states:
            self._states[key] = place_state(
                self.routes[r].scores[f], self.macro_of, self.graph.n_macro
            )
        return self._states[key]

    def belief(self, r: int, frames: list[int]) -> np.ndarray:
        """The filter's micro-node scores after the views ``frames`` (the last is current)."""
        route = self.routes[r]
        views = [
            (tuple(route.poses[f]), reciprocal_ranks(route.scores[f], self.c.rrf_k)) for f in frames
        ]
        (pose, rr), past = views[-1], views[-2::-1]
        return fuse_views(self.motion, pose, rr, past)

    def true_rank(self, belief: np.ndarray, place: int) -> float:
        """1-based rank of ``place`` among the places by their best micro node's belief; places
        tied with it share the mean of their ranks (the rank expected when the tie is broken at
        random), so a belief that cannot tell the true place from others earns less."""
        best = best_per_place(belief, self.macro_of, self.graph.n_macro)
        tied = int((best == best[place]).sum())
        return int((best > best[place]).sum()) + (tied + 1) / 2

    def episode(self, policy, rng: np.random.Generator, start: tuple[int, int]):
        """(frames visited, states, actions) of one episode from ``start`` = (route, frame)."""
        r, f = start
        frames, states, actions = [f], [self.state(r, f)], []
        for _ in range(self.c.views - 1):
            a = policy(states[-1], rng)
            f = self.routes[r].advance(f, (a + 1) * self.c.step)
            actions.append(a)
            frames.append(f)
            states.append(self.state(r, f))
        return frames, states, actions

    def starts(self, n: int, rng: np.random.Generator) -> list[tuple[int, int]]:
        sizes = np.array([len(rt.poses) for rt in self.routes])
        flat = rng.integers(0, sizes.sum(), n)
        route = np.searchsorted(np.cumsum(sizes), flat, side="right")
        return [(int(r), int(x - (sizes[:r].sum()))) for r, x in zip(route, flat, strict=True)]


def train_planner(env: Environment, episodes: int, rng: np.random.Generator) -> NNQ:
    """NNQL on ``episodes`` episodes of one environment (see the module docstring)."""
    c = env.c
    q = NNQ(env.graph.n_macro, c.actions, c.k, c.alpha, c.gamma)
    for start in env.starts(episodes, rng):
        frames, states, actions = env.episode(lambda s, g: q.act(s, g, c.epsilon), rng, start)
        r = start[0]
        for f, s in zip(frames, states, strict=True):
            q.anchor(s, key=(r, f))
        place = int(env.routes[r].gt_macro[frames[-1]])
        reward = 1.0 / env.true_rank(env.belief(r, frames), place)
        for t, (s, a) in enumerate(zip(states[:-1], actions, strict=True)):
            last = t == len(actions) - 1
            target = reward if last else c.gamma * float(q.values(states[t + 1]).max())
            q.update(s, a, target)
    return q


def evaluate(env: Environment, policies: dict, episodes: int, seed: int) -> dict[str, dict]:
    """Top-1 accuracy at every viewpoint of ``episodes`` episodes per policy (the same start
    frames for every policy), from the latest filter output, as the S2G paper's §4.3."""
    starts = env.starts(episodes, np.random.default_rng(seed))
    out = {}
    for name, policy in policies.items():
        rng = np.random.default_rng(seed + 1)
        hits, final, travel = [], [], []
        for start in starts:
            frames, _, _ = env.episode(policy, rng, start)
            r = start[0]
            route = env.routes[r]
            ok = []
            for t in range(1, len(frames) + 1):
                belief = env.belief(r, frames[:t])
                ok.append(
                    bool(env.macro_of[int(np.argmax(belief))] == route.gt_macro[frames[t - 1]])
                )
            hits.extend(ok)
            final.append(ok[-1])
            travel.append(route.arc[frames[-1]] - route.arc[frames[0]])
        out[name] = {
            "top1": float(np.mean(hits)),
            "top1_final": float(np.mean(final)),
            "metres": float(np.mean(travel)),
            "hits": np.array(hits, dtype=bool),
        }
    return out
