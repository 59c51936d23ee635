"""Benchmark: simulator frames per second, rendering alone and including PNG writing
(RGB + 16-bit depth + semantics), at 128² and 224², in one process of a style-A scene.

    .venv/bin/python benchmarks/simulate.py [--frames 200] [--json out.json]

Target: >= 100 frames/s at 128² on 2 cores including writing (the preset generator runs one
process per core, so the per-process rate times the cores used is the throughput).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from topocli.core.images import write_frame_images
from topocli.sim.flight import FlightPlanner
from topocli.sim.render import Camera, PybulletScene
from topocli.sim.scene import STYLES, generate_scene, scene_occupancy


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    spec = generate_scene(rng, STYLES["A"])
    doc = {
        "benchmark": "simulate frames/s",
        "machine": {"cpus": os.cpu_count()},
        "objects": len(spec.parts),
        "sizes": {},
    }
    with PybulletScene(spec) as scene, tempfile.TemporaryDirectory() as tmp:
        occ = scene_occupancy(spec)
        poses = FlightPlanner(occ).fly(rng, args.frames)
        doc["bodies"] = len(scene.body_class)
        for size in (128, 224):
            cam = Camera(size)
            scene.render(poses[0], cam)
            t0 = time.perf_counter()
            for pose in poses:
                scene.render(pose, cam)
            render_s = (time.perf_counter() - t0) / len(poses)
            t0 = time.perf_counter()
            for k, pose in enumerate(poses):
                write_frame_images(Path(tmp), f"{size}_{k:05d}", *scene.render(pose, cam))
            total_s = (time.perf_counter() - t0) / len(poses)
            doc["sizes"][size] = {
                "render_ms": render_s * 1e3,
                "render_write_ms": total_s * 1e3,
                "fps_one_process": 1 / total_s,
                "fps_render_only": 1 / render_s,
            }
            print(
                f"{size}²: render {render_s * 1e3:.2f} ms, render+write {total_s * 1e3:.2f} ms "
                f"-> {1 / total_s:.0f} frames/s per process ({1 / render_s:.0f} render only)"
            )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(doc, fh, indent=2)


if __name__ == "__main__":
    main()
