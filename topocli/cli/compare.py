"""``topocli compare`` (head-to-head tables, results.json, plots) and ``topocli report``."""

from __future__ import annotations

import json
import time
from contextlib import closing
from pathlib import Path

import click

from topocli.api import MAX_DEPTH, TOP_K
from topocli.backends import installed_backends, validate_params, validate_spec
from topocli.cli.common import (
    CONFIG_FILE_HELP,
    DEPTH_MODEL_HELP,
    FUSION_HELP,
    GRIDS_HELP,
    OVERWRITE_HELP,
    PARAM_HELP,
    RECALL_AT_HELP,
    RECALL_RADIUS_HELP,
    SEGMENTER_HELP,
    SET_HELP,
    device_option,
    did_you_mean,
    gather_params,
    join_lists,
    parse_checkpoints,
    precision_option,
    resolve_device_option,
    resolve_sets,
    safe_name,
    split_list,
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
    stage,
    summarise_written,
    written_files,
)
from topocli.core.errors import InputError, TopocliError
from topocli.core.provenance import run_record
from topocli.core.storage import (
    add_to_manifest,
    atomic_directory,
    check_replaceable,
    read_manifest,
    write_json_atomic,
    write_text_atomic,
)
from topocli.data.native import load_dataset
from topocli.eval.compare import compare
from topocli.eval.executors import EXECUTORS, make_executor
from topocli.eval.plots import plot_recall
from topocli.eval.predictions import append_predictions
from topocli.eval.render import FORMATS, render
from topocli.eval.results import load_results, merge_results, select_backends
from topocli.eval.tables import parse_switches


def print_tables(results: dict, fmt: str, switches=None, paired=None, recall_at=None) -> None:
    rendered = render(results, fmt, switches, paired, recall_at)
    if fmt == "rich":
        for t in rendered:
            out.print(t)
    else:
        click.echo(rendered, nl=False)


