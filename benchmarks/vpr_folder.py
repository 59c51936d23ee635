"""Write a two-traversal place-recognition folder (VPR-Bench layout: ref/, query/, position
CSVs) from one environment of a topocli dataset: some of its sequences become the reference
traversal, another the query traversal. Used for the `topocli import vpr` example in
docs/results.md:

    python benchmarks/vpr_folder.py data/default --env shift-000 \
        --ref seq-000,seq-001 --query seq-002 --out vpr
"""

from __future__ import annotations

import argparse
import csv
import shutil
from pathlib import Path

from topocli.data.native import load_dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--env", required=True)
    ap.add_argument("--ref", required=True, help="comma-separated sequence ids")
    ap.add_argument("--query", required=True, help="comma-separated sequence ids")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    env = load_dataset(a.dataset).environments[a.env]
    seqs = {s.id: s for s in env.sequences}
    if a.out.exists():
        shutil.rmtree(a.out)
    for folder, ids in (("ref", a.ref.split(",")), ("query", a.query.split(","))):
        (a.out / folder).mkdir(parents=True)
        with open(a.out / f"{folder}.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["image", "x", "y", "z"])
            for sid in ids:
                for r in seqs[sid].records:
                    name = f"{sid}_{r.index:05d}{r.rgb.suffix}"
                    shutil.copyfile(r.rgb, a.out / folder / name)
                    w.writerow([name, *r.pose[:3]])
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
