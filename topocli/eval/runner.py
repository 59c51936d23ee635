"""Runs a backend over the sequences of a dataset and scores the predictions.

The runner embeds each environment's graph once (``prepare``), then feeds every sequence of
that environment frame by frame (``reset`` + ``step``), keeping the top-20 of each prediction
and per-stage timings. :func:`evaluate` turns the runs into per-environment metrics and their
mean ± std per evaluation set (docs/metrics.md).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from topocli.api import TOP_K, Localizer, check_modalities, rank_depth
from topocli.data.model import Dataset, Sequence
from topocli.eval import metrics as M
from topocli.graph.model import TopoGraph

RECALL_NS = tuple(range(1, TOP_K + 1))  # the recall curves' N unless a run ranks deeper


def recall_ns(depth: int) -> tuple[int, ...]:
    """N = 1 … ``depth``: the recall curves of a run whose predictions keep ``depth``."""
    return tuple(range(1, max(depth, TOP_K) + 1))


@dataclass
class SequenceRun:
    """Top-k predictions and timings for every frame of one sequence."""

    env_id: str
    seq_id: str
    split: str
    frame: np.ndarray  # (K,) frame index
    t: np.ndarray  # (K,)
    ranking: np.ndarray  # (K, k) micro ids (int32), best first
    scores: np.ndarray  # (K, k) their scores
    gt_micro: np.ndarray  # (K,) -1 where unknown
    gt_macro: np.ndarray  # (K,)
    positions: np.ndarray  # (K, 3), NaN where unknown
    matches: list[tuple[int, ...] | None] = field(default_factory=list)  # true match sets
    timings: dict[str, np.ndarray] = field(default_factory=dict)  # stage -> (K,) seconds


@dataclass
class BackendRun:
    spec: str
    sequences: list[SequenceRun]
    prepare_s: dict[str, float]
    search: dict[str, dict] = field(default_factory=dict)  # env -> how its map was searched


def run_sequence(
    backend: Localizer, seq: Sequence, on_frame: Callable[[], None] | None = None
) -> SequenceRun:
    backend.warm(seq)
    backend.reset()
    n = len(seq)
    depth = rank_depth()
    ranking = np.full((n, depth), -1, dtype=np.int32)  # micro ids; 80 bytes a frame at 20
    scores = np.full((n, depth), np.nan, dtype=np.float32)
    timings: dict[str, np.ndarray] = {"total": np.zeros(n)}
    for k, frame in enumerate(seq.frames(backend.modalities)):
        t0 = time.perf_counter()
        pred = backend.step(frame)
        timings["total"][k] = time.perf_counter() - t0
        r = np.asarray(pred.ranking[:depth], dtype=np.int64)
        ranking[k, : len(r)] = r
        scores[k, : len(r)] = np.asarray(pred.scores, dtype=np.float32)[r]
        for stage, sec in pred.timings.items():
            timings.setdefault(stage, np.zeros(n))[k] = sec
        if on_frame:
            on_frame()
    return SequenceRun(
        env_id=seq.env_id,
        seq_id=seq.id,
        split=seq.split,
        frame=seq.frame_index,
        t=seq.times,
        ranking=ranking,
        scores=scores,
        gt_micro=seq.gt_micro,
        gt_macro=seq.gt_macro,
        positions=seq.positions,
        matches=seq.matches,
        timings=timings,
    )


def run_backend(
    backend: Localizer,
    dataset: Dataset,
    sequences: list[Sequence],
    spec: str | None = None,
    on_frame: Callable[[], None] | None = None,
) -> BackendRun:
    """Run ``backend`` over ``sequences``; each environment's graph is prepared once.

    A backend that needs a modality these sequences or their graphs lack is refused first.
    """
    check_modalities(backend, dataset.modalities(sequences=sequences), f"dataset {dataset.root}")
    by_env: dict[str, list[Sequence]] = {}
    for s in sequences:
        by_env.setdefault(s.env_id, []).append(s)
    runs, prepare_s, search = [], {}, {}
    for env_id, env_seqs in by_env.items():
        env_runs, prepare_s[env_id], info = run_environment(
            backend, dataset.environments[env_id].graph, env_seqs, on_frame
        )
        runs.extend(env_runs)
        if info is not None:
            search[env_id] = info
    return BackendRun(spec=spec or backend.name, sequences=runs, prepare_s=prepare_s, search=search)


def run_environment(
    backend: Localizer,
    graph: TopoGraph,
    sequences: list[Sequence],
    on_frame: Callable[[], None] | None = None,
) -> tuple[list[SequenceRun], float, dict | None]:
    """One environment: its map prepared once, then every sequence stepped (runs, seconds the
    preparation took, how the map was searched — read after the steps, which it counts)."""
    t0 = time.perf_counter()
    backend.prepare(graph)
    prepare_s = time.perf_counter() - t0
    runs = [run_sequence(backend, s, on_frame) for s in sequences]
    return runs, prepare_s, backend.search_info()


# Key of an environment's result that holds its top-1 scores and hits (not a metric).
PR_POINTS = "_pr_points"


@dataclass(frozen=True, eq=False)
class PRPoints:
    """An environment's top-1 scores and whether each top-1 is right (``kind``: ``vpr`` over
    match sets, ``mna`` over places), in a canonical order (by score, then hit), so that two
    scorings of the same frames in any sequence order compare equal."""

    scores: np.ndarray
    hits: np.ndarray
    kind: str

    @classmethod
    def of(cls, scores: np.ndarray, hits: np.ndarray, kind: str) -> PRPoints:
        order = np.lexsort((hits, scores))
        return cls(np.asarray(scores)[order], np.asarray(hits)[order], kind)

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, PRPoints)
            and self.kind == other.kind
            and np.array_equal(self.scores, other.scores, equal_nan=True)
            and np.array_equal(self.hits, other.hits)
        )

    __hash__ = None  # type: ignore[assignment]


# Hit rates whose per-frame hits results.json keeps (for confidence intervals and paired tests).
HIT_METRICS = ("mna", "oha", "vpr@1")


# Frames scored at a time: the metrics' per-rank temporaries (frames × 20 places, hop counts,
# distances) are built for one block, so a 100 000-frame environment needs none of its size.
SCORE_BLOCK = 16_384


class EnvScorer:
    """The metrics of one environment's frames (with ground truth) accumulated a sequence at a
    time: each sequence's hit counts are added as it arrives (:data:`SCORE_BLOCK` frames at a
    time) and only its per-frame hits are kept, so a streaming ``compare`` can drop a
    sequence's rankings once scored. :meth:`result` equals scoring every frame at once
    (counts / frames), the per-frame hits in (sequence id, frame) order whatever order the
    sequences came in."""

    def __init__(self, graph: TopoGraph, radius_m: float, keep_hits: bool = True):
        self.graph, self.radius_m, self.keep_hits = graph, radius_m, keep_hits
        self.counts: dict[str, int] = {}
        self.sizes = {"frames": 0, "positioned": 0, "with_set": 0}
        self.no_match = 0
        self.ns: tuple[int, ...] = RECALL_NS
        self._hits: list[tuple[str, int, dict[str, list[np.ndarray]]]] = []
        # the top-1 score and whether the top-1 is right, for the precision–recall curve
        self._pr: dict[str, list[np.ndarray]] = {}

    def add(self, run: SequenceRun) -> None:
        matches = run.matches or [None] * len(run.frame)
        self.no_match += sum(m == () for m in matches)
        keep = run.gt_macro >= 0
        hits: dict[str, list[np.ndarray]] = {}
        self._hits.append((run.seq_id, len(self._hits), hits))
        if not keep.any():
            return
        self.ns = recall_ns(run.ranking.shape[1])
        # graphs with fewer than 20 micro nodes rank them all: the width of the first scored
        # frame (every frame of a run ranks as many)
        width = int((run.ranking[np.flatnonzero(keep)[0]] >= 0).sum())
        for i in range(0, len(run.frame), SCORE_BLOCK):
            b = slice(i, i + SCORE_BLOCK)
            _score_block(
                self.graph,
                run.ranking[b, :width],
                run.gt_micro[b],
                run.gt_macro[b],
                run.positions[b],
                matches[b],
                self.radius_m,
                self.counts,
                self.sizes,
                hits if self.keep_hits else None,
                self.ns,
                run.scores[b, 0],
                self._pr,
            )

    def result(self, hits: dict | None = None) -> dict[str, float] | None:
        """The metrics (None without frames with ground truth); ``hits`` given: filled with
        the per-frame 0/1 of :data:`HIT_METRICS` (kept unless made with ``keep_hits=False``)."""
        if not self.sizes["frames"]:
            return None
        sizes = self.sizes
        out: dict[str, float] = {}
        for name, c in self.counts.items():
            n = sizes[
                "with_set"
                if name.startswith("vpr@")
                else "positioned"
                if name.startswith("recall@")
                else "frames"
            ]
            out[name] = c / n
        if not sizes["positioned"]:
            out.update({f"recall@{n}@rho": float("nan") for n in self.ns})
        # precision–recall over the place-recognition hits where frames have match sets,
        # else over the top-1 place (MNA)
        kind = "vpr" if sizes["with_set"] else "mna"
        pr_scores = np.concatenate(self._pr.get(f"{kind}_scores", [np.zeros(0)]))
        pr_hits = np.concatenate(self._pr.get(f"{kind}_hits", [np.zeros(0, dtype=bool)]))
        if len(pr_hits):
            out["pr_auc"] = M.pr_auc(pr_hits, pr_scores)
            out["pr_r100p"] = M.recall_at_full_precision(pr_hits, pr_scores)
        keys = _metric_keys(self.graph, bool(sizes["with_set"]), self.ns)
        out = {k: out[k] for k in keys if k in out}
        if hits is not None:
            ordered = [h for _, _, h in sorted(self._hits, key=lambda x: x[:2])]
            for name in dict.fromkeys(k for h in ordered for k in h):
                parts = [a for h in ordered for a in h.get(name, [])]
                hits[name] = np.concatenate(parts) if parts else np.zeros(0, dtype=bool)
        if self.no_match:
            for name in [k for k in out if k.split("@")[0] in ("mna", "oha", "r", "p", "vpr")]:
                scored = sizes["with_set"] if name.startswith("vpr@") else sizes["frames"]
                out[f"{name}/all"] = M.over_all_queries(out[name], scored, self.no_match)
        out["frames"] = float(sizes["frames"])
        out["no_match_frames"] = float(self.no_match)
        if len(pr_hits):
            out[PR_POINTS] = PRPoints.of(pr_scores, pr_hits, kind)  # pooled for the pictures
        return out


def env_metrics(
    graph: TopoGraph, runs: list[SequenceRun], radius_m: float, hits: dict | None = None
) -> dict[str, float] | None:
    """All metrics for the frames (with ground truth) of one environment; None if it has none.

    Where frames carry match sets (place-recognition layouts), ``vpr@N`` is Recall@N over the
    frames with a true match; where some frames are known to have none, every hit rate is also
    given over all frames with known truth (``mna/all``, ``r@N/all``, ``vpr@N/all``).

    Scored in blocks of :data:`SCORE_BLOCK` frames, a sequence at a time (:class:`EnvScorer`):
    each block gives hit counts and the counts add up, so the rates are exactly those of
    scoring every frame at once (count / frames)."""
    scorer = EnvScorer(graph, radius_m, keep_hits=hits is not None)
    for r in runs:
        scorer.add(r)
    return scorer.result(hits)


def _metric_keys(graph: TopoGraph, with_set: bool, ns: tuple[int, ...] = RECALL_NS) -> list[str]:
    """The metrics' keys in results.json's order."""
    names = ["mna", "oha", "micro"]
    if all(m.kind == "cell" for m in graph.macro_nodes):
        names.append("top1")
    names += [f"r@{n}" for n in ns] + [f"p@{n}" for n in ns]
    names += [f"recall@{n}@rho" for n in ns]
    if with_set:
        names += [f"vpr@{n}" for n in ns]
    return names + ["pr_auc", "pr_r100p"]


def _score_block(
    graph: TopoGraph,
    ranking: np.ndarray,
    gt_micro: np.ndarray,
    gt_macro: np.ndarray,
    pos: np.ndarray,
    matches: list,
    radius_m: float,
    counts: dict[str, int],
    sizes: dict[str, int],
    hits: dict | None,
    ns: tuple[int, ...] = RECALL_NS,
    top1_scores: np.ndarray | None = None,
    pr: dict | None = None,
) -> None:
    """Add one block of frames' hit counts (and per-frame hits) to ``counts`` / ``hits``, and
    the top-1 scores with their hits to ``pr``."""
    keep = gt_macro >= 0
    if not keep.any():
        return
    ranking, gt_micro, gt_macro, pos = ranking[keep], gt_micro[keep], gt_macro[keep], pos[keep]
    if top1_scores is not None:
        top1_scores = np.asarray(top1_scores)[keep]
    matches = [m for m, k in zip(matches, keep, strict=True) if k]
    n = len(gt_macro)
    ranked_macro = graph.macro_of[ranking]
    # every hop metric asks whether a place is within one hop (docs/metrics.md): on a large graph
    # that is a look-up in the adjacency, not a search per true place
    hops = functools.partial(graph.hops_between, limit=1)

    def add(name: str, rate: float, frames: int) -> None:
        counts[name] = counts.get(name, 0) + int(round(rate * frames))

    if hits is not None:  # per-frame 0/1 of the HIT_METRICS, in frame order
        hits.setdefault("mna", []).append(ranked_macro[:, 0] == gt_macro)
        hits.setdefault("oha", []).append(hops(ranked_macro[:, 0], gt_macro) <= 1)
    add("mna", M.macro_node_accuracy(ranked_macro[:, 0], gt_macro), n)
    if pr is not None and top1_scores is not None:
        pr.setdefault("mna_scores", []).append(top1_scores)
        pr.setdefault("mna_hits", []).append(ranked_macro[:, 0] == gt_macro)
    add("oha", M.one_hop_accuracy(ranked_macro[:, 0], gt_macro, hops), n)
    add("micro", M.micro_accuracy(ranking[:, 0], gt_micro), n)
    if all(m.kind == "cell" for m in graph.macro_nodes):
        add("top1", M.top1_place_accuracy(ranked_macro[:, 0], gt_macro), n)
    for k, v in M.hop_recall_at_n(ranked_macro, gt_macro, hops, ns).items():
        add(f"r@{k}", v, n)
    for k, v in M.place_recall_at_n(ranked_macro, gt_macro, ns).items():
        add(f"p@{k}", v, n)
    positioned = int(np.all(np.isfinite(pos), axis=1).sum())
    if positioned:
        for k, v in M.metric_recall_at_n(ranked_macro, pos, graph.positions, radius_m, ns).items():
            add(f"recall@{k}@rho", v, positioned)
    with_set = [k for k, m in enumerate(matches) if m]
    if with_set:
        sets = [matches[k] for k in with_set]
        for k, v in M.match_recall_at_n(ranking[with_set], sets, ns).items():
            add(f"vpr@{k}", v, len(with_set))
        if pr is not None and top1_scores is not None:
            pr.setdefault("vpr_scores", []).append(top1_scores[with_set])
            pr.setdefault("vpr_hits", []).append(
                np.array([int(ranking[k, 0]) in matches[k] for k in with_set], dtype=bool)
            )
        if hits is not None:
            hits.setdefault("vpr@1", []).append(
                np.array([int(ranking[k, 0]) in matches[k] for k in with_set], dtype=bool)
            )
    sizes["frames"] += n
    sizes["positioned"] += positioned
    sizes["with_set"] += len(with_set)


def pack_hits(h: np.ndarray) -> str:
    """Per-frame 0/1 hits as a compact string of '0' and '1' (results.json)."""
    return "".join("1" if v else "0" for v in np.asarray(h, dtype=bool))


def unpack_hits(text: str) -> np.ndarray:
    return np.frombuffer(text.encode("ascii"), dtype=np.uint8) == ord("1")


def env_results(
    graph: TopoGraph, runs: list[SequenceRun], sets: list[str], radius_m: float
) -> dict[str, tuple[dict[str, float], dict[str, np.ndarray]] | None]:
    """Per set, one environment's metrics and per-frame hits (None without ground truth), from
    its runs alone (:class:`SetScorer` is the same a sequence at a time, as compare scores)."""
    scorer = SetScorer(graph, sets, radius_m)
    for r in runs:
        scorer.add(r)
    return scorer.result()


class SetScorer:
    """:func:`env_results` accumulated a sequence at a time: one :class:`EnvScorer` per set."""

    def __init__(self, graph: TopoGraph, sets: list[str], radius_m: float):
        self.sets = list(sets)
        self.scorers = {s: EnvScorer(graph, radius_m) for s in self.sets}
        self.seen: set[str] = set()

    def add(self, run: SequenceRun) -> None:
        if run.split in self.scorers:
            self.scorers[run.split].add(run)
            self.seen.add(run.split)

    def result(self) -> dict[str, tuple[dict[str, float], dict[str, np.ndarray]] | None]:
        out = {}
        for split in self.sets:
            if split not in self.seen:
                continue
            # per-frame hits in (sequence id, frame) order whatever the run's order: the
            # per-frame hits of two backends line up for paired tests, and the bootstrap
            # sees one order
            hits: dict[str, np.ndarray] = {}
            m = self.scorers[split].result(hits)
            out[split] = None if m is None else (m, hits)
        return out


def aggregate(
    per_env: dict[str, dict[str, tuple[dict[str, float], dict[str, np.ndarray]] | None]],
    n_frames: dict[str, int],
    sets: list[str],
    radius: float,
    seed: int = 0,
) -> dict:
    """Per-set results from each environment's :func:`env_results` (``per_env``: env → set →
    result) and the frame count of each set: mean ± std and 95 % bootstrap interval over the
    environments (:func:`~topocli.eval.metrics.bootstrap_mean_ci`, seeded) for the
    :data:`HIT_METRICS`, per-frame hits of those, recall curves, frame counts."""
    out: dict[str, dict] = {}
    for split in sets:
        done = {e: r[split] for e, r in sorted(per_env.items()) if r.get(split) is not None}
        per_env_m = {e: m for e, (m, _) in done.items()}
        env_hits = {e: h for e, (_, h) in done.items()}
        counts = ("frames", "no_match_frames", PR_POINTS)
        names = sorted(
            {k for m in per_env_m.values() for k in m if k not in counts}, key=_metric_order
        )
        ns = tuple(sorted(int(k[2:]) for k in names if k.startswith("r@") and "/" not in k))
        metrics = {}
        for name in names:
            vals = {e: m[name] for e, m in per_env_m.items() if name in m}
            mean, std = M.mean_std(vals)
            metrics[name] = {"mean": mean, "std": std, "per_env": vals}
            if name in HIT_METRICS:
                per = [env_hits[e][name] for e in sorted(env_hits) if name in env_hits[e]]
                metrics[name]["ci95"] = list(M.bootstrap_mean_ci(per, seed=seed))
        out[split] = {
            "n_envs": len(per_env_m),
            "n_frames": int(n_frames.get(split, 0)),
            "n_frames_with_gt": int(sum(m["frames"] for m in per_env_m.values())),
            "n_frames_no_match": int(sum(m["no_match_frames"] for m in per_env_m.values())),
            "hits": {
                e: {k: pack_hits(v) for k, v in h.items()} for e, h in sorted(env_hits.items())
            },
            "radius_m": radius,
            "metrics": metrics,
            "hop_recall_curve": [metrics[f"r@{n}"]["mean"] for n in ns] if per_env_m else [],
            "metric_recall_curve": [metrics[f"recall@{n}@rho"]["mean"] for n in ns]
            if per_env_m
            else [],
            "vpr_recall_curve": [metrics[f"vpr@{n}"]["mean"] for n in ns]
            if "vpr@1" in metrics
            else [],
        }
        curve = _pooled_pr_curve(per_env_m)
        if curve is not None:
            out[split]["pr_curve"] = curve
    return out


def _pooled_pr_curve(per_env_m: dict[str, dict]) -> dict | None:
    """The precision–recall curve of a set's frames pooled over its environments (the
    pictures'; the tables give the mean over environments), at most 101 points."""
    parts = [m[PR_POINTS] for m in per_env_m.values() if PR_POINTS in m]
    if not parts:
        return None
    scores = np.concatenate([p.scores for p in parts])
    hits = np.concatenate([p.hits for p in parts])
    precision, recall = M.precision_recall_points(hits, scores)
    if len(precision) > 101:
        keep = np.unique(np.linspace(0, len(precision) - 1, 101).round().astype(int))
        precision, recall = precision[keep], recall[keep]
    return {
        "over": "vpr@1" if parts[0].kind == "vpr" else "mna",
        "envs": len(parts),
        "frames": int(len(hits)),
        "auc": M.pr_auc(hits, scores),
        "precision": [round(float(v), 5) for v in precision],
        "recall": [round(float(v), 5) for v in recall],
    }


