"""Head-to-head comparison: every backend over the same sets, one results document."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from topocli.api import TOP_K, check_modalities
from topocli.backends import BackendSpec, backend_class, create_backend, effective_config
from topocli.core.errors import TopocliError
from topocli.data.model import Dataset
from topocli.data.native import dataset_fingerprint
from topocli.eval.executors import (
    BackendRecipe,
    FeatureJob,
    LocalExecutor,
    RunJob,
    RunResult,
    TrainJob,
    do_run,
    failure,
    train_backend,
)
from topocli.eval.results import RESULTS_SCHEMA
from topocli.eval.runner import (
    BackendRun,
    SequenceRun,
    SetScorer,
    aggregate,
    evaluate,
    latency,
    latency_of,
)


def results_entry(
    spec: str | BackendSpec,
    dataset: Dataset,
    run: BackendRun,
    sets: list[str],
    radius: float | None,
    checkpoint: str | None = None,
    seed: int = 0,
) -> dict:
    return ok_entry(
        spec,
        checkpoint,
        evaluate(dataset, run, sets, radius, seed),
        latency(run),
        run.prepare_s,
        run.search,
    )


def ok_entry(
    spec: str | BackendSpec,
    checkpoint: str | None,
    sets: dict,
    latency_doc: dict,
    prepare_s: dict[str, float],
    search: dict[str, dict],
) -> dict:
    """A results.json row that ran: its per-set results, latency, map preparation times and,
    for searching backends, how each map was searched."""
    spec = BackendSpec.parse(spec)
    return {
        "spec": str(spec),
        "name": spec.name,
        "variant": spec.variant,
        "checkpoint": checkpoint,
        "status": "ok",
        "error": None,
        "sets": sets,
        "latency": latency_doc,
        "prepare_s": prepare_s,
        **({"search": search} if search else {}),
    }


def failed_entry(spec: str | BackendSpec, error: str) -> dict:
    spec = BackendSpec.parse(spec)
    return {
        "spec": str(spec),
        "name": spec.name,
        "variant": spec.variant,
        "checkpoint": None,
        "status": "error",
        "error": error,
        "sets": {},
        "latency": {},
        "prepare_s": {},
    }


def checkpoint_warnings(backend, dataset: Dataset, sets: list[str], fingerprint) -> list[str]:
    """What a reader of the table must know about a checkpoint's training data: trained on
    this very dataset's evaluated sets (the rows of those sets measure recall, not
    generalisation), or on another dataset (its Tr-T is then not the checkpoint's training
    scenes)."""
    info = getattr(backend, "train_info", {}) or {}
    theirs = info.get("dataset_fingerprint")
    if theirs is None:
        return []
    if theirs != fingerprint:
        if "tr-t" in sets:
            return [
                f"checkpoint trained on another dataset ({info.get('dataset', '?')}, "
                f"fingerprint {theirs}): tr-t is not its training scenes here"
            ]
        return []
    overlap = [s for s in info.get("sets", []) if s in sets]
    if overlap:
        return [
            f"checkpoint trained on this dataset's {', '.join(overlap)}, which this comparison "
            "also evaluates: those rows measure training data"
        ]
    return []


def checkpoint_for(spec: str | BackendSpec, checkpoints: dict[str, str]) -> str | None:
    """The ``--checkpoint`` of a row: given for exactly its spec, else for its backend's name
    with the row's label (``grnn@diverse`` for ``grnn:nogc@diverse``), else for the name."""
    spec = BackendSpec.parse(spec)
    name, label = spec.name, spec.label
    keys = [str(spec)] + ([f"{name}@{label}"] if label else []) + [name]
    return next((checkpoints[k] for k in keys if k in checkpoints), None)


