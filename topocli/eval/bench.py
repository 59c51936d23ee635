"""Latency benchmark behind every latency figure (`topocli bench`).

For each graph size a toy world with that many macro nodes (4 views each) is generated, the
backend's ``prepare`` is timed, then ``step`` is timed over ``frames`` preloaded frames, ``repeats``
times (Fig. 4 of Felicioni et al., "Vision-based Topological Localization for MAVs" used nine runs
per size). Each run's value is its median step; the report gives the median, min and max of those
per stage.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path

import numpy as np

from topocli.backends import create_backend
from topocli.data.model import FrameRecord, Sequence
from topocli.methods.rerank.verifier import PATCH_STORE
from topocli.sim.toy import Camera, make_world
from topocli.sim.toy_dataset import write_flight, write_world_graph

BENCH_SCHEMA = "topocli.bench/1"


def synthetic_environment(
    n_macro: int, directory: Path, image_size: int = 64, frames: int = 20, seed: int = 0
):
    """A toy graph with ``n_macro`` macro nodes and one flight, written under ``directory``."""
    rng = np.random.default_rng(seed)
    world = make_world(rng, n_places=n_macro)
    cam = Camera(image_size)
    graph = write_world_graph(world, directory / "graph", cam, rng, f"bench-{n_macro}")
    seq_dir = directory / "seq"
    rows = write_flight(world, graph, seq_dir, cam, rng, frames)
    records = [
        FrameRecord(
            index=r["frame"],
            t=r["t"],
            pose=(r["x"], r["y"], r["z"], r["yaw"]),
            rgb=seq_dir / r["rgb"],
            depth=seq_dir / r["depth"],
            semantics=seq_dir / r["semantics"],
            gt_micro=r["gt_micro"],
            gt_macro=r["gt_macro"],
        )
        for r in rows
    ]
    return graph, Sequence(
        id="bench", env_id=f"bench-{n_macro}", split="bench", records=records, root=seq_dir
    )


def _summary(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(a)), "min": float(a.min()), "max": float(a.max())}


def bench_backend(
    spec: str,
    nodes: list[int],
    repeats: int = 9,
    frames: int = 20,
    image_size: int = 64,
    seed: int = 0,
    checkpoint: str | None = None,
    prepare_repeats: int = 3,
    on_size: Callable[[int], None] | None = None,
    device: str = "cpu",
    params: dict[str, dict] | None = None,
) -> dict:
    sizes = []
    peak: float | None = None
    with tempfile.TemporaryDirectory(prefix="topocli-bench-") as tmp:
        for m in nodes:
            if on_size:
                on_size(m)
            graph, seq = synthetic_environment(m, Path(tmp) / f"m{m}", image_size, frames, seed)
            backend = create_backend(
                spec, checkpoint=checkpoint, seed=seed, device=device, params=params
            )
            if checkpoint is None:
                backend.init_untrained()
            loaded = list(seq.frames(backend.modalities))
            prep = []
            with PATCH_STORE.disabled():  # the cold cost, not a hit of the previous repeat
                for _ in range(prepare_repeats):
                    t0 = time.perf_counter()
                    backend.prepare(graph)
                    prep.append(time.perf_counter() - t0)
            per_stage: dict[str, list[float]] = {}
            for _ in range(repeats):
                backend.reset()
                steps: dict[str, list[float]] = {"total": []}
                for f in loaded:
                    t0 = time.perf_counter()
                    pred = backend.step(f)
                    steps["total"].append(time.perf_counter() - t0)
                    for stage, sec in pred.timings.items():
                        steps.setdefault(stage, []).append(sec)
                for stage, vals in steps.items():
                    per_stage.setdefault(stage, []).append(float(np.median(vals)))
            entry = {
                "macro_nodes": graph.n_macro,
                "micro_nodes": graph.n_micro,
                "prepare_s": _summary(prep),
                "step_ms": {
                    s: {k: v * 1e3 for k, v in _summary(v).items()} for s, v in per_stage.items()
                },
            }
            # the re-ranker: Patch-NetVLAD's own, or the GC component a backend owns (GRNN)
            owner = getattr(backend, "gc", None)
            if owner is not None and getattr(owner, "verifier", None) is not None:
                desc, verifier = owner.descriptor, owner.verifier
            else:
                desc, verifier = backend, getattr(backend, "verifier", None)
            if verifier is not None:
                entry["rerank_ms_per_candidate"] = rerank_cost(desc, verifier, loaded[0])
            thr = descriptor_throughput(backend, loaded)
            if thr:
                entry["descriptors"] = thr
            memory = getattr(backend, "memory_bytes", None)
            if memory is not None:  # what a step keeps and writes (backends that count it)
                entry["memory_bytes"] = memory()
            flops = backend.flops_per_step()
            if flops:
                if peak is None:
                    peak = matmul_peak_gflops()
                sec = entry["step_ms"]["localize"]["median"] / 1e3
                entry["gflop_per_step"] = flops / 1e9
                entry["localize_gflops"] = flops / 1e9 / sec
                entry["roofline_fraction"] = entry["localize_gflops"] / peak
            sizes.append(entry)
    return {
        "schema": BENCH_SCHEMA,
        "backend": spec,
        "repeats": repeats,
        "frames": frames,
        "image_size": image_size,
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
        },
        "sizes": sizes,
        **({"matmul_peak_gflops": peak} if peak else {}),
    }


def descriptor_throughput(backend, frames: list, repeats: int = 3) -> dict | None:
    """Images a second through the backbone and the backend's descriptor head, in one batch
    of ``frames`` at the backend's input size (best of ``repeats``), for backends that describe
    stage maps (NetVLAD, Patch-NetVLAD, CSMG) or whole frames (``describe_frames``: TC-GAT's
    two branches, fusion and NetVLAD); None for others."""
    if not frames:
        return None
    whole = getattr(backend, "describe_frames", None)
    provider, describe = getattr(backend, "provider", None), getattr(backend, "describe", None)
    if whole is not None:
        run, hw = (lambda: whole(frames)), list(backend.hw)
    elif provider is not None and describe is not None:
        ex = provider.extractor
        batch = np.stack([ex.resize(f.rgb) for f in frames])
        run, hw = (lambda: describe(ex.forward(batch))), list(batch.shape[1:3])
    else:
        return None
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t0)
    return {"images_per_s": len(frames) / best, "input_hw": hw}


def rerank_cost(backend, verifier, frame, candidates: int = 20, repeats: int = 3) -> dict:
    """Milliseconds per candidate of geometric-consistency re-ranking (mutual nearest neighbours
    and scoring, every patch size; the query's patch descriptors excluded) for GC and s-GC on
    the prepared map, and the map shape they ran at. ``backend``: what gives the query's stage
    map (a NetVLAD backend, or the descriptor of a GC component)."""
    import dataclasses

    qmap = backend.query_map(frame)[0].reshape(backend.map_shape)
    query = verifier.describe(qmap)
    cand = np.arange(min(candidates, len(verifier.db)))
    out = {"map": list(backend.map_shape[1:]), "patches": [len(q) for q in query]}
    cfg = verifier.cfg
    for name, scorer in (("gc", "ransac"), ("sgc", "rapid")):
        verifier.cfg = dataclasses.replace(cfg, scorer=scorer)
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            verifier.per_scale(query, cand)
            best = min(best, time.perf_counter() - t0)
        out[name] = best / len(cand) * 1e3
    verifier.cfg = cfg
    return out


TRAIN_SCHEMA = "topocli.bench-train/1"
TRAIN_WORKLOAD = "toy"  # the fixed small workload: the toy preset, seed 0 (360 training frames)


def training_workload(directory: Path, seed: int = 0) -> Path:
    """The training benchmark's fixed small workload, written under ``directory``: the toy
    preset (three training worlds of 12–16 places, two flights of 60 frames each, 64² images)."""
    from topocli.sim.toy_dataset import generate_toy_dataset

    out = directory / "workload"
    generate_toy_dataset(out, TRAIN_WORKLOAD, seed=seed)
    return out


def bench_training(
    spec: str,
    data: str | Path | None = None,
    epochs: int = 2,
    params: dict[str, dict] | None = None,
    seed: int = 0,
    device: str = "cpu",
    sets: tuple[str, ...] = ("train",),
) -> dict:
    """Training throughput of one backend: ``fit`` on ``data`` (default: the fixed small
    workload, :func:`training_workload`) for ``epochs`` timed epochs and one more counted by
    torch's FLOP counter (``torch.utils.flop_counter``: every matmul and convolution, forward
    and backward, untimed). Reports samples a second (each backend's epoch records how many
    samples it trained on: frames, triplets, anchors), epoch seconds, the rest of ``fit`` as
    setup (features and clusters before the first epoch, an auxiliary training after the last,
    such as GRNN's GC module), and the GFLOP/s the timed epochs reach against the dense-matmul
    peak measured in the same run. Only the backend's own loop is counted."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from topocli.backends.spec import BackendSpec
    from topocli.data.native import load_dataset
    from topocli.methods.training import around_each_epoch

    name = BackendSpec.parse(spec).name
    counter = FlopCounterMode(display=False)
    peak_before = matmul_peak_gflops()
    with tempfile.TemporaryDirectory(prefix="topocli-bench-train-") as tmp:
        root = Path(data) if data is not None else training_workload(Path(tmp), seed)
        ds = load_dataset(root)
        over = {k: dict(v) for k, v in (params or {}).items()}
        over.setdefault(name, {})["epochs"] = epochs + 1
        backend = create_backend(spec, params=over, seed=seed, device=device)
        # only the backend's own loop (named as the backend): not an auxiliary training inside
        # its fit, such as GRNN's GC module's NetVLAD
        with around_each_epoch(lambda e: counter if e == epochs else nullcontext(), name):
            report = backend.fit(ds, list(sets))
    history = report.history
    if len(history) < epochs + 1:
        raise ValueError(f"{spec}: stopped after {len(history)} epochs, before the counted one")
    timed, counted = history[:epochs], history[epochs]
    samples = sum(r["samples"] for r in timed)
    seconds = sum(r["seconds"] for r in timed)
    if counter.get_total_flops() == 0:
        raise ValueError(f"{spec}: no epoch of a training loop named {name!r} was counted")
    flop_per_sample = counter.get_total_flops() / max(counted["samples"], 1)
    rate = samples / seconds
    # the better of two readings around the training: one taken while the machine was busy
    # with something else would flatter the fraction
    peak = max(peak_before, matmul_peak_gflops())
    gflops = flop_per_sample * rate / 1e9
    return {
        "schema": TRAIN_SCHEMA,
        "backend": spec,
        "data": "workload:" + TRAIN_WORKLOAD if data is None else str(data),
        "device": device,
        "epochs": [{k: r[k] for k in ("epoch", "loss", "samples", "seconds")} for r in timed],
        "samples_per_s": rate,
        "epoch_s": seconds / epochs,
        "setup_s": report.seconds - sum(r["seconds"] for r in history),
        "gflop_per_sample": flop_per_sample / 1e9,
        "train_gflops": gflops,
        "matmul_peak_gflops": peak,
        "peak_fraction": gflops / peak,
        "machine": {
            "cpus": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "platform": platform.platform(),
        },
    }


def matmul_peak_gflops(n: int = 2048, repeats: int = 5) -> float:
    """Dense fp32 matmul throughput on this machine now (best of ``repeats``), the roofline that
    a step's network work is compared against."""
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def plot_bench(results: list[dict], out: str | Path) -> Path:
    """Step latency (median with min–max bars) against graph size, one line per backend."""

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    for res in results:
        x = [s["macro_nodes"] for s in res["sizes"]]
        med = np.array([s["step_ms"]["total"]["median"] for s in res["sizes"]])
        lo = med - np.array([s["step_ms"]["total"]["min"] for s in res["sizes"]])
        hi = np.array([s["step_ms"]["total"]["max"] for s in res["sizes"]]) - med
        ax.errorbar(x, med, yerr=[lo, hi], marker="o", capsize=3, label=res["backend"])
    ax.set_xlabel("macro nodes in the graph")
    ax.set_ylabel("step latency [ms]")
    ax.set_title("Per-frame step latency (median, min–max over runs)")
    ax.grid(alpha=0.3)
    ax.legend()
    from topocli.graph.plot import save_png

    return save_png(fig, out)
