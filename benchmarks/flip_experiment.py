"""The flip experiment of the indoor-navigation thesis (§5.5.2 for the transfer CNN, §6.2.2 for
its geometric CNN): on each map, a "flipped" class of mirrored training images, half of them
trained on, the other half classified — Correct / Tricked / Missed. The thesis: Inception V3
transfer 0 % / 97.43 % / 2.57 %, its pooling-free CNN 99.7 % / 0 % / 0.3 %.

    python benchmarks/flip_experiment.py data/default --backends transfer,geocnn --envs 2 \\
        --param geocnn.augment=3 [--json out.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from topocli.backends import create_backend
from topocli.cli.common import parse_params
from topocli.data.native import load_dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--backends", default="transfer,geocnn")
    ap.add_argument("--set", default="test", help="the environments of this set")
    ap.add_argument("--envs", type=int, default=2, help="how many of them (first ones)")
    ap.add_argument("--param", action="append", default=[], help="TARGET.KEY=VALUE")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    ds = load_dataset(a.dataset)
    envs = list(dict.fromkeys(s.env_id for s in ds.sequences([a.set])))[: a.envs]
    params = parse_params(tuple(a.param))
    out = {"dataset": str(a.dataset), "set": a.set, "environments": envs, "rows": {}}
    for spec in a.backends.split(","):
        runs = []
        for env_id in envs:
            loc = create_backend(spec, seed=a.seed, params=params)
            res = loc.flip_experiment(ds.environments[env_id].graph)
            runs.append({"env": env_id, **res})
            print(spec, env_id, {k: res[k] for k in ("correct", "tricked", "missed", "seconds")})
        w = np.array([r["test_images"] for r in runs], dtype=float)
        out["rows"][spec] = {
            "runs": runs,
            **{
                k: float(np.average([r[k] for r in runs], weights=w))
                for k in ("correct", "tricked", "missed")
            },
        }
    for spec, row in out["rows"].items():
        print(
            f"{spec}: correct {row['correct']:.3f}, tricked {row['tricked']:.3f}, "
            f"missed {row['missed']:.3f}"
        )
    if a.json:
        a.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
