"""The two-level bootstrap of the confidence intervals: the vectorised draw topocli uses
against a reference that loops over draws and environments, timed in the same run on the same
hits, with the intervals both give.

    python benchmarks/bootstrap.py --reps 2000 --repeats 5
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from topocli.eval.metrics import two_level_bootstrap

# (environments, frames each): one map of a real loop, a benchmark's 10 test scenes, the
# property tests' small worlds
SHAPES = [(1, 1200), (10, 200), (30, 400), (5, 8)]


def reference(per_env: list[np.ndarray], reps: int, seed: int) -> np.ndarray:
    """One draw at a time: environments, then each drawn environment's frames."""
    rng = np.random.default_rng(seed)
    sizes = [len(x) for x in per_env]
    out = np.empty(reps)
    for r in range(reps):
        envs = rng.integers(0, len(sizes), size=len(sizes))
        out[r] = np.mean([per_env[e][rng.integers(0, sizes[e], sizes[e])].mean() for e in envs])
    return out


def best_of(f, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print(
        "| environments × frames | loop (ms) | vectorised (ms) | ratio | 95 % interval, loop | vectorised |"
    )
    print("|---|---:|---:|---:|---|---|")
    for n, k in SHAPES:
        hits = [(rng.random(k) < 0.6).astype(np.float64) for _ in range(n)]
        ref = best_of(lambda h=hits: reference(h, args.reps, 0), args.repeats)
        vec = best_of(lambda h=hits: two_level_bootstrap(h, args.reps, 0), args.repeats)
        a = np.quantile(reference(hits, args.reps, 0), [0.025, 0.975])
        b = np.quantile(two_level_bootstrap(hits, args.reps, 0), [0.025, 0.975])
        print(f"| {n} × {k} | {ref * 1e3:.1f} | {vec * 1e3:.1f} | {ref / vec:.1f}× | "
              f"{a[0]:.3f} … {a[1]:.3f} | {b[0]:.3f} … {b[1]:.3f} |")  # fmt: skip


if __name__ == "__main__":
    main()
