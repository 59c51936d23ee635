"""``topocli train``: fit a trainable backend and save a checkpoint."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import click

from topocli.backends import create_backend, validate_params, validate_spec
from topocli.cli.common import (
    CONFIG_FILE_HELP,
    DEPTH_MODEL_HELP,
    OVERWRITE_HELP,
    PARAM_HELP,
    device_option,
    gather_params,
    join_lists,
    parse_overrides,
    precision_option,
    resolve_device_option,
    resolve_sets,
    with_depth_model,
    with_precision,
)
from topocli.cli.console import deprecated, info, out, stage, summarise_written, written_files
from topocli.core.provenance import git_commit, run_record
from topocli.core.storage import check_replaceable
from topocli.data.native import load_dataset


@click.command("train")
@click.option("--backend", "spec", required=True, help="Backend name, optionally name:variant.")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option(
    "--out", "out_dir", type=click.Path(path_type=Path), required=True, help="Checkpoint folder."
)
@click.option(
    "--train-set",
    "train_sets",
    multiple=True,
    help="Set(s) to train on, comma-separated or repeated (default: train).",
)
@click.option("--param", "params", multiple=True, help=PARAM_HELP)
@click.option("--config", type=click.Path(path_type=Path), default=None, help=CONFIG_FILE_HELP)
@click.option(
    "--set", "legacy_overrides", multiple=True, hidden=True, help="Deprecated: --param NAME.KEY=V."
)
@click.option("--depth-model", type=click.Path(path_type=Path), default=None, help=DEPTH_MODEL_HELP)
@click.option("--overwrite", is_flag=True, help=OVERWRITE_HELP + " Never a dataset.")
@click.option("--seed", type=int, default=0, show_default=True)
@device_option
@precision_option
def train_cmd(
    spec: str,
    dataset: Path,
    out_dir: Path,
    train_sets: tuple[str, ...],
    params: tuple[str, ...],
    config: Path | None,
    legacy_overrides: tuple[str, ...],
    depth_model: Path | None,
    overwrite: bool,
    seed: int,
    device: str,
    precision: str,
) -> None:
    """Train a backend on DATASET and write config.json + weights.safetensors to --out."""
    name = validate_spec(spec).name
    device = resolve_device_option(device)
    params_, from_file = gather_params(params, config)
    if legacy_overrides:
        deprecated(
            "train --set KEY=VALUE is now --param "
            f"{name}.KEY=VALUE (--set names evaluation sets); the old form goes in the next "
            "release"
        )
        params_.setdefault(name, {}).update(parse_overrides(legacy_overrides, "--set"))
    params_ = with_precision(with_depth_model(params_, [spec], depth_model), [spec], precision)
    params_ = validate_params(params_, [spec], optional=from_file)
    ds = load_dataset(dataset)
    # before hours of training, not after: --out may be replaced only if it is a checkpoint
    check_replaceable(out_dir, overwrite, (Path(ds.root),), command="train", protect_data=True)
    sets = resolve_sets(ds, join_lists(train_sets) or ["train"], "--train-set")
    ds.sequences(sets)
    backend = create_backend(spec, seed=seed, params=params_, device=device)
    commit = git_commit()  # the checkout that trains it (a model card records it)
    if not backend.trainable:
        backend.fit(ds, sets)  # raises the training-free message
    # Resumable training state beside the checkpoint: an interrupted run continues from it.
    backend.work_dir = out_dir.parent / f".{out_dir.name}.training"
    stage(f"train: {spec} on {', '.join(sets)}")
    report = backend.fit(ds, sets, progress=lambda msg: info(str(msg)))
    from topocli.data.native import dataset_fingerprint

    backend.train_info = {
        **backend.train_info,
        "dataset": ds.name,
        "dataset_fingerprint": dataset_fingerprint(ds.root),
        "sets": sets,
        "epochs": report.epochs,
        # every epoch's record (loss, rate, seconds, validation): the learning curve
        "history": backend.train_info.get("history", report.history),
        "seconds": report.seconds,  # this run's wall time (a resumed run: since the resume)
        "params": params_,
        **({"config_file": str(config)} if config is not None else {}),
        "argv": run_record(time.time())["argv"],
        "commit": commit,
    }
    backend.save(out_dir, metrics=report.metrics)
    shutil.rmtree(backend.work_dir, ignore_errors=True)
    out.print(
        f"wrote checkpoint {out_dir} ({report.epochs} epochs, {report.seconds:.1f} s in this run)"
    )
    summarise_written(out_dir, written_files(out_dir))


COMMANDS = [train_cmd]
