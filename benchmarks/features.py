"""Benchmark: ``features extract`` end to end (decode + resize + forward + cache write) versus the
bare backbone forward on the same, already decoded batches, in the same run and the same
parallel scheme (:attr:`FeatureExtractor.pipelines`; the one-batch-at-a-time forward on all cores
is reported beside it); plus what float16 storage loses.

    .venv/bin/python benchmarks/features.py [--images 256] [--json out.json]

Both are timed ``--repeats`` times, interleaved, and the medians compared (one timing of about
a second on a shared 2-core machine varies by ±10 %).

Target: end-to-end throughput >= 85 % of the bare forward at 128² and 224².
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from topocli.core.images import read_rgb, write_rgb
from topocli.features.cache import FeatureCache
from topocli.features.extract import FeatureExtractor, FeatureSpec
from topocli.sim.toy import STYLES, Camera, make_world, random_flight, render


def make_images(root: Path, n: int, size: int) -> list[Path]:
    rng = np.random.default_rng(0)
    world = make_world(rng, n_places=25, style=STYLES["A"])
    cam = Camera(size)
    paths = []
    for k, pose in enumerate(random_flight(world, rng, n)):
        p = root / f"{k:05d}.png"
        write_rgb(p, render(world, pose, cam, rng)[0])
        paths.append(p)
    return paths


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 224])
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    doc = {"benchmark": "features extract vs bare forward", "cpus": os.cpu_count(), "sizes": {}}
    for size in args.sizes:
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp)
            paths = make_images(root, args.images, size)
            ex = FeatureExtractor(FeatureSpec(), batch_size=32)
            decoded = np.stack([read_rgb(p) for p in paths])
            ex.forward(decoded[:32])  # warm-up
            bares, e2es, serial = [], [], []
            for rep in range(args.repeats):  # interleaved, so both see the same machine state
                t0 = time.perf_counter()  # the bare network, in the extractor's own parallel scheme
                for _ in ex.map_batches(
                    range(0, len(decoded), 32),
                    lambda s, ex=ex, d=decoded: ex.forward(d[s : s + 32]),
                ):
                    pass
                bares.append(time.perf_counter() - t0)
                t0 = time.perf_counter()  # one batch at a time on all cores, for reference
                for s in range(0, len(decoded), 32):
                    ex.forward(decoded[s : s + 32])
                serial.append(time.perf_counter() - t0)
                if rep:
                    shutil.rmtree(root / ".topocli-cache")
                cache = FeatureCache(root, ex, dtype="float16")
                t0 = time.perf_counter()  # what `features extract` does: compute and store
                cache.ensure(paths)
                e2es.append(time.perf_counter() - t0)
            bare, e2e = float(np.median(bares)), float(np.median(e2es))
            t0 = time.perf_counter()
            cache2 = FeatureCache(root, ex, dtype="float16")
            f16 = cache2.get(paths)  # a backend's read: index, fingerprints, gather
            hit = time.perf_counter() - t0
            f32 = ex.extract(paths)
            rel = float(np.linalg.norm(f16 - f32) / np.linalg.norm(f32))
            nn16 = np.argsort(-(f16 @ f16.T - np.eye(len(f16)) * 1e9), axis=1)[:, 0]
            nn32 = np.argsort(-(f32 @ f32.T - np.eye(len(f32)) * 1e9), axis=1)[:, 0]
            doc["sizes"][size] = {
                "bare_images_per_s": len(paths) / bare,
                "bare_one_batch_at_a_time_images_per_s": len(paths) / float(np.median(serial)),
                "pipelines": ex.pipelines,
                "end_to_end_images_per_s": len(paths) / e2e,
                "ratio": bare / e2e,
                "ratio_per_repeat": [b / e for b, e in zip(bares, e2es, strict=True)],
                "cache_hit_s": hit,
                "fp16_relative_error": rel,
                "fp16_same_nearest_neighbour": float(np.mean(nn16 == nn32)),
                "dims": int(f32.shape[1]),
            }
            r = doc["sizes"][size]
            print(
                f"{size}²: bare {r['bare_images_per_s']:.0f} img/s "
                f"(one batch at a time: {r['bare_one_batch_at_a_time_images_per_s']:.0f}), end-to-end {r['end_to_end_images_per_s']:.0f} img/s "
                f"({100 * r['ratio']:.0f} %), cache hit {hit:.2f} s for {len(paths)} images, "
                f"fp16 rel. error {rel:.1e}, same nearest neighbour {100 * r['fp16_same_nearest_neighbour']:.1f} %"
            )
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
