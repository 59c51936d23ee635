"""``topocli bench``: prepare and step latency per stage on synthetic graphs of given sizes."""

from __future__ import annotations

import json
from pathlib import Path

import click
from rich.table import Table

from topocli.cli.common import (
    OVERWRITE_HELP,
    PARAM_HELP,
    device_option,
    gather_params,
    parse_checkpoints,
    plot_option,
    plot_target,
    precision_option,
    resolve_device_option,
    split_list,
    with_precision,
)
from topocli.cli.console import deprecated, info, out, summarise_written, written_files
from topocli.core.errors import InputError
from topocli.core.storage import (
    atomic_directory,
    check_replaceable,
    check_replaceable_file,
    write_json_atomic,
)
from topocli.eval.bench import TRAIN_WORKLOAD, bench_backend, bench_training, plot_bench
from topocli.eval.compare import checkpoint_for


@click.command("bench")
@click.option(
    "--backend", "specs", required=True, help="Backend(s), comma-separated name[:variant]."
)
@click.option(
    "--nodes", default="20,50,300", show_default=True, help="Macro-node counts of the graphs."
)
@click.option(
    "--repeats", type=click.IntRange(1), default=9, show_default=True, help="Runs per size."
)
@click.option(
    "--frames", type=click.IntRange(1), default=20, show_default=True, help="Steps per run."
)
@click.option("--image-size", type=click.IntRange(16, 512), default=64, show_default=True)
@click.option(
    "--checkpoint",
    "checkpoints",
    multiple=True,
    help="A checkpoint DIR for every backend, or BACKEND=DIR per backend (repeatable), so that "
    "a trained backend and its baseline run in one bench.",
)
@click.option(
    "--format", "fmt", type=click.Choice(["rich", "json"]), default="rich", show_default=True
)
@click.option(
    "--out",
    "out_path",
    type=click.Path(path_type=Path),
    default=None,
    help="Also write bench.json (and with --plot latency.png) into this folder.",
)
@plot_option("Also write latency.png (latency against map size) into --out.")
@click.option("--overwrite", is_flag=True, help=OVERWRITE_HELP)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option(
    "--train",
    is_flag=True,
    help="Measure training instead: samples/s, epoch seconds and the share of the same-run "
    f"matmul peak a training epoch reaches, on the fixed {TRAIN_WORKLOAD!r} workload or --data.",
)
@click.option(
    "--data",
    type=click.Path(path_type=Path),
    default=None,
    help="With --train: the dataset to train on (e.g. the default benchmark) instead of the "
    "fixed workload.",
)
@click.option(
    "--epochs",
    type=click.IntRange(1),
    default=2,
    show_default=True,
    help="With --train: timed epochs (one more is run to count FLOPs).",
)
@click.option("--param", "params", multiple=True, help=PARAM_HELP)
@device_option
@precision_option
def bench_cmd(
    specs: str,
    nodes: str,
    repeats: int,
    frames: int,
    image_size: int,
    checkpoints: tuple[str, ...],
    fmt: str,
    out_path: Path | None,
    plot: str | None,
    overwrite: bool,
    seed: int,
    train: bool,
    data: Path | None,
    epochs: int,
    params: tuple[str, ...],
    device: str,
    precision: str,
) -> None:
    """Measure prepare and per-stage step latency (median, min, max over repeated runs), or
    with --train the training throughput of each backend."""
    device = resolve_device_option(device)
    from topocli.backends import validate_params

    chosen = split_list(specs) or []
    if not chosen:
        raise InputError(f"--backend {specs!r}: no backend named")
    params_ = validate_params(
        with_precision(gather_params(params, None)[0], chosen, precision), chosen
    )
    if train:
        _bench_training(chosen, data, epochs, params_, seed, device, fmt, out_path, overwrite)
        return
    if data is not None:
        raise InputError("--data goes with --train")
    try:
        sizes = [int(n) for n in split_list(nodes) or []]
    except ValueError:
        raise InputError(f"--nodes {nodes!r}: expected comma-separated integers") from None
    if not sizes or min(sizes) < 2:
        raise InputError("--nodes needs sizes of at least 2 macro nodes")
    out_file = None
    if out_path is not None and out_path.suffix.lower() == ".json":
        deprecated(
            f"bench --out {out_path}: --out names a folder now (bench.json in it); the file "
            "form goes in the next release"
        )
        out_file, out_path = out_path, None
        check_replaceable_file(out_file, True)
    elif out_path is not None:
        check_replaceable(out_path, overwrite, command="bench")
    plot_path = plot_target(plot, out_path, "latency.png", "bench")
    plain = [v for v in checkpoints if "=" not in v]
    if len(plain) > 1:
        raise InputError("--checkpoint: one DIR for every backend, or BACKEND=DIR for each")
    if plain and not Path(plain[0]).is_dir():
        raise InputError(f"{plain[0]}: checkpoint directory not found")
    per_spec = parse_checkpoints(tuple(v for v in checkpoints if "=" in v))
    results = []
    for spec in chosen:
        results.append(
            bench_backend(
                spec,
                sizes,
                repeats,
                frames,
                image_size,
                seed,
                checkpoint_for(spec, per_spec) or (plain[0] if plain else None),
                on_size=lambda m, spec=spec: info(f"bench: {spec} at {m} macro nodes"),
                device=device,
                params=params_,
            )
        )
    doc = results[0] if len(results) == 1 else {"schema": "topocli.bench-set/1", "results": results}
    if out_file:
        write_json_atomic(out_file, doc)
    if out_path is not None:
        with atomic_directory(out_path, overwrite, command="bench") as tmp:
            write_json_atomic(tmp / "bench.json", doc)
            if plot_path is not None and plot_path.parent == out_path:
                plot_bench(results, tmp / plot_path.name)
            written = written_files(tmp)
        summarise_written(out_path, written)
    if plot_path is not None and plot_path.parent != out_path:
        plot_bench(results, plot_path)
    if fmt == "json":
        click.echo(json.dumps(doc, indent=2))
        return
    for res in results:
        stages = sorted(
            {s for size in res["sizes"] for s in size["step_ms"]}, key=lambda s: (s == "total", s)
        )
        t = Table(
            title=f"{res['backend']}: latency over {res['repeats']} runs × {res['frames']} steps, "
            f"{res['image_size']}² images, {res['machine']['cpus']} CPUs",
            title_justify="left",
        )
        t.add_column("macro")
        t.add_column("micro")
        t.add_column("prepare [s]", justify="right")
        for s in stages:
            t.add_column(f"{s} [ms]\nmedian (min–max)", justify="right")
        roof = "matmul_peak_gflops" in res
        desc = any("descriptors" in size for size in res["sizes"])
        if desc:
            t.add_column("descriptors\n[images/s]", justify="right")
        mem = any("memory_bytes" in size for size in res["sizes"])
        if mem:
            t.add_column("activations\n[MB/frame]", justify="right")
            t.add_column("kept\n[MB]", justify="right")
        rerank = any("rerank_ms_per_candidate" in size for size in res["sizes"])
        if rerank:
            t.add_column("map", justify="right")
            t.add_column("GC [ms]\nper cand.", justify="right")
            t.add_column("s-GC [ms]\nper cand.", justify="right")
        if roof:
            t.add_column("GFLOP\nper step", justify="right")
            t.add_column(f"% of {res['matmul_peak_gflops']:.0f}\nGFLOPS peak", justify="right")
        for size in res["sizes"]:
            p = size["prepare_s"]
            cells = [f"{p['median']:.3f}"]
            for s in stages:
                v = size["step_ms"].get(s)
                cells.append(f"{v['median']:.2f} ({v['min']:.2f}–{v['max']:.2f})" if v else "—")
            if rerank:
                r = size.get("rerank_ms_per_candidate") or {}
                cells += (
                    ["×".join(map(str, r["map"])), f"{r['gc']:.2f}", f"{r['sgc']:.2f}"]
                    if r
                    else ["—"] * 3
                )
            if desc:
                d = size.get("descriptors")
                cells.append(
                    f"{d['images_per_s']:.0f} at {d['input_hw'][0]}×{d['input_hw'][1]}"
                    if d
                    else "—"
                )
            if mem:
                m = size.get("memory_bytes") or {}
                kept = sum(v for k, v in m.items() if k != "activations_per_frame")
                cells += (
                    [f"{m.get('activations_per_frame', 0) / 1e6:.1f}", f"{kept / 1e6:.2f}"]
                    if m
                    else ["—"] * 2
                )
            if roof:
                cells += [
                    f"{size.get('gflop_per_step', 0):.3f}",
                    f"{100 * size.get('roofline_fraction', 0):.0f} %",
                ]
            t.add_row(str(size["macro_nodes"]), str(size["micro_nodes"]), *cells)
        out.print(t)