def evaluate(
    dataset: Dataset,
    run: BackendRun,
    sets: list[str],
    radius_m: float | None = None,
    seed: int = 0,
) -> dict:
    """Per-set results of a whole run (:func:`env_results` of each environment, then
    :func:`aggregate`)."""
    radius = radius_m or dataset.recall_radius_m
    per_env = {
        env_id: env_results(
            dataset.environments[env_id].graph,
            [r for r in run.sequences if r.env_id == env_id],
            sets,
            radius,
        )
        for env_id in sorted({r.env_id for r in run.sequences if r.split in sets})
    }
    n_frames = {s: sum(len(r.frame) for r in run.sequences if r.split == s) for s in sets}
    return aggregate(per_env, n_frames, sets, radius, seed)


def latency(run: BackendRun) -> dict[str, dict[str, float]]:
    """Median and p95 per stage over every step of the run (seconds)."""
    return latency_of([r.timings for r in run.sequences])


def latency_of(timings: list[dict[str, np.ndarray]]) -> dict[str, dict[str, float]]:
    """:func:`latency` from the sequences' stage timings alone (what a streaming run keeps)."""
    stages = sorted({s for t in timings for s in t}, key=lambda s: (s == "total", s))
    return {s: M.latency_summary(np.concatenate([t[s] for t in timings if s in t])) for s in stages}


def _metric_order(name: str) -> tuple:
    """mna, oha, micro, top1, r@N, recall@N@rho, vpr@N; each ``/all`` after its plain form."""
    base, _, over = name.partition("/")
    head = {"mna": 0, "oha": 1, "micro": 2, "top1": 3, "pr_auc": 8, "pr_r100p": 9}
    if base in head:
        return (head[base], 0, over)
    kind, _, rest = base.partition("@")
    return ({"r": 4, "recall": 5, "vpr": 6}.get(kind, 7), int(rest.split("@")[0]), over)
