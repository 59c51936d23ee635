"""``topocli train``: fit a trainable backend and save a checkpoint."""

from __future__ import annotations

import shutil
from pathlib import Path

import click

from topocli.backend import create_backend, split_wrappers
from topocli.cli.common import DEPTH_MODEL_HELP, parse_overrides, split_list, with_depth_model
from topocli.cli.console import info, out
from topocli.data.native import load_dataset
from topocli.storage import check_replaceable, json_has_schema


@click.command("train")
@click.option("--backend", "spec", required=True, help="Backend name, optionally name:variant.")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option(
    "--out", "out_dir", type=click.Path(path_type=Path), required=True, help="Checkpoint directory."
)
@click.option("--sets", default="train", show_default=True, help="Comma-separated training sets.")
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a config field (JSON value, e.g. --set epochs=12 --set lr=1e-3); repeatable.",
)
@click.option("--depth-model", type=click.Path(path_type=Path), default=None, help=DEPTH_MODEL_HELP)
@click.option(
    "--overwrite",
    is_flag=True,
    help="Replace an existing --out that is not a checkpoint (never a dataset).",
)
@click.option("--seed", type=int, default=0, show_default=True)
def train_cmd(
    spec: str,
    dataset: Path,
    out_dir: Path,
    sets: str,
    overrides: tuple[str, ...],
    depth_model: Path | None,
    overwrite: bool,
    seed: int,
) -> None:
    """Train a backend on DATASET and write config.json + weights.safetensors to --out."""
    ds = load_dataset(dataset)
    # before hours of training, not after: --out may be replaced only if it is a checkpoint
    check_replaceable(
        out_dir, overwrite, reading=(Path(ds.root),), own=is_checkpoint, protect_data=True
    )
    train_sets = split_list(sets) or ["train"]
    ds.sequences(train_sets)
    base, _ = split_wrappers(spec)
    params = with_depth_model({base: parse_overrides(overrides)}, [spec], depth_model)
    backend = create_backend(spec, seed=seed, params=params)
    if not backend.trainable:
        backend.fit(ds, train_sets)  # raises the training-free message
    # Resumable training state beside the checkpoint: an interrupted run continues from it.
    backend.work_dir = out_dir.parent / f".{out_dir.name}.training"
    report = backend.fit(ds, train_sets, progress=lambda msg: info(str(msg)))
    from topocli.data.native import dataset_fingerprint

    backend.train_info = {
        **backend.train_info,
        "dataset": ds.name,
        "dataset_fingerprint": dataset_fingerprint(ds.root),
        "sets": train_sets,
        "epochs": report.epochs,
        "seconds": report.seconds,  # this run's wall time (a resumed run: since the resume)
    }
    backend.save(out_dir, metrics=report.metrics)
    shutil.rmtree(backend.work_dir, ignore_errors=True)
    out.print(
        f"wrote checkpoint {out_dir} ({report.epochs} epochs, {report.seconds:.1f} s in this run)"
    )


def is_checkpoint(path: Path) -> bool:
    """A topocli checkpoint directory (config.json with the checkpoint schema)."""
    return json_has_schema(path / "config.json", "topocli.checkpoint/1")


COMMANDS = [train_cmd]
