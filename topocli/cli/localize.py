"""``topocli localize``: per-frame predictions of one backend."""

from __future__ import annotations

from pathlib import Path

import click

from topocli.backend import Localizer, create_backend, effective_config
from topocli.cli.common import (
    DEPTH_MODEL_HELP,
    FUSION_HELP,
    GRIDS_HELP,
    PARAM_HELP,
    SEGMENTER_HELP,
    default_eval_sets,
    parse_params,
    safe_name,
    with_depth_model,
    with_fusion,
    with_segmenter,
)
from topocli.cli.console import info, out, progress_bar
from topocli.data.native import load_dataset
from topocli.errors import InputError
from topocli.eval.compare import results_entry
from topocli.eval.predictions import is_predictions_csv, write_predictions
from topocli.eval.report import render_rich, table_accuracy
from topocli.eval.runner import run_backend
from topocli.storage import check_replaceable


@click.command("localize")
@click.option("--backend", "spec", required=True, help="Backend name, optionally name:variant.")
@click.option(
    "--checkpoint", type=click.Path(path_type=Path), default=None, help="Checkpoint directory."
)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--set", "split", default=None, help="Evaluation set (default: every set but train).")
@click.option(
    "--sequence",
    "seq_path",
    type=click.Path(path_type=Path),
    default=None,
    help="One sequence directory of the dataset instead of a set.",
)
@click.option(
    "--out",
    "out_path",
    type=click.Path(path_type=Path),
    default=None,
    help="Predictions CSV (default: runs/<dataset>/<backend>/predictions.csv).",
)
@click.option(
    "--radius", type=float, default=None, help="Recall@N@ρ radius in metres (default: dataset's)."
)
@click.option("--param", "params", multiple=True, help=PARAM_HELP)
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
    "their matches) into explain/ beside the CSV.",
)
@click.option(
    "--overwrite", is_flag=True, help="Replace an existing --out that is not a predictions CSV."
)
@click.option("--seed", type=int, default=0, show_default=True)
def localize_cmd(
    spec: str,
    checkpoint: Path | None,
    dataset: Path,
    split: str | None,
    seq_path: Path | None,
    out_path: Path | None,
    radius: float | None,
    params: tuple[str, ...],
    depth_model: Path | None,
    segmenter: Path | None,
    fusion: str | None,
    grids: int,
    explain: int,
    overwrite: bool,
    seed: int,
) -> None:
    """Localize every frame; write predictions and print metrics where ground truth exists."""
    spec = with_fusion(spec, fusion)
    if split and seq_path:
        raise InputError("give either --set or --sequence, not both")
    ds = load_dataset(dataset)
    if seq_path is not None:
        target = (seq_path.parent if seq_path.name == "frames.csv" else seq_path).resolve()
        seqs = [s for s in ds.sequences() if s.root and s.root.resolve() == target]
        if not seqs:
            raise InputError(f"{seq_path}: not a sequence of dataset {ds.root}")
        sets = [seqs[0].split]
    else:
        sets = [split] if split else default_eval_sets(ds)
        seqs = ds.sequences(sets)
    out_path = out_path or Path("runs") / safe_name(ds.name) / safe_name(spec) / "predictions.csv"
    check_replaceable(out_path, overwrite, reading=(Path(ds.root),), own=is_predictions_csv)
    params_ = with_segmenter(
        with_depth_model(parse_params(params), [spec], depth_model), [spec], segmenter
    )
    backend = create_backend(spec, checkpoint=checkpoint, seed=seed, params=params_)
    if explain and type(backend).explain is Localizer.explain:
        raise InputError(f"--explain: backend {spec!r} draws no explanation pictures")
    total = sum(len(s) for s in seqs)
    info(f"localize: {spec} on {len(seqs)} sequences, {total} frames")
    with progress_bar(f"localize {spec}", total) as advance:
        run = run_backend(backend, ds, seqs, spec=spec, on_frame=advance)
    write_predictions(run.sequences, out_path)
    info(f"wrote {out_path}")
    if grids:
        from topocli.eval.pictures import write_pictures

        links = write_pictures(ds, {spec: run}, out_path.parent, grids, safe_name)[spec]
        info("wrote " + ", ".join(str(out_path.parent / p) for p in links.values()))
    if explain:
        from topocli.eval.pictures import write_explanations

        written = write_explanations(
            ds, run, backend, out_path.parent / "explain", explain, safe_name
        )
        info(f"wrote {len(written)} pictures into {out_path.parent / 'explain'}")
    entry = results_entry(
        spec, ds, run, sets, radius, str(checkpoint) if checkpoint else None, seed
    )
    entry["config"] = effective_config(backend)
    if any(v["n_envs"] for v in entry["sets"].values()):
        results = {"sets": sets, "backends": [entry]}
        for t in render_rich([table_accuracy(results)]):
            out.print(t)
        tot = entry["latency"]["total"]
        out.print(
            f"step latency: median {tot['median'] * 1e3:.2f} ms, p95 {tot['p95'] * 1e3:.2f} ms"
        )
    else:
        out.print("no ground truth in these sequences: predictions only")


COMMANDS = [localize_cmd]
