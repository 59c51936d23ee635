"""Scale benchmark (issue 21): descriptor search over a million micro nodes, GRNN's step on a
10 000-place graph with and without the k-hop window, and ``compare`` on 1 vs 2 workers.

    .venv/bin/python benchmarks/scale.py retrieval --micro 1000000 --out runs/scale-retrieval.json
    .venv/bin/python benchmarks/scale.py grnn --places 10000 --out runs/scale-grnn.json
    .venv/bin/python benchmarks/scale.py compare --out runs/scale-compare.json  # needs ray

Every ratio is against a baseline measured in the same run on the same machine (exact search;
GRNN on the whole graph; one worker). Latencies are per single query on one thread, as a robot
localises one frame at a time.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np


def _one_thread():
    import faiss
    import torch

    faiss.omp_set_num_threads(1)
    torch.set_num_threads(1)


def retrieval(args) -> dict:
    import faiss

    from topocli.search.index import MapIndex, SearchConfig
    from topocli.sim.large import LatentMap

    t0 = time.perf_counter()
    lm = LatentMap(args.micro, dim=args.dim, latent=args.latent, seed=args.seed)
    q, truth = lm.queries(args.queries, noise=args.noise, seed=args.seed + 1)
    gen_s = time.perf_counter() - t0
    # exact: the baseline (one query at a time on one thread, and batched on every core)
    flat = faiss.IndexFlatIP(args.dim)
    flat.add(lm.db)
    t0 = time.perf_counter()
    _, top = flat.search(q, 1)
    batch_ms = (time.perf_counter() - t0) / len(q) * 1e3
    exact_r1 = float(np.mean(top[:, 0] == truth))
    _one_thread()
    single = []
    for j in range(min(50, len(q))):
        t0 = time.perf_counter()
        flat.search(q[j : j + 1], 1)
        single.append((time.perf_counter() - t0) * 1e3)
    del flat
    faiss.omp_set_num_threads(args.build_threads)
    cfg = SearchConfig(index="ivfpq", shortlist=args.shortlist)
    t0 = time.perf_counter()
    index = MapIndex(lm.db, cfg, seed=args.seed)
    build_s = time.perf_counter() - t0
    _one_thread()
    rows = []
    ivf = index._ivf
    for nprobe in args.nprobe:
        ivf.nprobe = nprobe
        times, hits = [], 0
        for j in range(len(q)):
            t0 = time.perf_counter()
            ids, _ = index.search(q[j], 1)
            times.append((time.perf_counter() - t0) * 1e3)
            hits += int(ids[0] == truth[j])
        r1 = hits / len(q)
        rows.append(
            {
                "nprobe": nprobe,
                "ms_per_query_mean": statistics.fmean(times),
                "ms_per_query_median": statistics.median(times),
                "r@1": r1,
                "of_exact_r@1": r1 / exact_r1 if exact_r1 else float("nan"),
                "speedup_vs_exact_single": statistics.median(single) / statistics.median(times),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return {
        "micro_nodes": args.micro,
        "dim": args.dim,
        "latent": args.latent,
        "noise": args.noise,
        "queries": len(q),
        "generate_s": gen_s,
        "exact": {
            "r@1": exact_r1,
            "ms_per_query_single_thread_median": statistics.median(single),
            "ms_per_query_batched_all_threads": batch_ms,
        },
        "index": {**index.info(), "build_s": build_s, "build_threads": args.build_threads},
        "ivfpq": rows,
    }


def grnn(args) -> dict:
    """GRNN's step on a grid graph of ``places`` places: the whole graph (the paper) against
    the k-hop window, on random node features (speed does not depend on trained weights)."""
    import torch
    from topocli_grnn import GRNNConfig, GRNNLocalizer

    from topocli.features.pca import PCAProjection, unit_rows
    from topocli.nn.subgraph import SubgraphStepper
    from topocli.sim.large import grid_graph

    side = int(round(args.places**0.5))
    graph = grid_graph(side, side, views=args.views)
    rng = np.random.default_rng(args.seed)
    x = rng.standard_normal((graph.n_micro, 512)).astype(np.float32)
    torch.set_num_threads(args.threads)
    out: dict = {"places": graph.n_macro, "micro_nodes": graph.n_micro, "threads": args.threads}
    # a walk along the grid, one place per frame: frame features near the visited node's
    walk = [(k % side) + side * (side // 2) for k in range(args.frames)]
    feats = [
        torch.from_numpy(
            x[m * args.views : m * args.views + 1]
            + 0.1 * rng.standard_normal((1, 512)).astype(np.float32)
        )
        for m in walk
    ]
    loc = GRNNLocalizer(GRNNConfig(rerank="none", gc_train=False))
    loc.pca = PCAProjection(
        np.zeros(512, np.float32), np.eye(512, dtype=np.float32), np.ones(512, np.float32)
    )
    loc.model.eval()
    batch_full = None
    if not args.skip_full:
        t0 = time.perf_counter()
        batch_full = loc._batch([graph])
        full = loc.model.prepare(torch.from_numpy(x), batch_full)
        out["full_prepare_s"] = time.perf_counter() - t0
        times, state = [], None
        for u in feats[: args.full_frames]:
            t0 = time.perf_counter()
            _, state = full.step(u, state)
            times.append((time.perf_counter() - t0) * 1e3)
        out["full_step_ms_median"] = statistics.median(times[1:] or times)
        del full, batch_full, state
    for hops in args.hops:
        # the window's own cost: tracking only (untrained weights give estimates that do not
        # follow the walk, so every lost test would fire); the map-wide search each frame is
        # timed on its own below
        cfg = GRNNConfig(
            rerank="none",
            gc_train=False,
            subgraph_hops=hops,
            subgraph_above=0,
            lost_below=0.0,
            lost_margin=-1.0,
        )
        t0 = time.perf_counter()
        win = SubgraphStepper(
            graph, x, lambda sub, rows: loc.model.prepare(rows, loc._batch([sub])), cfg
        )
        prep = time.perf_counter() - t0
        times = []
        for u in feats:
            t0 = time.perf_counter()
            win.step(u)
            times.append((time.perf_counter() - t0) * 1e3)
        row = {
            "hops": hops,
            "prepare_s": prep,
            "window_micro_nodes": int(len(win.window(win.centre).micro)),
            "step_ms_median": statistics.median(times),
            "step_ms_mean": statistics.fmean(times),
            "relocalisations": win.relocalisations,
            "windows_prepared": len(win._windows),
        }
        if "full_step_ms_median" in out:
            row["speedup_vs_full"] = out["full_step_ms_median"] / row["step_ms_median"]
        qs = [unit_rows(u.numpy())[0] for u in feats[:50]]
        t0 = time.perf_counter()
        for q in qs:
            win.search.search(q, 1)
        row["lost_test_search_ms"] = (time.perf_counter() - t0) / len(qs) * 1e3
        row["lost_test_search"] = win.search.kind
        out.setdefault("window", []).append(row)
        print(json.dumps(row), flush=True)
    return out


def _pose_noise_backend():
    """The streaming benchmark's workload: each frame's pose plus 1 m of noise, ranked by the
    distance to the places (the nearest heading's view); cheap, so memory is what is measured."""
    from scipy.spatial import cKDTree

    from topocli.backend import Localizer, Prediction, StageTimer

    class PoseNoise(Localizer):
        name = "pose-noise"
        modalities = frozenset({"pose"})

        def prepare(self, graph):
            self.tree = cKDTree(graph.positions[:, :2])
            self.graph = graph
            self.views = [np.array([v.id for v in m.views]) for m in graph.macro_nodes]
            self.yaws = [np.array([v.yaw for v in m.views]) for m in graph.macro_nodes]

        def step(self, frame):
            timer = StageTimer()
            with timer("localize"):
                rng = np.random.default_rng([self.seed, frame.index, int(frame.t * 1e3)])
                x, y, _, yaw = frame.pose
                d, macros = self.tree.query(np.array([x, y]) + rng.normal(0, 1.0, 2), k=20)
                off = [np.abs(np.angle(np.exp(1j * (self.yaws[m] - yaw)))) for m in macros]
                ids = np.array(
                    [self.views[m][np.argmin(o)] for m, o in zip(macros, off, strict=True)]
                )
            return Prediction.from_candidates(ids, -d, self.graph.n_micro, timer.timings)

    return PoseNoise


def stream(args) -> dict:
    """compare over a large posed dataset, one subprocess per size (peak RSS is per process)."""
    import subprocess

    rows = []
    for frames in args.frames:
        data = args.data / f"grid{args.side}-{frames}"
        if not (data / "dataset.json").is_file():
            from topocli.sim.large import write_large_dataset

            t0 = time.perf_counter()
            write_large_dataset(data, side=args.side, frames=frames, sequences=10)
            print(f"wrote {data} in {time.perf_counter() - t0:.0f} s", flush=True)
        out = args.data / f"compare-{frames}"
        t0 = time.perf_counter()
        subprocess.run([sys.executable, __file__, "stream-one", str(data), str(out)], check=True)
        doc = json.loads((out / "results.json").read_text())
        row = {
            "frames": frames,
            "places": args.side**2,
            "micro_nodes": args.side**2 * 8,
            "wall_s": time.perf_counter() - t0,
            **doc["run"],
            "mna": doc["backends"][0]["sets"]["test"]["metrics"]["mna"]["mean"],
            "predictions_mb": (out / "predictions" / "pose-noise.csv").stat().st_size / 2**20,
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    return {"sizes": rows}


def stream_one(data: str, out: str) -> int:
    from topocli.backend import register
    from topocli.cli.main import main as topocli_main

    register(_pose_noise_backend())
    args = ["compare", data, "--backends", "pose-noise", "--sets", "test", "--out", out]
    topocli_main([*args, "--overwrite", "--format", "md"])  # exits with its status
    return 0


def workers(args) -> dict:
    """compare's wall time on 1 and 2 Ray workers (a local instance), same data and rows."""
    from topocli.data.native import load_dataset
    from topocli.eval.compare import compare
    from topocli.eval.executors import make_executor

    ds = load_dataset(args.data)
    out: dict = {"dataset": str(args.data), "backends": args.backends, "sets": args.sets}
    metrics = {}
    for n in args.workers:
        ex = make_executor("ray", jobs=n)
        t0 = time.perf_counter()
        try:
            doc = compare(ds, args.backends, args.sets, executor=ex)
        finally:
            ex.close()
        wall = time.perf_counter() - t0
        metrics[n] = json.dumps([e["sets"] for e in doc["backends"]], sort_keys=True)
        out[f"wall_s_{n}_workers"] = wall
        print(f"{n} worker(s): {wall:.1f} s", flush=True)
    first, last = args.workers[0], args.workers[-1]
    out["metrics_identical"] = all(m == metrics[first] for m in metrics.values())
    out["speedup"] = out[f"wall_s_{first}_workers"] / out[f"wall_s_{last}_workers"]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    r = sub.add_parser("retrieval")
    r.add_argument("--micro", type=int, default=1_000_000)
    r.add_argument("--dim", type=int, default=512)
    r.add_argument("--latent", type=int, default=64)
    r.add_argument("--noise", type=float, default=0.5)
    r.add_argument("--queries", type=int, default=1000)
    r.add_argument("--shortlist", type=int, default=64)
    r.add_argument("--nprobe", type=int, nargs="+", default=[16, 32, 64, 128])
    r.add_argument("--build-threads", type=int, default=2)
    g = sub.add_parser("grnn")
    g.add_argument("--places", type=int, default=10_000)
    g.add_argument("--views", type=int, default=8)
    g.add_argument("--frames", type=int, default=200)
    g.add_argument("--full-frames", type=int, default=10)
    g.add_argument("--hops", type=int, nargs="+", default=[2, 4, 8])
    g.add_argument("--threads", type=int, default=1)
    g.add_argument("--skip-full", action="store_true")
    st = sub.add_parser("stream")
    st.add_argument("--data", type=Path, default=Path("runs/scale-stream"))
    st.add_argument("--side", type=int, default=100)
    st.add_argument("--frames", type=int, nargs="+", default=[20_000, 100_000])
    one = sub.add_parser("stream-one")
    one.add_argument("dataset")
    one.add_argument("out")
    w = sub.add_parser("workers")
    w.add_argument("data", type=Path)
    w.add_argument("--backends", type=lambda t: t.split(","), default=["hog", "mlf", "sad"])
    w.add_argument("--sets", type=lambda t: t.split(","), default=["test"])
    w.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    for s in (r, g, st, w):
        s.add_argument("--seed", type=int, default=0)
        s.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    if args.what == "stream-one":
        return stream_one(args.dataset, args.out)
    run = {"retrieval": retrieval, "grnn": grnn, "stream": stream, "workers": workers}[args.what]
    doc = {"benchmark": f"scale-{args.what}", **run(args)}
    text = json.dumps(doc, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
