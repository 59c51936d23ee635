"""Scale benchmark: descriptor search over a million micro nodes, GRNN's step on a
10 000-place graph with and without the k-hop window, and ``compare`` on 1 vs 2 workers.

    .venv/bin/python benchmarks/scale.py retrieval --micro 1000000 --out runs/scale-retrieval.json
    .venv/bin/python benchmarks/scale.py spectrum data/default --out benchmarks/data/netvlad512_spectrum.json
    .venv/bin/python benchmarks/scale.py calibrate data/default --out runs/scale-calibrate.json
    .venv/bin/python benchmarks/scale.py grnn --places 10000 --out runs/scale-grnn.json
    .venv/bin/python benchmarks/scale.py compare --out runs/scale-compare.json  # needs ray

Every ratio is against a baseline measured in the same run on the same machine (exact search;
GRNN on the whole graph; one worker). Latencies are per single query on one thread, as a robot
localises one frame at a time; the retrieval rows also give the cost a query when a sequence's
queries are searched as one batch (still one thread).

The retrieval set is calibrated to real descriptors (``spectrum``: the covariance spectrum and
shared mean of NetVLAD-512 descriptors of the default benchmark's maps, measured by the
``spectrum`` sub-command; ``--spectrum none`` for the earlier isotropic 64-d latent).
"""

from __future__ import annotations

import argparse
import dataclasses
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


SPECTRUM = Path(__file__).parent / "data" / "netvlad512_spectrum.json"


def load_spectrum(arg: str) -> tuple[list[float] | None, float]:
    """(eigenvalues, mean norm) of a spectrum file; ``none``: the isotropic latent."""
    if arg == "none":
        return None, 0.0
    doc = json.loads(Path(arg).read_text())
    return doc["eigenvalues"], float(doc["mean_norm"])


def _pooled(args):
    """A backend fitted on the dataset's first map, its descriptors of every map view of every
    environment (one descriptor space), and the offset of each environment's views in them."""
    from topocli.backends import create_backend
    from topocli.data.native import load_dataset

    ds = load_dataset(args.dataset)
    envs = list(ds.environments)
    loc = create_backend(args.backend, seed=args.seed)
    loc.prepare(ds.environments[envs[0]].graph)
    parts, start = [], {}
    for env_id in envs:
        g = ds.environments[env_id].graph
        start[env_id] = sum(len(x) for x in parts)
        feats = loc.provider.for_paths([g.view_path(i) for i in range(g.n_micro)])
        parts.append(np.asarray(loc.describe(feats), dtype=np.float32))
    return ds, envs, loc, np.concatenate(parts), start


def spectrum(args) -> dict:
    """The covariance spectrum of a backend's descriptors of every map view of a dataset, all
    described with the clusters and WPCA fitted on the first map (one descriptor space)."""
    _, envs, _, db, _ = _pooled(args)
    db = db.astype(np.float64)
    ev = np.linalg.svd(db - db.mean(0), compute_uv=False) ** 2 / len(db)
    share = np.cumsum(ev) / ev.sum()
    return {
        "what": (
            f"eigenvalues of the covariance of {args.backend} descriptors: clusters and WPCA "
            f"fitted on the map of {envs[0]}, then every map view of the {len(envs)} "
            f"environments of {args.dataset} described with them ({len(db)} x {db.shape[1]})"
        ),
        "made_by": "benchmarks/scale.py spectrum",
        "participation_ratio": float(ev.sum() ** 2 / np.sum(ev**2)),
        "half_variance_dims": int(np.searchsorted(share, 0.5) + 1),
        "ninety_percent_dims": int(np.searchsorted(share, 0.9) + 1),
        "mean_norm": round(float(np.linalg.norm(db.mean(0))), 4),
        "eigenvalues": [float(f"{v:.4g}") for v in ev],
    }