def _bench_training(chosen, data, epochs, params_, seed, device, fmt, out_path, overwrite) -> None:
    from topocli.backends import backend_class, validate_spec
    from topocli.backends.spec import BackendSpec
    from topocli.data.native import load_dataset

    for spec in chosen:
        validate_spec(spec)
        if not backend_class(BackendSpec.parse(spec).name).trainable:
            raise InputError(f"--train: backend {spec!r} is training-free")
    if data is not None:
        load_dataset(data)  # a bad dataset is one line before any work
    if out_path is not None:
        check_replaceable(out_path, overwrite, command="bench")
    results = []
    for spec in chosen:
        info(f"bench --train: {spec} on {data or 'workload:' + TRAIN_WORKLOAD}")
        results.append(bench_training(spec, data, epochs, params_, seed, device))
    doc = results[0] if len(results) == 1 else {"schema": "topocli.bench-set/1", "results": results}
    if out_path is not None:
        with atomic_directory(out_path, overwrite, command="bench") as tmp:
            write_json_atomic(tmp / "bench.json", doc)
            written = written_files(tmp)
        summarise_written(out_path, written)
    if fmt == "json":
        click.echo(json.dumps(doc, indent=2))
        return
    first = results[0]
    t = Table(
        title=f"training on {first['data']}, {epochs} timed epochs, {first['device']}, "
        f"{first['machine']['torch_threads']} torch threads, matmul peak "
        f"{first['matmul_peak_gflops']:.0f} GFLOP/s",
        title_justify="left",
    )
    for col in ("backend", "samples/s", "epoch [s]", "setup [s]", "GFLOP\nper sample",
                "GFLOP/s", "% of peak"):  # fmt: skip
        t.add_column(col, justify="left" if col == "backend" else "right")
    for r in results:
        t.add_row(
            r["backend"],
            f"{r['samples_per_s']:.1f}",
            f"{r['epoch_s']:.2f}",
            f"{r['setup_s']:.1f}",
            f"{r['gflop_per_sample']:.3f}",
            f"{r['train_gflops']:.1f}",
            f"{100 * r['peak_fraction']:.1f} %",
        )
    out.print(t)


COMMANDS = [bench_cmd]
