"""``topocli compare`` (head-to-head tables, results.json, plots) and ``topocli report``."""

from __future__ import annotations

import json
from contextlib import closing
from pathlib import Path

import click

from topocli.backend import installed_backends
from topocli.cli.common import (
    DEPTH_MODEL_HELP,
    FUSION_HELP,
    GRIDS_HELP,
    PARAM_HELP,
    SEGMENTER_HELP,
    default_eval_sets,
    parse_checkpoints,
    parse_params,
    safe_name,
    split_list,
    with_depth_model,
    with_fusion,
    with_segmenter,
)
from topocli.cli.console import info, out, progress_bar
from topocli.data.native import load_dataset
from topocli.errors import InputError
from topocli.eval.compare import compare
from topocli.eval.executors import EXECUTORS, make_executor
from topocli.eval.predictions import append_predictions
from topocli.eval.report import (
    FORMATS,
    RESULTS_SCHEMA,
    load_results,
    merge_results,
    parse_switches,
    plot_recall,
    render,
    select_backends,
)
from topocli.storage import (
    atomic_directory,
    json_has_schema,
    write_json_atomic,
    write_text_atomic,
)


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
@click.option("--sets", default=None, help="Comma-separated sets (default: every set but train).")
@click.option("--checkpoint", "checkpoints", multiple=True, help="BACKEND=DIR, repeatable.")
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path),
    default=None,
    help="Output directory (default: runs/<dataset>-compare); replaced atomically.",
)
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="rich", show_default=True)
@click.option("--plot", is_flag=True, help="Also write recall.png (R@N curves, N = 1..20).")
@click.option(
    "--radius", type=float, default=None, help="Recall@N@ρ radius in metres (default: dataset's)."
)
@click.option(
    "--recall-set",
    default=None,
    help="Set of the R@N table and plot (default: test-ph when compared, as the MAV paper, else the last set).",
)
@click.option("--param", "params", multiple=True, help=PARAM_HELP)
@click.option("--depth-model", type=click.Path(path_type=Path), default=None, help=DEPTH_MODEL_HELP)
@click.option("--segmenter", type=click.Path(path_type=Path), default=None, help=SEGMENTER_HELP)
@click.option("--fusion", type=click.Choice(["rrf"]), default=None, help=FUSION_HELP)
@click.option("--grids", type=click.IntRange(min=0), default=0, help=GRIDS_HELP)
@click.option(
    "--overwrite",
    is_flag=True,
    help="Replace an existing --out that is not an earlier compare output (never a dataset).",
)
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
def compare_cmd(
    dataset: Path,
    backends: str | None,
    sets: str | None,
    checkpoints: tuple[str, ...],
    out_dir: Path | None,
    fmt: str,
    plot: bool,
    radius: float | None,
    recall_set: str | None,
    params: tuple[str, ...],
    depth_model: Path | None,
    segmenter: Path | None,
    fusion: str | None,
    grids: int,
    overwrite: bool,
    executor: str,
    jobs: int | None,
    address: str | None,
    seed: int,
) -> None:
    """Compare backends on DATASET: Table I-style accuracy table and recall/latency table."""
    if radius is not None and radius <= 0:
        raise InputError("--radius must be positive")
    ds = load_dataset(dataset)
    specs = split_list(backends) or list(installed_backends())
    if fusion:  # each row and its fused row beside it, so the table shows the fusion's effect
        specs = list(dict.fromkeys(x for spec in specs for x in (spec, with_fusion(spec, fusion))))
    twice = sorted({s for s in specs if specs.count(s) > 1})
    if twice:
        raise InputError(
            f"--backends: {', '.join(twice)} given twice; label the second row to compare a "
            f"backend twice, e.g. {twice[0]}@b with --checkpoint {twice[0]}@b=DIR"
        )
    chosen = split_list(sets) or default_eval_sets(ds)
    if recall_set and recall_set not in chosen:
        raise InputError(
            f"--recall-set {recall_set!r} is not among the compared sets ({', '.join(chosen)})"
        )
    out_dir = out_dir or Path("runs") / f"{safe_name(ds.name)}-compare"
    runs: dict | None = {} if grids else None  # whole runs are kept only for the pictures
    total = len(specs) * sum(len(s) for s in ds.sequences(chosen))
    ex = make_executor(executor, jobs, address)
    with (
        closing(ex),
        atomic_directory(
            out_dir,
            overwrite,
            reading=(Path(ds.root),),
            own=is_compare_output,
            protect_data=True,
        ) as tmp,
        progress_bar("compare", total) as advance,
    ):
        results = compare(
            ds,
            specs,
            chosen,
            parse_checkpoints(checkpoints),
            radius,
            recall_set,
            seed,
            on_start=lambda spec, n: info(
                f"compare: running {spec} on {', '.join(chosen)} ({n} frames)"
            ),
            on_frame=advance,
            keep_runs=runs,
            executor=ex,
            on_sequences=lambda spec, seq_runs: append_predictions(
                seq_runs, tmp / "predictions" / f"{safe_name(spec)}.csv"
            ),
            params=with_segmenter(
                with_depth_model(parse_params(params), specs, depth_model), specs, segmenter
            ),
            on_train=lambda spec: info(
                f"compare: training {spec} on the train set (no --checkpoint given)"
            ),
            on_train_progress=lambda msg: info(str(msg)),
        )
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
    print_tables(results, fmt)
    info(f"wrote {out_dir}/results.json" + (f", {out_dir}/recall.png" if plot else ""))


def is_compare_output(path: Path) -> bool:
    """An earlier ``compare --out``: a directory whose results.json has the results schema."""
    return json_has_schema(path / "results.json", RESULTS_SCHEMA)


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
@click.argument("results_files", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="rich", show_default=True)
@click.option(
    "--plot",
    "plot_path",
    type=click.Path(path_type=Path),
    default=None,
    help="Write R@N curves PNG here.",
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
    plot_path: Path | None,
    recall_set: str | None,
    only: str | None,
    switches: str | None,
    recall_at: str | None,
    paired: str | None,
) -> None:
    """Re-render the tables (and plot) of a results.json without recomputing; several files
    of one dataset (e.g. backends compared in separate runs) are shown as one table."""
    paths = list(results_files)
    results = merge_results([load_results(p) for p in paths], paths)
    results_file = paths[0]
    if only:
        results = select_backends(results, split_list(only), ", ".join(map(str, paths)))
    if recall_set:
        if recall_set not in results["sets"]:
            raise InputError(
                f"{results_file}: no set {recall_set!r} (has: {', '.join(results['sets'])})"
            )
        results = json.loads(json.dumps(results))
        results["recall_set"] = recall_set
    pair = None
    if paired:
        pair = tuple(split_list(paired) or ())
        if len(pair) != 2:
            raise InputError(f"--paired {paired!r}: expected two rows, A,B")
    at = None
    if recall_at:
        try:
            at = tuple(int(n) for n in split_list(recall_at) or ())
        except ValueError:
            raise InputError(f"--recall-at {recall_at!r}: expected comma-separated N") from None
        depth = _curve_depth(results)
        if not at or min(at) < 1 or max(at) > depth:
            raise InputError(
                f"--recall-at {recall_at!r}: N must lie in 1..{depth} (the depth of "
                f"{results_file}'s recall curves)"
            )
    print_tables(results, fmt, parse_switches(switches) if switches else None, pair, at)
    if plot_path:
        plot_recall(results, plot_path)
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
