"""Runs a backend over the sequences of a dataset and scores the predictions.

The runner embeds each environment's graph once (``prepare``), then feeds every sequence of
that environment frame by frame (``reset`` + ``step``), keeping the top-20 of each prediction
and per-stage timings. :func:`evaluate` turns the runs into per-environment metrics and their
mean ± std per evaluation set (DESIGN §6).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from topocli.backend import TOP_K, Localizer, check_modalities
from topocli.data.model import Dataset, Sequence
from topocli.eval import metrics as M
from topocli.graph.model import TopoGraph

RECALL_NS = tuple(range(1, TOP_K + 1))


@dataclass
class SequenceRun:
    """Top-k predictions and timings for every frame of one sequence."""

    env_id: str
    seq_id: str
    split: str
    frame: np.ndarray  # (K,) frame index
    t: np.ndarray  # (K,)
    ranking: np.ndarray  # (K, k) micro ids, best first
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


def run_sequence(
    backend: Localizer, seq: Sequence, on_frame: Callable[[], None] | None = None
) -> SequenceRun:
    backend.warm(seq)
    backend.reset()
    n = len(seq)
    ranking = np.full((n, TOP_K), -1, dtype=np.int64)
    scores = np.full((n, TOP_K), np.nan, dtype=np.float32)
    timings: dict[str, np.ndarray] = {"total": np.zeros(n)}
    for k, frame in enumerate(seq.frames(backend.modalities)):
        t0 = time.perf_counter()
        pred = backend.step(frame)
        timings["total"][k] = time.perf_counter() - t0
        r = np.asarray(pred.ranking[:TOP_K], dtype=np.int64)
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
        frame=np.array([r.index for r in seq.records]),
        t=np.array([r.t for r in seq.records]),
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
    runs, prepare_s = [], {}
    for env_id, env_seqs in by_env.items():
        t0 = time.perf_counter()
        backend.prepare(dataset.environments[env_id].graph)
        prepare_s[env_id] = time.perf_counter() - t0
        runs.extend(run_sequence(backend, s, on_frame) for s in env_seqs)
    return BackendRun(spec=spec or backend.name, sequences=runs, prepare_s=prepare_s)


# Hit rates whose per-frame hits results.json keeps (for confidence intervals and paired tests).
HIT_METRICS = ("mna", "oha", "vpr@1")


def env_metrics(
    graph: TopoGraph, runs: list[SequenceRun], radius_m: float, hits: dict | None = None
) -> dict[str, float] | None:
    """All metrics for the frames (with ground truth) of one environment; None if it has none.

    Where frames carry match sets (place-recognition layouts), ``vpr@N`` is Recall@N over the
    frames with a true match; where some frames are known to have none, every hit rate is also
    given over all frames with known truth (``mna/all``, ``r@N/all``, ``vpr@N/all``)."""
    ranking = np.concatenate([r.ranking for r in runs])
    gt_micro = np.concatenate([r.gt_micro for r in runs])
    gt_macro = np.concatenate([r.gt_macro for r in runs])
    pos = np.concatenate([r.positions for r in runs])
    matches = [m for r in runs for m in (r.matches or [None] * len(r.frame))]
    keep = gt_macro >= 0
    no_match = sum(m == () for m in matches)
    if not keep.any():
        return None
    ranking, gt_micro, gt_macro, pos = ranking[keep], gt_micro[keep], gt_macro[keep], pos[keep]
    matches = [m for m, k in zip(matches, keep, strict=True) if k]
    width = int((ranking[0] >= 0).sum())  # graphs with fewer than 10 micro nodes rank them all
    ranking = ranking[:, :width]
    ranked_macro = graph.macro_of[ranking]
    hops = graph.hop_distances
    if hits is not None:  # per-frame 0/1 of the HIT_METRICS, in frame order
        hits["mna"] = ranked_macro[:, 0] == gt_macro
        hits["oha"] = hops[ranked_macro[:, 0], gt_macro] <= 1
    out = {
        "mna": M.macro_node_accuracy(ranked_macro[:, 0], gt_macro),
        "oha": M.one_hop_accuracy(ranked_macro[:, 0], gt_macro, hops),
        "micro": M.micro_accuracy(ranking[:, 0], gt_micro),
    }
    if all(m.kind == "cell" for m in graph.macro_nodes):
        out["top1"] = M.top1_place_accuracy(ranked_macro[:, 0], gt_macro)
    for n, v in M.hop_recall_at_n(ranked_macro, gt_macro, hops, RECALL_NS).items():
        out[f"r@{n}"] = v
    for n, v in M.place_recall_at_n(ranked_macro, gt_macro, RECALL_NS).items():
        out[f"p@{n}"] = v
    for n, v in M.metric_recall_at_n(
        ranked_macro, pos, graph.positions, radius_m, RECALL_NS
    ).items():
        out[f"recall@{n}@rho"] = v
    with_set = [k for k, m in enumerate(matches) if m]
    if with_set:
        sets = [matches[k] for k in with_set]
        for n, v in M.match_recall_at_n(ranking[with_set], sets, RECALL_NS).items():
            out[f"vpr@{n}"] = v
        if hits is not None:
            hits["vpr@1"] = np.array(
                [int(ranking[k, 0]) in matches[k] for k in with_set], dtype=bool
            )
    if no_match:
        for name in [k for k in out if k.split("@")[0] in ("mna", "oha", "r", "p", "vpr")]:
            scored = len(with_set) if name.startswith("vpr@") else int(keep.sum())
            out[f"{name}/all"] = M.over_all_queries(out[name], scored, no_match)
    out["frames"] = float(keep.sum())
    out["no_match_frames"] = float(no_match)
    return out


def pack_hits(h: np.ndarray) -> str:
    """Per-frame 0/1 hits as a compact string of '0' and '1' (results.json)."""
    return "".join("1" if v else "0" for v in np.asarray(h, dtype=bool))


def unpack_hits(text: str) -> np.ndarray:
    return np.frombuffer(text.encode("ascii"), dtype=np.uint8) == ord("1")


def evaluate(
    dataset: Dataset,
    run: BackendRun,
    sets: list[str],
    radius_m: float | None = None,
    seed: int = 0,
) -> dict:
    """Per-set results: per-environment metrics, their mean ± std and 95 % bootstrap interval
    (:func:`~topocli.eval.metrics.bootstrap_mean_ci`, seeded) for the :data:`HIT_METRICS`,
    per-frame hits of those, recall curves, frame counts."""
    radius = radius_m or dataset.recall_radius_m
    out: dict[str, dict] = {}
    for split in sets:
        per_env: dict[str, dict[str, float]] = {}
        env_hits: dict[str, dict[str, np.ndarray]] = {}
        seq_runs = [r for r in run.sequences if r.split == split]
        for env_id in sorted({r.env_id for r in seq_runs}):
            hits: dict[str, np.ndarray] = {}
            # frames in (sequence id, frame) order whatever the run's order: the per-frame hits
            # of two backends line up for paired tests, and the bootstrap sees one order
            m = env_metrics(
                dataset.environments[env_id].graph,
                sorted((r for r in seq_runs if r.env_id == env_id), key=lambda r: r.seq_id),
                radius,
                hits,
            )
            if m is not None:
                per_env[env_id] = m
                env_hits[env_id] = hits
        counts = ("frames", "no_match_frames")
        names = sorted(
            {k for m in per_env.values() for k in m if k not in counts}, key=_metric_order
        )
        metrics = {}
        for name in names:
            vals = {e: m[name] for e, m in per_env.items() if name in m}
            mean, std = M.mean_std(vals)
            metrics[name] = {"mean": mean, "std": std, "per_env": vals}
            if name in HIT_METRICS:
                per = [env_hits[e][name] for e in sorted(env_hits) if name in env_hits[e]]
                metrics[name]["ci95"] = list(M.bootstrap_mean_ci(per, seed=seed))
        out[split] = {
            "n_envs": len(per_env),
            "n_frames": int(sum(len(r.frame) for r in seq_runs)),
            "n_frames_with_gt": int(sum(m["frames"] for m in per_env.values())),
            "n_frames_no_match": int(sum(m["no_match_frames"] for m in per_env.values())),
            "hits": {
                e: {k: pack_hits(v) for k, v in h.items()} for e, h in sorted(env_hits.items())
            },
            "radius_m": radius,
            "metrics": metrics,
            "hop_recall_curve": [metrics[f"r@{n}"]["mean"] for n in RECALL_NS] if per_env else [],
            "metric_recall_curve": [metrics[f"recall@{n}@rho"]["mean"] for n in RECALL_NS]
            if per_env
            else [],
            "vpr_recall_curve": [metrics[f"vpr@{n}"]["mean"] for n in RECALL_NS]
            if "vpr@1" in metrics
            else [],
        }
    return out


def latency(run: BackendRun) -> dict[str, dict[str, float]]:
    """Median and p95 per stage over every step of the run (seconds)."""
    stages = sorted({s for r in run.sequences for s in r.timings}, key=lambda s: (s == "total", s))
    return {
        s: M.latency_summary(
            np.concatenate([r.timings[s] for r in run.sequences if s in r.timings])
        )
        for s in stages
    }


def _metric_order(name: str) -> tuple:
    """mna, oha, micro, top1, r@N, recall@N@rho, vpr@N; each ``/all`` after its plain form."""
    base, _, over = name.partition("/")
    head = {"mna": 0, "oha": 1, "micro": 2, "top1": 3}
    if base in head:
        return (head[base], 0, over)
    kind, _, rest = base.partition("@")
    return ({"r": 4, "recall": 5, "vpr": 6}.get(kind, 7), int(rest.split("@")[0]), over)