@click.command("compare")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option(
    "--backends",
    default=None,
    help="Comma-separated name[:variant] list (default: every installed backend).",
)
@click.option("--set", "sets", multiple=True, help=SET_HELP)
@click.option("--checkpoint", "checkpoints", multiple=True, help="BACKEND=DIR, repeatable.")
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path),
    default=None,
    help="Output folder (default: runs/<dataset>-compare); replaced atomically.",
)
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="rich", show_default=True)
@click.option("--plot", is_flag=True, help="Also write recall.png (R@N curves) into --out.")
@click.option("--recall-radius", type=float, default=None, help=RECALL_RADIUS_HELP)
@click.option(
    "--recall-set",
    default=None,
    help="Set of the R@N table and plot (default: test-ph when compared, as the MAV paper, else the last set).",
)
@click.option("--recall-at", default=None, metavar="N,N,…", help=RECALL_AT_HELP)
@click.option("--param", "params", multiple=True, help=PARAM_HELP)
@click.option("--config", type=click.Path(path_type=Path), default=None, help=CONFIG_FILE_HELP)
@click.option("--depth-model", type=click.Path(path_type=Path), default=None, help=DEPTH_MODEL_HELP)
@click.option("--segmenter", type=click.Path(path_type=Path), default=None, help=SEGMENTER_HELP)
@click.option("--fusion", type=click.Choice(["rrf"]), default=None, help=FUSION_HELP)
@click.option("--grids", type=click.IntRange(min=0), default=0, help=GRIDS_HELP)
@click.option(
    "--html",
    is_flag=True,
    help="Also write report.html into --out: one self-contained page with the tables, curves, "
    "prediction grids and timelines, each row's config and model card, and the command line "
    "(readable offline).",
)
@click.option("--overwrite", is_flag=True, help=OVERWRITE_HELP + " Never a dataset.")
@click.option(
    "--executor",
    type=click.Choice(EXECUTORS),
    default="local",
    show_default=True,
    help="Where the jobs run: this process, --jobs worker processes, or a Ray cluster "
    "(pip install 'topocli[ray]'); the metrics are the same (docs/scale.md).",
)
@click.option(
    "--jobs",
    type=click.IntRange(min=1),
    default=None,
    help="Workers of --executor process (default: one per core) or of a local Ray instance.",
)
@click.option(
    "--address",
    default=None,
    help="A running Ray cluster to join (ray start --head prints it), e.g. 10.0.0.5:6379.",
)
@click.option("--seed", type=int, default=0, show_default=True)
@device_option
@precision_option
def compare_cmd(
    dataset: Path,
    backends: str | None,
    sets: tuple[str, ...],
    checkpoints: tuple[str, ...],
    out_dir: Path | None,
    fmt: str,
    plot: bool,
    recall_radius: float | None,
    recall_set: str | None,
    recall_at: str | None,
    params: tuple[str, ...],
    config: Path | None,
    depth_model: Path | None,
    segmenter: Path | None,
    fusion: str | None,
    grids: int,
    html: bool,
    overwrite: bool,
    executor: str,
    jobs: int | None,
    address: str | None,
    seed: int,
    device: str,
    precision: str,
) -> None:
    """Compare backends on DATASET: Table I-style accuracy table and recall/latency table."""
    device = resolve_device_option(device)
    started = time.time()
    if recall_radius is not None and recall_radius <= 0:
        raise InputError("--recall-radius must be positive")
    specs = split_list(backends) or list(installed_backends())
    if fusion:  # each row and its fused row beside it, so the table shows the fusion's effect
        specs = list(dict.fromkeys(x for spec in specs for x in (spec, with_fusion(spec, fusion))))
    twice = sorted({s for s in specs if specs.count(s) > 1})
    if twice:
        raise InputError(
            f"--backends: {', '.join(twice)} given twice; label the second row to compare a "
            f"backend twice, e.g. {twice[0]}@b with --checkpoint {twice[0]}@b=DIR"
        )
    for spec in specs:
        validate_spec(spec)
    at = parse_recall_at(recall_at, MAX_DEPTH, "--recall-at")
    depth = max(TOP_K, max(at)) if at else TOP_K
    ds = load_dataset(dataset)
    chosen = resolve_sets(ds, join_lists(sets))
    if recall_set:
        recall_set = resolve_sets(ds, [recall_set], "--recall-set")[0]
        if recall_set not in chosen:
            raise InputError(
                f"--recall-set {recall_set!r} is not among the compared sets ({', '.join(chosen)})"
            )
    params_, from_file = gather_params(params, config)
    params_ = with_segmenter(with_depth_model(params_, specs, depth_model), specs, segmenter)
    params_ = with_precision(params_, specs, precision)
    params_ = validate_params(params_, specs, optional=from_file)
    ckpts = parse_checkpoints(checkpoints)
    for key in ckpts:
        if key not in specs:
            raise InputError(
                f"--checkpoint {key}=…: {key!r} is not a row of this run{did_you_mean(key, specs)}"
            )
    out_dir = out_dir or Path("runs") / f"{safe_name(ds.name)}-compare"
    reading = (Path(ds.root),)
    check_replaceable(out_dir, overwrite, reading, command="compare", protect_data=True)
    runs: dict | None = {} if grids else None  # whole runs are kept only for the pictures
    n_envs = len({s.env_id for s in ds.sequences(chosen)})
    total = len(specs) * (sum(len(s) for s in ds.sequences(chosen)) + n_envs)
    ex = make_executor(executor, jobs, address)
    with (
        closing(ex),
        atomic_directory(out_dir, overwrite, reading, "compare", protect_data=True) as tmp,
        progress_bar("compare", total) as advance,
    ):
        results = compare(
            ds,
            specs,
            chosen,
            ckpts,
            recall_radius,
            recall_set,
            seed,
            on_start=lambda spec, n: stage(
                f"compare: running {spec} on {', '.join(chosen)} ({n} frames)"
            ),
            on_frame=advance,
            on_prepare=lambda spec, env_id: advance.describe(
                f"{spec}: preparing {env_id}", line=True
            ),
            on_prepared=lambda spec, env_id: (advance(), advance.describe(f"{spec}: {env_id}")),
            keep_runs=runs,
            executor=ex,
            on_sequences=lambda spec, seq_runs: append_predictions(
                seq_runs, tmp / "predictions" / f"{safe_name(spec)}.csv"
            ),
            params=params_,
            device=device,
            on_train=lambda spec: _training(spec, advance),
            on_train_progress=lambda msg: (info(str(msg)), advance.describe(str(msg))),
            depth=depth,
        )
        results["run"].update(run_record(started))
        results["params"] = params_
        if config is not None:
            results["config_file"] = str(config)
        if at:
            results["recall_at"] = list(at)
        if grids:
            from topocli.eval.pictures import write_pictures

            results["pictures"] = write_pictures(ds, runs, tmp, grids, safe_name)
        for entry in results["backends"]:  # a row that failed part-way keeps no predictions
            if entry["status"] != "ok":
                (tmp / "predictions" / f"{safe_name(entry['spec'])}.csv").unlink(missing_ok=True)
        write_json_atomic(tmp / "results.json", results)
        write_text_atomic(tmp / "tables.md", render_md_tables(results))
        if plot:
            plot_recall(results, tmp / "recall.png")
        if html:
            _write_report(results, tmp, ckpts)
        keep_log(tmp)
        written = written_files(tmp)
    print_tables(results, fmt, recall_at=at)
    summarise_written(out_dir, written)
    failed = [e["spec"] for e in results["backends"] if e["status"] != "ok"]
    if failed:
        raise RowsFailed(
            f"{len(failed)} of {len(specs)} rows failed: {', '.join(failed)} "
            f"(their errors are in the table and in {out_dir}/results.json)"
        )


