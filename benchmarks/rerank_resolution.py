"""Does geometric re-ranking help, and does the feature-map resolution matter?

Training-free NetVLAD (k-means clusters and WPCA on each map's own images) with and without
Patch-NetVLAD's top-5 re-ranking, at two backbone input sizes (256² → 8 × 8 ``block15`` maps,
512² → 16 × 16), on a few environments of one set. ``netvlad:pca512`` is the retrieval that
``patchnetvlad:5`` re-ranks (the same WPCA), so the difference of those two rows is the
re-ranking alone.

    python benchmarks/rerank_resolution.py data/default --set test \
        --envs test-000,test-001,test-002 --sizes 256,512 --json out.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from topocli.backends import BackendSpec, backend_class
from topocli.data.native import load_dataset
from topocli.eval.runner import evaluate, run_backend

ROWS = (
    ("netvlad:kmeans", {}),
    ("netvlad:pca512", {"train": False}),
    ("patchnetvlad:5", {"train": False}),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--set", dest="split", default="test")
    ap.add_argument("--envs", required=True, help="comma-separated environment ids")
    ap.add_argument("--sizes", default="256,512")
    ap.add_argument("--backends", default=",".join(r[0] for r in ROWS))
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    ds = load_dataset(a.dataset)
    keep = a.envs.split(",")
    ds.environments = {k: v for k, v in ds.environments.items() if k in keep}
    seqs = ds.sequences([a.split])
    out = {}
    for size in (int(s) for s in a.sizes.split(",")):
        for spec, extra in (r for r in ROWS if r[0] in a.backends.split(",")):
            parsed = BackendSpec.parse(spec)
            cls = backend_class(parsed.name)
            backend = cls(cls.config_for(parsed.variant, {"image_size": size, **extra}), seed=0)
            t0 = time.perf_counter()
            run = run_backend(backend, ds, seqs, spec=spec)
            m = evaluate(ds, run, [a.split])[a.split]["metrics"]
            key = f"{spec}@{size}"
            out[key] = {k: round(m[k]["mean"], 3) for k in ("mna", "oha", "r@5")}
            out[key]["seconds"] = round(time.perf_counter() - t0, 1)
            print(key, out[key], flush=True)
    if a.json:
        a.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
