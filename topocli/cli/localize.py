"""``topocli localize``: per-frame predictions of one backend."""

from __future__ import annotations

import time
from pathlib import Path

import click

from topocli.api import Localizer, check_modalities
from topocli.backends import create_backend, effective_config, validate_params, validate_spec
from topocli.cli.common import (
    CONFIG_FILE_HELP,
    DEPTH_MODEL_HELP,
    FUSION_HELP,
    GRIDS_HELP,
    OVERWRITE_HELP,
    PARAM_HELP,
    RECALL_RADIUS_HELP,
    SEGMENTER_HELP,
    SET_HELP,
    device_option,
    gather_params,
    join_lists,
    precision_option,
    resolve_device_option,
    resolve_sets,
    safe_name,
    with_depth_model,
    with_fusion,
    with_precision,
    with_segmenter,
)
from topocli.cli.console import (
    deprecated,
    info,
    keep_log,
    out,
    progress_bar,
    summarise_written,
    written_files,
)
from topocli.core.errors import InputError
from topocli.core.provenance import run_record
from topocli.core.storage import atomic_directory, check_replaceable, write_json_atomic
from topocli.data.native import load_dataset
from topocli.eval.compare import results_document, results_entry
from topocli.eval.predictions import write_predictions
from topocli.eval.render import render_rich
from topocli.eval.runner import run_backend
from topocli.eval.tables import table_accuracy


@click.command("localize")
@click.option("--backend", "spec", required=True, help="Backend name, optionally name:variant.")
@click.option(
    "--checkpoint", type=click.Path(path_type=Path), default=None, help="Checkpoint directory."
)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--set", "split", multiple=True, help=SET_HELP)
@click.option(
    "--sequence",
    "seq_path",
    type=click.Path(path_type=Path),
    default=None,
    help="One sequence directory of the dataset instead of a set.",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path),
    default=None,
    help="Output folder: predictions.csv, results.json, pictures (default: "
    "runs/<dataset>/<backend>).",
)
@click.option("--recall-radius", type=float, default=None, help=RECALL_RADIUS_HELP)
@click.option("--param", "params", multiple=True, help=PARAM_HELP)
@click.option("--config", type=click.Path(path_type=Path), default=None, help=CONFIG_FILE_HELP)
@click.option("--depth-model", type=click.Path(path_type=Path), default=None, help=DEPTH_MODEL_HELP)
@click.option("--segmenter", type=click.Path(path_type=Path), default=None, help=SEGMENTER_HELP)
@click.option("--fusion", type=click.Choice(["rrf"]), default=None, help=FUSION_HELP)
@click.option("--grids", type=click.IntRange(min=0), default=0, help=GRIDS_HELP)
@click.option(
    "--explain",
    type=click.IntRange(min=0),
    default=0,
    help="Also write, for N frames with ground truth, a picture of why the backend matched the "
    "frame to its top-1 map view (backends that draw one, e.g. csmg: scene-graph nodes and "
    "their matches) into explain/ in the output folder.",
)
@click.option("--overwrite", is_flag=True, help=OVERWRITE_HELP)
@click.option("--seed", type=int, default=0, show_default=True)
@device_option
@precision_option
def localize_cmd(
    spec: str,
    checkpoint: Path | None,
    dataset: Path,
    split: tuple[str, ...],
    seq_path: Path | None,
    out_dir: Path | None,
    recall_radius: float | None,
    params: tuple[str, ...],
    config: Path | None,
    depth_model: Path | None,
    segmenter: Path | None,
    fusion: str | None,
    grids: int,
    explain: int,
    overwrite: bool,
    seed: int,
    device: str,
    precision: str,
) -> None:
    """Localize every frame; write predictions and print metrics where ground truth exists."""
    device = resolve_device_option(device)
    started = time.time()
    spec = with_fusion(spec, fusion)
    validate_spec(spec)
    if recall_radius is not None and recall_radius <= 0:
        raise InputError("--recall-radius must be positive")
    sets_given = join_lists(split)
    if sets_given and seq_path:
        raise InputError("give either --set or --sequence, not both")
    ds = load_dataset(dataset)
    if seq_path is not None:
        target = (seq_path.parent if seq_path.name == "frames.csv" else seq_path).resolve()
        seqs = [s for s in ds.sequences() if s.root and s.root.resolve() == target]
        if not seqs:
            raise InputError(f"{seq_path}: not a sequence of dataset {ds.root}")
        sets = [seqs[0].split]
    else:
        sets = resolve_sets(ds, sets_given)
        seqs = ds.sequences(sets)
    if out_dir is not None and out_dir.suffix.lower() == ".csv":
        folder = out_dir.with_suffix("")
        deprecated(
            f"--out {out_dir}: --out names the output folder now; writing {folder}/predictions.csv"
        )
        out_dir = folder
    out_dir = out_dir or Path("runs") / safe_name(ds.name) / safe_name(spec)
    reading = (Path(ds.root),)
    check_replaceable(out_dir, overwrite, reading, command="localize", protect_data=True)
    params_, from_file = gather_params(params, config)
    params_ = with_segmenter(with_depth_model(params_, [spec], depth_model), [spec], segmenter)
    params_ = with_precision(params_, [spec], precision)
    params_ = validate_params(params_, [spec], optional=from_file)
    backend = create_backend(spec, checkpoint=checkpoint, seed=seed, params=params_, device=device)
    if explain and type(backend).explain is Localizer.explain:
        raise InputError(f"--explain: backend {spec!r} draws no explanation pictures")
    check_modalities(backend, ds.modalities(sequences=seqs), f"dataset {ds.root}")
    total = sum(len(s) for s in seqs)
    info(f"localize: {spec} on {len(seqs)} sequences, {total} frames")
    with (
        atomic_directory(out_dir, overwrite, reading, "localize", protect_data=True) as tmp,
        progress_bar(f"localize {spec}", total) as advance,
    ):
        run = run_backend(backend, ds, seqs, spec=spec, on_frame=advance)
        write_predictions(run.sequences, tmp / "predictions.csv")
        if grids:
            from topocli.eval.pictures import write_pictures

            write_pictures(ds, {spec: run}, tmp, grids, safe_name)
        if explain:
            from topocli.eval.pictures import write_explanations

            write_explanations(ds, run, backend, tmp / "explain", explain, safe_name)
        entry = results_entry(
            spec, ds, run, sets, recall_radius, str(checkpoint) if checkpoint else None, seed
        )
        entry["config"] = effective_config(backend)
        results = results_document(
            ds, sets, [entry], recall_radius, None, seed, run_record(started)
        )
        results["params"] = params_
        if config is not None:
            results["config_file"] = str(config)
        write_json_atomic(tmp / "results.json", results)
        keep_log(tmp)
        written = written_files(tmp)
    if any(v["n_envs"] for v in entry["sets"].values()):
        for t in render_rich([table_accuracy(results)]):
            out.print(t)
        tot = entry["latency"]["total"]
        out.print(
            f"step latency: median {tot['median'] * 1e3:.2f} ms, p95 {tot['p95'] * 1e3:.2f} ms"
        )
    else:
        out.print("no ground truth in these sequences: predictions only")
    summarise_written(out_dir, written)


COMMANDS = [localize_cmd]