def _write_report(results: dict, folder: Path, ckpts: dict[str, str]) -> None:
    from topocli.api.collection import is_model_ref, model_dir
    from topocli.core.storage import read_json
    from topocli.eval.compare import checkpoint_for
    from topocli.eval.report_html import render_report

    cards = {}
    for b in results["backends"]:
        ref = checkpoint_for(b["spec"], ckpts)
        if is_model_ref(ref):
            cards[b["spec"]] = read_json(model_dir(ref) / "card.json", InputError, "model card")
    write_text_atomic(folder / "report.html", render_report(results, folder, cards))


def _training(spec: str, advance) -> None:
    """A training counts as one step of the bar, named while it runs."""
    stage(f"compare: training {spec} on the train set (no --checkpoint given)")
    advance.grow(1)
    advance(1)
    advance.describe(f"{spec}: training")


class RowsFailed(TopocliError):
    """Some rows of a finished comparison failed (exit 1; the outputs are complete)."""


def parse_recall_at(value: str | None, depth: int, option: str) -> tuple[int, ...] | None:
    """``--recall-at 1,5,10`` → (1, 5, 10); N must lie in 1..``depth``."""
    if not value:
        return None
    try:
        at = tuple(int(n) for n in split_list(value) or ())
    except ValueError:
        raise InputError(f"{option} {value!r}: expected comma-separated N") from None
    if not at or min(at) < 1 or max(at) > depth:
        raise InputError(f"{option} {value!r}: N must lie in 1..{depth}")
    return at


def render_md_tables(results: dict) -> str:
    d = results["dataset"]
    head = f"Dataset `{d['name']}` (fingerprint {d['fingerprint']}), sets {', '.join(results['sets'])}, seed {results['seed']}.\n\n"
    pictures = results.get("pictures") or {}
    links = "".join(
        f"- `{spec}`: " + ", ".join(f"[{kind}]({path})" for kind, path in sorted(p.items())) + "\n"
        for spec, p in pictures.items()
    )
    return head + render(results, "md") + (f"\n## Pictures\n\n{links}" if links else "")


