"""Benchmark: ``features extract`` end to end (decode + resize + forward + cache write) versus the
bare backbone forward on the same, already decoded batches, in the same run; plus what float16
storage loses.

    .venv/bin/python benchmarks/features.py [--images 256] [--json out.json]

Target: end-to-end throughput >= 85 % of the bare forward at 128² and 224².
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from topocli.data.images import read_rgb, write_rgb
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
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    doc = {"benchmark": "features extract vs bare forward", "cpus": os.cpu_count(), "sizes": {}}
    for size in (128, 224):
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp)
            paths = make_images(root, args.images, size)
            ex = FeatureExtractor(FeatureSpec(), batch_size=32)
            decoded = np.stack([read_rgb(p) for p in paths])
            ex.forward(decoded[:32])  # warm-up
            t0 = time.perf_counter()
            for s in range(0, len(decoded), 32):
                ex.forward(decoded[s : s + 32])
            bare = time.perf_counter() - t0
            cache = FeatureCache(root, ex, dtype="float16")
            t0 = time.perf_counter()
            f16 = cache.get(paths)
            e2e = time.perf_counter() - t0
            t0 = time.perf_counter()
            cache2 = FeatureCache(root, ex, dtype="float16")
            cache2.get(paths)
            hit = time.perf_counter() - t0
            f32 = ex.extract(paths)
            rel = float(np.linalg.norm(f16 - f32) / np.linalg.norm(f32))
            nn16 = np.argsort(-(f16 @ f16.T - np.eye(len(f16)) * 1e9), axis=1)[:, 0]
            nn32 = np.argsort(-(f32 @ f32.T - np.eye(len(f32)) * 1e9), axis=1)[:, 0]
            doc["sizes"][size] = {
                "bare_images_per_s": len(paths) / bare,
                "end_to_end_images_per_s": len(paths) / e2e,
                "ratio": bare / e2e,
                "cache_hit_s": hit,
                "fp16_relative_error": rel,
                "fp16_same_nearest_neighbour": float(np.mean(nn16 == nn32)),
                "dims": int(f32.shape[1]),
            }
            r = doc["sizes"][size]
            print(
                f"{size}²: bare {r['bare_images_per_s']:.0f} img/s, end-to-end {r['end_to_end_images_per_s']:.0f} img/s "
                f"({100 * r['ratio']:.0f} %), cache hit {hit:.2f} s for {len(paths)} images, "
                f"fp16 rel. error {rel:.1e}, same nearest neighbour {100 * r['fp16_same_nearest_neighbour']:.1f} %"
            )
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