def _ann_difficulty(x: np.ndarray, q: np.ndarray, truth: np.ndarray, lists: int) -> dict:
    """How much an inverted file and an HNSW graph must search for exact search's answers on
    one set: exact R@1 (micro node), then by share of ``lists`` probed (0: auto_nlist) and by
    HNSW efSearch, the share of queries whose approximate top-1 is exact's top-1 and the
    approximate R@1 over exact R@1 — the target's measure (docs/scale.md), which counts only the
    queries exact search gets right."""
    import faiss

    from topocli.search.index import auto_nlist

    flat = faiss.IndexFlatIP(x.shape[1])
    flat.add(x)
    _, top = flat.search(q, 1)
    top = top[:, 0]
    right = int((top == truth).sum())

    def scores(got: np.ndarray) -> list[float]:
        same = float(np.mean(got == top))
        return [round(same, 4), round(float((got == truth).sum() / right), 4) if right else None]

    nlist = lists or auto_nlist(len(x))
    ivf = faiss.index_factory(x.shape[1], f"IVF{nlist},Flat", faiss.METRIC_L2)
    sample = np.random.default_rng(0).choice(len(x), size=min(len(x), 40 * nlist), replace=False)
    ivf.train(x[np.sort(sample)])
    ivf.add(x)
    row: dict = {"micro_nodes": len(x), "queries": len(q), "lists": nlist}
    row["exact_r@1"] = round(right / len(q), 4)
    row["ivf_by_share_probed"] = {}
    for div in (64, 32, 16, 8, 4, 2):
        ivf.nprobe = max(1, nlist // div)
        row["ivf_by_share_probed"][f"1/{div}"] = scores(ivf.search(q, 1)[1][:, 0])
    hnsw = faiss.IndexHNSWFlat(x.shape[1], 32, faiss.METRIC_INNER_PRODUCT)
    hnsw.hnsw.efConstruction = 80
    hnsw.add(x)
    row["hnsw_by_ef_search"] = {}
    for ef in (16, 32, 64, 128):
        hnsw.hnsw.efSearch = ef
        row["hnsw_by_ef_search"][str(ef)] = scores(hnsw.search(q, 1)[1][:, 0])
    return row


def calibrate(args) -> dict:
    """How hard real descriptors are for approximate search, against the synthetic sets: the
    dataset's map views pooled (``spectrum``'s descriptor space), optionally with every
    ``--every``-th frame of the ``--distractor-sets`` (other environments' frames: a larger
    real map, none of them a true match), and every ``--every``-th frame of the ``--sets``
    sequences as queries; then synthetic sets of the same size and queries per ``--noise``.
    Each set is measured by :func:`_ann_difficulty` (pairs [same top-1 as exact, of exact
    R@1])."""
    from topocli.sim.large import LatentMap

    ds, _, loc, db, start = _pooled(args)
    qs, truth = [], []
    for seq in ds.sequences(args.sets):
        keep = [k for k, r in enumerate(seq.records) if r.gt_micro >= 0][:: args.every]
        feats = loc.provider.for_paths([seq.records[k].rgb for k in keep])
        qs.append(np.asarray(loc.describe(feats), dtype=np.float32))
        truth += [start[seq.env_id] + seq.records[k].gt_micro for k in keep]
    q, truth = np.concatenate(qs), np.array(truth)
    extra = [db]
    if args.distractor_sets:
        for seq in ds.sequences(args.distractor_sets):
            feats = loc.provider.for_paths([r.rgb for r in seq.records[:: args.every]])
            extra.append(np.asarray(loc.describe(feats), dtype=np.float32))
    real = np.concatenate(extra)
    ev, offset = load_spectrum(args.spectrum)
    out = {
        "dataset": str(args.dataset),
        "backend": args.backend,
        "query_sets": args.sets,
        "distractor_sets": args.distractor_sets,
        "sizes": {},
    }
    sizes = sorted({len(db), len(real)} | {n for n in args.sizes if len(db) < n < len(real)})
    perm = np.random.default_rng(args.seed).permutation(len(real) - len(db)) + len(db)
    for size in sizes:
        x = real[np.concatenate([np.arange(len(db)), np.sort(perm[: size - len(db)])])]
        n = size - size % 8
        sets = {"real": (x, q, truth)}
        for noise in args.noise:
            lm = LatentMap(n, dim=x.shape[1], latent=x.shape[1], seed=0, spectrum=ev, offset=offset)
            sets[f"synthetic, noise {noise}"] = (lm.db, *lm.queries(len(q), noise=noise, seed=1))
        if size == len(db):
            iso = LatentMap(n, dim=x.shape[1], latent=64, seed=0)
            sets["isotropic latent 64, noise 0.5"] = (iso.db, *iso.queries(len(q), 0.5, seed=1))
        out["sizes"][str(size)] = {}
        for name, (xx, qq, tt) in sets.items():
            row = _ann_difficulty(xx, qq, tt, args.lists)
            out["sizes"][str(size)][name] = row
            print(size, name, json.dumps(row), flush=True)
    return out


def retrieval(args) -> dict:
    import faiss

    from topocli.search.index import MapIndex, SearchConfig
    from topocli.sim.large import LatentMap

    t0 = time.perf_counter()
    ev, offset = load_spectrum(args.spectrum)
    latent = args.latent or (args.dim if ev is not None else 64)
    lm = LatentMap(
        args.micro, dim=args.dim, latent=latent, seed=args.seed, spectrum=ev, offset=offset
    )
    q, truth = lm.queries(args.queries, noise=args.noise, seed=args.seed + 1)
    gen_s = time.perf_counter() - t0
    # exact: the baseline (one query at a time on one thread, and batched on every core)
    flat = faiss.IndexFlatIP(args.dim)
    flat.add(lm.db)
    t0 = time.perf_counter()
    _, top = flat.search(q, 1)
    batch_ms = (time.perf_counter() - t0) / len(q) * 1e3
    exact_top = top[:, 0]
    exact_r1 = float(np.mean(exact_top == truth))
    _one_thread()
    single = []
    for j in range(min(50, len(q))):
        t0 = time.perf_counter()
        flat.search(q[j : j + 1], 1)
        single.append((time.perf_counter() - t0) * 1e3)
    del flat

    def measure(index, **setting) -> dict:
        """One query at a time, then batched on one and ``--threads`` threads."""
        _one_thread()
        times, top1 = [], []
        for j in range(len(q)):
            t0 = time.perf_counter()
            ids, _ = index.search(q[j], 1)
            times.append((time.perf_counter() - t0) * 1e3)
            top1.append(ids[0])
        top1 = np.array(top1)
        t0 = time.perf_counter()
        index.search_batch(q, 1)
        batched = (time.perf_counter() - t0) / len(q) * 1e3
        t0 = time.perf_counter()
        index.search_batch(q, 1, threads=args.threads)
        batched_threads = (time.perf_counter() - t0) / len(q) * 1e3
        r1 = float(np.mean(top1 == truth))
        row = {
            **setting,
            "ms_per_query_mean": statistics.fmean(times),
            "ms_per_query_median": statistics.median(times),
            "ms_per_query_batched": batched,
            f"ms_per_query_batched_{args.threads}_threads": batched_threads,
            "r@1": r1,
            "of_exact_r@1": r1 / exact_r1 if exact_r1 else float("nan"),
            "same_top1_as_exact": float(np.mean(top1 == exact_top)),
            "speedup_vs_exact_single": statistics.median(single) / statistics.median(times),
        }
        print(json.dumps(row), flush=True)
        return row

    out = {
        "micro_nodes": args.micro,
        "dim": args.dim,
        "latent": latent,
        "spectrum": args.spectrum,
        "offset": offset,
        "noise": args.noise,
        "queries": len(q),
        "generate_s": gen_s,
        "exact": {
            "r@1": exact_r1,
            "ms_per_query_single_thread_median": statistics.median(single),
            "ms_per_query_batched_all_threads": batch_ms,
        },
    }
    # every code read (the default above index_above), by shortlist re-scored exactly
    if args.pq_shortlists:
        cfg = SearchConfig(index="pq", shortlist=max(args.pq_shortlists), pq=args.pq)
        t0 = time.perf_counter()
        index = MapIndex(lm.db, cfg, seed=args.seed)
        out["pq_index"] = {**index.info(), "build_s": time.perf_counter() - t0}
        out["pq"] = []
        for short in args.pq_shortlists:
            index.config = dataclasses.replace(cfg, shortlist=short)
            out["pq"].append(measure(index, shortlist=short))
        del index
    # an inverted file of codes, by lists probed
    if args.nprobe:
        faiss.omp_set_num_threads(args.build_threads)
        cfg = SearchConfig(
            index="ivfpq", nlist=args.nlist, shortlist=args.shortlist, pca=args.pca, pq=args.pq
        )
        t0 = time.perf_counter()
        index = MapIndex(lm.db, cfg, seed=args.seed)
        build_s = time.perf_counter() - t0
        out["index"] = {**index.info(), "build_s": build_s, "build_threads": args.build_threads}
        out["ivfpq"] = []
        for nprobe in args.nprobe:
            index._ivf.nprobe = nprobe
            out["ivfpq"].append(measure(index, nprobe=nprobe))
    return out


def grnn(args) -> dict:
    """GRNN's step on a grid graph of ``places`` places: the whole graph (the paper) against
    the k-hop window, on random node features (speed does not depend on trained weights)."""
    import torch
    from topocli_grnn import GRNNConfig, GRNNLocalizer

    from topocli.features.pca import PCAProjection, unit_rows
    from topocli.methods.subgraph import SubgraphStepper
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

    from topocli.api import Localizer, Prediction, StageTimer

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
    from topocli.backends import register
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
    r.add_argument("--latent", type=int, default=0, help="0: dim with a spectrum, else 64")
    r.add_argument("--spectrum", default=str(SPECTRUM), help="a spectrum file, or none")
    r.add_argument("--noise", type=float, default=1.0)
    r.add_argument("--queries", type=int, default=1000)
    r.add_argument("--nlist", type=int, default=0, help="0: 4·√N (auto_nlist)")
    r.add_argument("--shortlist", type=int, default=256)
    r.add_argument("--threads", type=int, default=2, help="faiss threads of the batched rows")
    r.add_argument("--pca", type=int, default=0)
    r.add_argument("--pq", default="auto")
    r.add_argument("--nprobe", type=int, nargs="*", default=[128, 512, 1024, 2048])
    r.add_argument("--pq-shortlists", type=int, nargs="*", default=[64, 256, 1024])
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
    sp = sub.add_parser("spectrum")
    ca = sub.add_parser("calibrate")
    for x in (sp, ca):
        x.add_argument("dataset", type=Path)
        x.add_argument("--backend", default="netvlad:kmeans-pca512")
    sets = lambda t: [x for x in t.split(",") if x]  # noqa: E731
    ca.add_argument("--sets", type=sets, default=["test", "test-night", "test-ph", "tr-t"])
    ca.add_argument("--every", type=int, default=2)
    ca.add_argument("--distractor-sets", type=sets, default=["train", "tr-a"])
    ca.add_argument("--sizes", type=int, nargs="*", default=[17_280], help="real map sizes")
    ca.add_argument("--lists", type=int, default=0, help="0: auto_nlist (4·√N)")
    ca.add_argument("--spectrum", default=str(SPECTRUM))
    ca.add_argument("--noise", type=float, nargs="+", default=[0.5, 1.0])
    w = sub.add_parser("workers")
    w.add_argument("data", type=Path)
    w.add_argument("--backends", type=lambda t: t.split(","), default=["hog", "mlf", "sad"])
    w.add_argument("--sets", type=lambda t: t.split(","), default=["test"])
    w.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    for s in (r, g, st, w, sp, ca):
        s.add_argument("--seed", type=int, default=0)
        s.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    if args.what == "stream-one":
        return stream_one(args.dataset, args.out)
    run = {
        "retrieval": retrieval,
        "grnn": grnn,
        "stream": stream,
        "workers": workers,
        "spectrum": spectrum,
        "calibrate": calibrate,
    }[args.what]
    doc = {"benchmark": f"scale-{args.what}", **run(args)}
    text = json.dumps(doc, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