@click.command("report")
@click.argument("results_files", nargs=-1, type=click.Path(path_type=Path))
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="rich", show_default=True)
@click.option(
    "--plot",
    "plot_path",
    is_flag=False,
    flag_value="",
    default=None,
    help="Also write recall.png (R@N curves) into the folder of the (first) results.json.",
)
@click.option("--recall-set", default=None, help="Set for the recall table and plot.")
@click.option("--backends", "only", default=None, help="Only these rows, in this order.")
@click.option(
    "--switches",
    default=None,
    metavar="LABEL=FIELD[!=OFF],…",
    help="Ablation table instead (Table II layout): a check mark per config field of each row's "
    "variant, e.g. MLF=mlf,TC=temporal,GC=rerank!=none.",
)
@click.option(
    "--recall-at",
    default=None,
    metavar="N,N,…",
    help="The recall table at these N instead: R@N (within one hop) and Recall@N@ρ (within the "
    "dataset's radius), e.g. 1,5,20 as the RGB-D paper; N up to 20.",
)
@click.option(
    "--paired",
    default=None,
    metavar="A,B",
    help="Paired test of row A against row B on the same frames instead: per set and metric "
    "the difference, its 95 % paired-bootstrap interval and p-value, and McNemar's exact test.",
)
def report_cmd(
    results_files: tuple[Path, ...],
    fmt: str,
    plot_path: str | None,
    recall_set: str | None,
    only: str | None,
    switches: str | None,
    recall_at: str | None,
    paired: str | None,
) -> None:
    """Re-render the tables (and plot) of a results.json without recomputing; several files
    of one dataset (e.g. backends compared in separate runs) are shown as one table."""
    paths = list(results_files)
    if plot_path and plot_path.endswith(".json"):  # `report --plot results.json`
        paths.insert(0, Path(plot_path))
        plot_path = ""
    if not paths:
        raise click.UsageError("Missing argument 'RESULTS_FILES...'.")
    results = merge_results([load_results(p) for p in paths], paths)
    results_file = paths[0]
    if only:
        results = select_backends(results, split_list(only), ", ".join(map(str, paths)))
    if recall_set:
        by_lower = {x.lower(): x for x in results["sets"]}
        if recall_set.lower() not in by_lower:
            raise InputError(
                f"{results_file}: no set {recall_set!r} (has: {', '.join(results['sets'])})"
                + did_you_mean(recall_set, results["sets"])
            )
        recall_set = by_lower[recall_set.lower()]
        results = json.loads(json.dumps(results))
        results["recall_set"] = recall_set
    pair = None
    if paired:
        pair = tuple(split_list(paired) or ())
        if len(pair) != 2:
            raise InputError(f"--paired {paired!r}: expected two rows, A,B")
    at = parse_recall_at(recall_at, _curve_depth(results), "--recall-at")
    print_tables(results, fmt, parse_switches(switches) if switches else None, pair, at)
    if plot_path == "":
        folder = results_file.parent
        target = folder / "recall.png"
        manifest = read_manifest(folder)
        if manifest is None:
            raise InputError(
                f"{folder}: not a topocli output folder (no manifest); --plot writes into one",
            )
        if target.exists() and "recall.png" not in manifest["files"]:
            raise InputError(f"{target}: topocli did not write it; refusing to replace it")
        plot_recall(results, target)
        add_to_manifest(folder, ["recall.png"])
        info(f"wrote {target}")
    elif plot_path:
        deprecated(
            f"report --plot {plot_path}: --plot is a flag now (recall.png in the results' "
            "folder); the path form goes in the next release"
        )
        plot_recall(results, Path(plot_path))
        info(f"wrote {plot_path}")


def _curve_depth(results: dict) -> int:
    """The shortest recall curve among the results' rows (10 for results before TOP_K = 20)."""
    depths = [
        len(st["hop_recall_curve"])
        for b in results["backends"]
        for st in b.get("sets", {}).values()
        if st.get("hop_recall_curve")
    ]
    return min(depths, default=0)


COMMANDS = [compare_cmd, report_cmd]
