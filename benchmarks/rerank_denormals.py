"""Subnormal floats on the patch path: patch-descriptor time with and without flushing them.

The soft assignment's sharpness α = 100 drives many assignments below float32's normal range;
products with them are subnormal and take a slow microcode path on x86. This script prepares a
training-free ``patchnetvlad:5`` on a dataset's first map (k-means and WPCA on that map), then
times :meth:`GeometricVerifier.describe` on query maps with flushing on (what topocli does) and
off, interleaved, and checks that both give the same descriptors.

    python benchmarks/rerank_denormals.py data/rtabmap-loop --queries 5 --repeats 3
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time

import numpy as np
import torch

import topocli.methods.layers.patches as patches
from topocli.backends import create_backend
from topocli.data.native import load_dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--queries", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    ds = load_dataset(args.dataset)
    seq = [s for s in ds.sequences() if s.split != "train"][0]
    b = create_backend("patchnetvlad:5", params={"patchnetvlad": {"train": False}})
    b.prepare(ds.environments[seq.env_id].graph)
    qmaps = [
        b.query_map(seq.frame(k))[0].reshape(b.map_shape)
        for k in np.linspace(0, len(seq) - 1, args.queries).astype(int)
    ]
    flushing = patches.flush_denormals
    times: dict[str, list[float]] = {"flush": [], "no flush": []}
    outs: dict[str, list] = {}
    for _ in range(args.repeats):
        for mode in times:
            if mode == "flush":
                patches.flush_denormals = flushing
            else:
                torch.set_flush_denormal(False)
                patches.flush_denormals = contextlib.nullcontext
            t0 = time.perf_counter()
            outs[mode] = [b.verifier.describe(q) for q in qmaps]
            times[mode].append((time.perf_counter() - t0) / len(qmaps))
    patches.flush_denormals = flushing
    diff = max(
        float(np.abs(a - c).max())
        for qa, qc in zip(outs["flush"], outs["no flush"], strict=True)
        for a, c in zip(qa, qc, strict=True)
    )
    res = {
        "map": list(b.map_shape),
        "ms_per_map": {m: 1e3 * float(np.median(v)) for m, v in times.items()},
        "max_abs_difference": diff,
    }
    res["speedup"] = res["ms_per_map"]["no flush"] / res["ms_per_map"]["flush"]
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
