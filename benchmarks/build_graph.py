"""Benchmark: build-graph on a 256 x 256 x 64 two-storey, 32-room voxel map (0.1 m voxels).

Reports the wall time of each stage (distance transform, thinning with repair, classification,
edges) over repeated runs, and the graph it produced. Target: under 10 s in all on 2 cores.

    .venv/bin/python benchmarks/build_graph.py [--repeats 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from topocli.graph.voxels import VoxelGraphParams, build_voxel_graph
from topocli.sim.floorplan import multi_room_map


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    occ = multi_room_map((64, 256, 256), 0.1, rooms=(4, 4), storeys=2, seed=0)
    runs = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        g = build_voxel_graph(occ, VoxelGraphParams())
        runs.append({"total_s": time.perf_counter() - t0, **g.build_timings})
    keys = list(runs[0])
    summary = {
        k: {
            "median": float(np.median([r[k] for r in runs])),
            "min": float(min(r[k] for r in runs)),
            "max": float(max(r[k] for r in runs)),
        }
        for k in keys
    }
    doc = {
        "benchmark": "build-graph voxels 256x256x64",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "occupied_fraction": float(occ.occupied.mean()),
        "graph": {
            "macro_nodes": g.n_macro,
            "edges": len(g.edges),
            "skeleton_voxels": g.meta["skeleton_voxels"],
            "repaired": g.meta["repaired_components"],
            "coverage_max_m": g.meta["coverage_max_m"],
        },
        "seconds": summary,
    }
    for k, v in summary.items():
        print(f"{k:>20}: median {v['median']:.2f} s (min {v['min']:.2f}, max {v['max']:.2f})")
    print(f"graph: {g.n_macro} macro nodes, {len(g.edges)} edges")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(doc, fh, indent=2)


if __name__ == "__main__":
    main()
