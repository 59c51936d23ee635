"""The same small compare on the CPU and on a GPU: do the devices agree, and how fast is each?

    python benchmarks/device_check.py [--device cuda] [--backends grnn:nogc,netvlad,...]
        [--out runs/device-check.json]

On the tiny world (generated, seed 0) every listed backend is trained briefly and run on the
``test`` set once per device. Reported per backend: the wall time on each device, the share of
frames whose top-1 micro node is the same on both, the largest difference of any metric, and
the largest difference of the top-5 scores. Float arithmetic differs between devices (other
kernels, other summation orders, TF32 off), so agreement is a number, not an equality; a
training run amplifies the differences over its epochs. Without the GPU it runs the CPU alone
and says so.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from topocli.data.native import load_dataset
from topocli.eval.compare import compare
from topocli.sim.toy_dataset import generate_toy_dataset

BACKENDS = (
    "mlf,netvlad:kmeans,netvlad,patchnetvlad:5,grnn:nogc,goln,stgln,csmg,tcgat,bovw,geocnn,s2g"
)
BRIEF = {"epochs": 3, "lr": 1e-3, "feature_dim": 32}
PARAMS = {
    "grnn": {**BRIEF, "gc_train": False},
    "goln": BRIEF,
    "stgln": BRIEF,
    "netvlad": {"image_size": 64, "clusters": 8, "epochs": 2, "queries_per_epoch": 24},
    "patchnetvlad": {"train": False},
    "csmg": {"epochs": 2, "anchors_per_epoch": 16, "batch_size": 8, "image_size": 64},
    "tcgat": {"image_size": 32, "pca_dim": 16, "pca_samples": 200, "epochs": 2, "clusters": 8,
              "dim": 32, "envs_per_epoch": 2, "queries_per_epoch": 24, "window": 3},
    "bovw": {"epochs": 3, "augment": 2},
    "geocnn": {"epochs": 2, "augment": 0},
    "s2g": {"epochs": 5},
}  # fmt: skip


def run(ds, spec: str, device: str) -> dict:
    frames: list = []

    def keep(_spec, runs):
        for r in runs:
            frames.extend(zip(r.ranking[:, 0].tolist(), r.scores[:, :5].tolist(), strict=True))

    t0 = time.perf_counter()
    doc = compare(ds, [spec], ["test"], params=PARAMS, seed=0, on_sequences=keep, device=device)
    seconds = time.perf_counter() - t0
    row = doc["backends"][0]
    metrics = (
        {k: v["mean"] for k, v in row["sets"]["test"]["metrics"].items()}
        if row["status"] == "ok"
        else {}
    )
    return {"status": row["status"], "error": row.get("error"), "seconds": seconds,
            "metrics": metrics, "frames": frames}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--backends", default=BACKENDS)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    gpu = (
        args.device.startswith("cuda")
        and torch.cuda.is_available()
        or (args.device == "mps" and torch.backends.mps.is_available())
    )
    devices = ["cpu", args.device] if gpu else ["cpu"]
    if not gpu:
        print(f"no {args.device} device on this machine: the CPU alone", file=sys.stderr)
    root = Path(tempfile.mkdtemp(prefix="topocli-device-check-")) / "ds"
    generate_toy_dataset(root, "tiny", seed=0)
    ds = load_dataset(root)
    report = {"devices": devices, "torch": torch.__version__, "backends": {}}
    print(f"{'backend':16} " + " ".join(f"{d + ' [s]':>10}" for d in devices)
          + ("  top-1 same  max |metric diff|  max |score diff|" if gpu else ""))  # fmt: skip
    for spec in args.backends.split(","):
        res = {d: run(ds, spec, d) for d in devices}
        entry = {d: {k: v for k, v in r.items() if k != "frames"} for d, r in res.items()}
        line = f"{spec:16} " + " ".join(f"{res[d]['seconds']:10.1f}" for d in devices)
        if gpu and all(r["status"] == "ok" for r in res.values()):
            a, b = res["cpu"]["frames"], res[args.device]["frames"]
            same = float(np.mean([x[0] == y[0] for x, y in zip(a, b, strict=True)]))
            mdiff = max(abs(res["cpu"]["metrics"][k] - res[args.device]["metrics"][k])
                        for k in res["cpu"]["metrics"])  # fmt: skip
            sdiff = float(
                max(np.abs(np.subtract(x[1], y[1])).max() for x, y in zip(a, b, strict=True))
            )
            entry["agreement"] = {
                "top1_same": same,
                "max_metric_diff": mdiff,
                "max_score_diff": sdiff,
            }
            line += f"  {same:10.3f}  {mdiff:17.4f}  {sdiff:16.2e}"
        elif any(r["status"] != "ok" for r in res.values()):
            line += "  " + "; ".join(f"{d}: {r['status']} {r['error']}" for d, r in res.items())
        print(line, flush=True)
        report["backends"][spec] = entry
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