def compare(
    dataset: Dataset,
    specs: list[str | BackendSpec],
    sets: list[str],
    checkpoints: dict[str, str] | None = None,
    radius: float | None = None,
    recall_set: str | None = None,
    seed: int = 0,
    on_start: Callable[[str, int], None] | None = None,
    on_frame: Callable[[], None] | None = None,
    keep_runs: dict[str, BackendRun] | None = None,
    on_train: Callable[[str], None] | None = None,
    on_train_progress: Callable[[str], None] | None = None,
    params: dict[str, dict] | None = None,
    executor=None,
    on_sequences: Callable[[str, list[SequenceRun]], None] | None = None,
    on_prepare: Callable[[str, str], None] | None = None,
    on_prepared: Callable[[str, str], None] | None = None,
    depth: int = TOP_K,
    device: str = "cpu",
) -> dict:
    """Run every backend; a backend that cannot run on this data becomes a row saying why.

    Unknown backend names fail before any work starts (they are typos, not results). A trainable
    backend given no checkpoint is first trained on the dataset's ``train`` set (recorded in its
    entry as ``trained``).

    The work runs as jobs on ``executor`` (topocli.eval.executors; default: this process) and is
    scored a sequence at a time as it arrives (in this process, each sequence is stepped only
    when the previous one has been scored and let go): only the environments' metrics,
    per-frame hits and timings are kept, each sequence's predictions go to ``on_sequences``
    (``compare --out`` writes them to disk), and whole runs are kept only in ``keep_runs`` when
    given.
    """
    ex = executor or LocalExecutor()
    started = time.perf_counter()
    checkpoints = checkpoints or {}
    specs = [BackendSpec.parse(s) for s in specs]  # parsed once, passed on as objects
    for spec in specs:
        backend_class(spec.name)
    fingerprint = dataset_fingerprint(dataset.root)
    all_seqs = dataset.sequences(sets)  # unknown set names fail here
    n_frames = sum(len(s) for s in all_seqs)
    env_ids = list(dict.fromkeys(s.env_id for s in all_seqs))
    rows = [_Row(spec, checkpoint_for(spec, checkpoints)) for spec in specs]
    for row in rows:  # each row's backend, built here (typos and bad settings fail fast)
        try:
            row.backend = create_backend(
                row.spec, checkpoint=row.ckpt, seed=seed, params=params, device=device
            )
            row.leaks = (
                checkpoint_warnings(row.backend, dataset, sets, fingerprint) if row.ckpt else []
            )
            for w in row.leaks:
                logging.getLogger("topocli").warning("compare: %s: %s", row.text, w)
        except Exception as exc:  # noqa: BLE001 - one backend's bug must not lose the other rows
            row.error = failure(exc)
    _train(rows, dataset, ex, seed, params, on_train, on_train_progress)
    if ex.parallel:
        _extract_features(rows, dataset, all_seqs, ex)
    radius_m = radius or dataset.recall_radius_m
    modalities = dataset.modalities(sequences=all_seqs)  # what every row is checked against
    per_frames = {s: sum(len(q) for q in all_seqs if q.split == s) for s in sets}
    entries = []
    for row in rows:
        if row.error is not None:
            entries.append(failed_entry(row.spec, row.error))
            continue
        if on_start:
            on_start(row.text, n_frames)
        results = iter(_run_row(row, dataset, env_ids, sets, modalities, ex, seed, params, depth))
        per_env, timings, prepare_s, search, kept = {}, [], {}, {}, []
        for env_id in env_ids:
            if on_prepare:  # the next result prepares its map (this process) or waits for it
                on_prepare(row.text, env_id)
            res = next(results)
            if on_prepared:
                on_prepared(row.text, env_id)
            if res.error is not None:
                row.error = res.error
                break
            scorer = SetScorer(dataset.environments[env_id].graph, sets, radius_m)
            # a sequence at a time (this process's runs are made as they are asked for):
            # scored, its predictions written, then let go unless --grids keeps it
            for run in res.sequences:
                scorer.add(run)
                timings.append(run.timings)
                if on_sequences:
                    on_sequences(row.text, [run])
                if keep_runs is not None:
                    kept.append(run)
                if on_frame:
                    for _ in range(len(run.frame)):
                        on_frame()
            if res.error is not None:  # found while stepping a streamed environment
                row.error = res.error
                break
            per_env[env_id] = scorer.result()
            prepare_s[env_id] = res.prepare_s
            if res.search is not None:
                search[env_id] = res.search
        if row.error is not None:
            entries.append(failed_entry(row.spec, row.error))
            continue
        if keep_runs is not None:
            keep_runs[row.text] = BackendRun(row.text, kept, prepare_s, search)
        entry = ok_entry(
            row.spec,
            str(row.ckpt) if row.ckpt else None,
            aggregate(per_env, per_frames, sets, radius_m, seed),
            latency_of(timings),
            prepare_s,
            search,
        )
        entry["trained"] = row.trained
        if row.ckpt and row.leaks:
            entry["warnings"] = row.leaks
        entry["config"] = effective_config(row.backend)
        entries.append(entry)
        row.backend = None  # its model's memory goes before the next row's
    return results_document(
        dataset,
        sets,
        entries,
        radius,
        recall_set,
        seed,
        {
            "executor": ex.name,
            "workers": ex.workers,
            "wall_s": round(time.perf_counter() - started, 3),
            **peak_rss_mb(),
        },
        fingerprint,
    )


def results_document(
    dataset: Dataset,
    sets: list[str],
    entries: list[dict],
    radius: float | None,
    recall_set: str | None,
    seed: int,
    run: dict,
    fingerprint: str | None = None,
) -> dict:
    """A results.json document (compare's, and localize's with its one row)."""
    return {
        "schema": RESULTS_SCHEMA,
        "dataset": {
            "name": dataset.name,
            "path": str(Path(dataset.root).resolve()),
            "fingerprint": fingerprint or dataset_fingerprint(dataset.root),
            "recall_radius_m": radius or dataset.recall_radius_m,
        },
        "sets": list(sets),
        # the MAV paper reports R@N on Test-Ph; without one, the last set compared
        "recall_set": recall_set or ("test-ph" if "test-ph" in sets else sets[-1]),
        "seed": seed,
        "backends": entries,
        "run": run,
    }


