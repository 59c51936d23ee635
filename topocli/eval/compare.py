"""Head-to-head comparison: every backend over the same sets, one results document."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

from topocli.backend import (
    backend_class,
    create_backend,
    effective_config,
    parse_spec,
    split_label,
)
from topocli.data.model import Dataset
from topocli.data.native import dataset_fingerprint
from topocli.errors import TopocliError
from topocli.eval.report import RESULTS_SCHEMA
from topocli.eval.runner import BackendRun, evaluate, latency, run_backend


def results_entry(
    spec: str,
    dataset: Dataset,
    run: BackendRun,
    sets: list[str],
    radius: float | None,
    checkpoint: str | None = None,
    seed: int = 0,
) -> dict:
    name, variant = parse_spec(spec)
    return {
        "spec": spec,
        "name": name,
        "variant": variant,
        "checkpoint": checkpoint,
        "status": "ok",
        "error": None,
        "sets": evaluate(dataset, run, sets, radius, seed),
        "latency": latency(run),
        "prepare_s": run.prepare_s,
    }


def failed_entry(spec: str, error: str) -> dict:
    name, variant = parse_spec(spec)
    return {
        "spec": spec,
        "name": name,
        "variant": variant,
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


def checkpoint_for(spec: str, checkpoints: dict[str, str]) -> str | None:
    """The ``--checkpoint`` of a row: given for exactly its spec, else for its backend's name
    with the row's label (``grnn@diverse`` for ``grnn:nogc@diverse``), else for the name."""
    name = parse_spec(spec)[0]
    label = split_label(spec)[1]
    keys = [spec.strip()] + ([f"{name}@{label}"] if label else []) + [name]
    return next((checkpoints[k] for k in keys if k in checkpoints), None)


def compare(
    dataset: Dataset,
    specs: list[str],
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
) -> dict:
    """Run every backend; a backend that cannot run on this data becomes a row saying why.

    Unknown backend names fail before any work starts (they are typos, not results). A trainable
    backend given no checkpoint is first trained on the dataset's ``train`` set (recorded in its
    entry as ``trained``).
    """
    checkpoints = checkpoints or {}
    for spec in specs:
        backend_class(parse_spec(spec)[0])
    fingerprint = dataset_fingerprint(dataset.root)
    dataset.sequences(sets)  # unknown set names fail here
    n_frames = sum(len(s) for s in dataset.sequences(sets))
    entries = []
    trained_by_key: dict[tuple, tuple[str, dict, dict, dict]] = {}
    for spec in specs:
        if on_start:
            on_start(spec, n_frames)
        ckpt = checkpoint_for(spec, checkpoints)
        try:
            backend = create_backend(spec, checkpoint=ckpt, seed=seed, params=params)
            leaks = checkpoint_warnings(backend, dataset, sets, fingerprint) if ckpt else []
            for w in leaks:
                logging.getLogger("topocli").warning("compare: %s: %s", spec, w)
            trained = None
            if backend.needs_training and ckpt is None and "train" in dataset.sets:
                # No checkpoint given: train briefly on this dataset's training set first.
                key = backend.training_key()
                if key in trained_by_key:  # a variant that learns the same weights: reuse them
                    first, state, info, trained = trained_by_key[key]
                    backend.load_state_dict(state)
                    backend.train_info = dict(info)
                    trained = {**trained, "shared_with": first}
                else:
                    if on_train:
                        on_train(spec)
                    report = backend.fit(dataset, ["train"], progress=on_train_progress)
                    trained = {
                        "sets": ["train"],
                        "epochs": report.epochs,
                        "seconds": report.seconds,
                    }
                    trained_by_key[key] = (spec, backend.state_dict(), backend.train_info, trained)
            run = run_backend(
                backend, dataset, dataset.sequences(sets), spec=spec, on_frame=on_frame
            )
        except TopocliError as exc:
            entries.append(failed_entry(spec, exc.message))
            continue
        except Exception as exc:  # noqa: BLE001 - one backend's bug must not lose the other rows
            entries.append(failed_entry(spec, f"internal error: {type(exc).__name__}: {exc}"))
            continue
        if keep_runs is not None:
            keep_runs[spec] = run
        entry = results_entry(spec, dataset, run, sets, radius, str(ckpt) if ckpt else None, seed)
        entry["trained"] = trained
        if ckpt and leaks:
            entry["warnings"] = leaks
        entry["config"] = effective_config(backend)
        entries.append(entry)
    return {
        "schema": RESULTS_SCHEMA,
        "dataset": {
            "name": dataset.name,
            "path": str(Path(dataset.root).resolve()),
            "fingerprint": fingerprint,
            "recall_radius_m": radius or dataset.recall_radius_m,
        },
        "sets": list(sets),
        # the MAV paper reports R@N on Test-Ph; without one, the last set compared
        "recall_set": recall_set or ("test-ph" if "test-ph" in sets else sets[-1]),
        "seed": seed,
        "backends": entries,
    }
