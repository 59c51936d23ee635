"""Aligned traversals from the simulator: one indoor scene, one flight rendered twice — as the
map (the scene as built) and as the query under a changed condition (``night``: dim light;
``season``: furniture moved) — so that query frame i was taken where map frame i was. The two
folders import with ``topocli import aligned`` (frame i = i, ±k), the setting sequence matching
(SeqSLAM) is made for: a single route driven twice.

    python benchmarks/aligned_sim.py OUT --frames 400 --condition night --seed 3
    topocli import aligned --map OUT/map --query OUT/night --tolerance-frames 2 --out data/aligned
"""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

import cv2
import numpy as np

from topocli.sim.flight import FlightPlanner
from topocli.sim.indoor import STYLES, _draw_layout
from topocli.sim.render import Camera, PybulletScene
from topocli.sim.scene import condition_variant


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--condition", default="night", help="night or season")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--size", type=int, default=128)
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    task = {"env": "aligned", "style": "B", "band": None}
    spec, occ, _, _ = _draw_layout(task, rng, STYLES["B"])
    cam = Camera(a.size)
    poses: list = []
    planner = FlightPlanner(occ)
    while len(poses) < a.frames:  # consecutive flights of at most 150 frames, one route
        leg = planner.fly(rng, min(150, a.frames - len(poses)))
        if leg is not None:
            poses += leg
    with contextlib.ExitStack() as stack:
        day = stack.enter_context(PybulletScene(spec))
        changed = condition_variant(spec, STYLES["B"], rng, a.condition)
        other = day if changed.parts is spec.parts else stack.enter_context(PybulletScene(changed))
        if changed.parts is spec.parts:  # light only: relight the same scene
            from topocli.sim.indoor import _Relit

            other = _Relit(day, changed)
        for name, world in (("map", day), (a.condition, other)):
            d = a.out / name
            d.mkdir(parents=True, exist_ok=True)
            for k, pose in enumerate(poses):
                rgb = world.render(pose, cam)[0]
                cv2.imwrite(str(d / f"{k:05d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    print(f"{len(poses)} frames: {a.out / 'map'}, {a.out / a.condition}")


if __name__ == "__main__":
    main()