def peak_rss_mb() -> dict[str, float]:
    """Peak resident memory of this process, and of its largest finished worker process."""
    import resource

    kb = 1024.0  # ru_maxrss is in kilobytes on Linux
    out = {"peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / kb, 1)}
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    if children:
        out["peak_rss_mb_worker"] = round(children / kb, 1)
    return out


@dataclass
class _Row:
    spec: BackendSpec
    ckpt: str | None
    backend: Any = None
    leaks: list[str] = field(default_factory=list)
    trained: dict | None = None
    error: str | None = None
    state: dict | None = None  # trained weights, for workers that build the backend anew
    train_info: dict | None = None

    @property
    def text(self) -> str:
        """The row's spec as results, callbacks and logs name it."""
        return str(self.spec)


def _recipe(row: _Row, seed: int, params, state=None, info=None):
    key = f"{row.spec}|{row.ckpt}|{seed}|{id(state) if state is not None else ''}"
    device = row.backend.device  # the device the row's backend was built on
    return BackendRecipe(key, row.spec, row.ckpt, seed, params, state, info, device)


def _train(rows, dataset, ex, seed, params, on_train, on_train_progress) -> None:
    """Train every row that needs it and has no checkpoint, once per distinct training (a
    variant that learns the same weights loads them); trainings run as jobs in parallel on a
    parallel executor, in this process otherwise."""
    if "train" not in dataset.sets:
        return
    todo = [r for r in rows if r.error is None and r.backend.needs_training and r.ckpt is None]
    # keys taken before any training: a fit may change its backend's config (GRNN shrinks a
    # PCA larger than the training images allow), and with it the key
    keys = {id(r): r.backend.training_key() for r in todo}
    first: dict[tuple, _Row] = {}
    for r in todo:
        first.setdefault(keys[id(r)], r)
    leaders = list(first.values())
    if ex.parallel:
        for r in leaders:
            if on_train:
                on_train(r.text)
        jobs = [TrainJob(str(dataset.root), _recipe(r, seed, params)) for r in leaders]
        for r, out in zip(leaders, ex.map(jobs), strict=True):
            if isinstance(out, str):
                r.error = out
                continue
            r.state, r.train_info, r.trained = out
            r.backend.load_state_dict(r.state)
            r.backend.train_info = dict(r.train_info)
    else:
        for r in leaders:
            if on_train:
                on_train(r.text)
            try:
                r.state, r.train_info, r.trained = train_backend(
                    r.backend, dataset, on_train_progress
                )
            except Exception as exc:  # noqa: BLE001 - one backend's bug must not lose the others
                r.error = failure(exc)
    for r in todo:
        lead = first[keys[id(r)]]
        if lead is r:
            continue
        if lead.error is not None:
            r.error = lead.error
            continue
        r.backend.load_state_dict(lead.state)
        r.backend.train_info = dict(lead.train_info)
        r.state, r.train_info = lead.state, lead.train_info
        r.trained = {**lead.trained, "shared_with": lead.text}


def _extract_features(rows, dataset, seqs, ex) -> None:
    """Backbone features of every map view and frame, one job per environment's map and per
    sequence, for each distinct backbone setting of the rows (what each run job then reads from
    the shared cache)."""
    specs: dict[str, tuple] = {}
    envs = list(dict.fromkeys(s.env_id for s in seqs))
    first = dataset.environments[envs[0]].graph.view_path(0) if envs else None
    for r in rows:
        if r.error is not None:
            continue
        for p in r.backend.feature_providers(first):  # what the backend says it reads
            specs.setdefault(
                repr(p.extractor.spec),
                (p.extractor.spec, p.extractor.batch_size, str(p.extractor.device)),
            )
    groups = []
    for env_id in envs:
        g = dataset.environments[env_id].graph
        groups.append(tuple(str(g.view_path(i)) for i in range(g.n_micro)))
    groups += [tuple(str(rec.rgb) for rec in s.records) for s in seqs]
    jobs = [
        FeatureJob(str(dataset.root), spec, bs, paths, dev)
        for spec, bs, dev in specs.values()
        for paths in groups
        if paths
    ]
    for _ in ex.map(jobs):
        pass


def _run_row(row, dataset, env_ids, sets, modalities, ex, seed, params, depth=TOP_K):
    """Each environment's :class:`~topocli.eval.executors.RunResult`, in ``env_ids`` order."""
    check = _check(row, modalities, dataset.root)
    if check is not None:
        return [check] * len(env_ids)
    if not ex.parallel:  # this process: the row's own backend, every environment in turn
        return (
            do_run(
                RunJob(str(dataset.root), None, e, tuple(sets), depth),
                backend=row.backend,
                data=dataset,
                stream=True,
            )
            for e in env_ids
        )
    recipe = _recipe(row, seed, params, row.state, row.train_info)
    return ex.map(RunJob(str(dataset.root), recipe, e, tuple(sets), depth) for e in env_ids)


def _check(row, modalities, root):
    """A RunResult with the error when the row's backend needs a modality the compared sets
    (``modalities``) lack."""
    try:
        check_modalities(row.backend, modalities, f"dataset {root}")
    except TopocliError as exc:
        return RunResult(error=exc.message)
    return None
