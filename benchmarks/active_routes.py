"""Does a next-best-view planner transfer to a new route? Per scene, train the planner on the
first flight of a set and test it on that flight and on the scene's second flight (the same
condition), random moves beside it (docs/results.md, "Table 1's multi-view rows").

    python benchmarks/active_routes.py data/default --backend s2g --set test --step 0.4
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from topocli.active import ActiveConfig, Environment, evaluate, train_planner
from topocli.cli.active import _routes
from topocli.data.native import load_dataset
from topocli.eval.metrics import paired_difference


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--backend", default="s2g")
    ap.add_argument("--set", default="test")
    ap.add_argument("--step", type=float, default=0.4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="JSON file for the summary")
    a = ap.parse_args()
    cfg = ActiveConfig(step=a.step)
    envs = _routes(load_dataset(a.dataset), a.backend, None, {}, a.seed, [a.set])
    rng = np.random.default_rng(a.seed)
    rows = {k: {"random": [], "nbv": []} for k in ("same flight", "other flight")}
    for graph, routes in envs.values():
        if len(routes) < 2:
            continue
        q = train_planner(Environment(graph, routes[:1], cfg), cfg.episodes, rng)
        policies = {
            "random": lambda s, g: int(g.integers(cfg.actions)),
            "nbv": lambda s, g, q=q: q.act(s, g, 0.0),
        }
        for name, tested in (("same flight", routes[:1]), ("other flight", routes[1:2])):
            res = evaluate(Environment(graph, tested, cfg), policies, cfg.test_episodes, a.seed)
            for k in policies:
                rows[name][k].append(res[k])
    out = {}
    for name, r in rows.items():
        p = paired_difference([x["hits"] for x in r["nbv"]], [x["hits"] for x in r["random"]])
        out[name] = {
            "random": float(np.mean([x["top1"] for x in r["random"]])),
            "nbv": float(np.mean([x["top1"] for x in r["nbv"]])),
            **{k: p[k] for k in ("diff", "ci_low", "ci_high", "p_mcnemar", "envs")},
        }
        o = out[name]
        print(
            f"{name}: random {o['random']:.3f}, NBV {o['nbv']:.3f}, NBV − random "
            f"{o['diff']:+.3f} ({o['ci_low']:+.3f} … {o['ci_high']:+.3f}, McNemar p "
            f"{o['p_mcnemar']:.2g}, {o['envs']} scenes)"
        )
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
