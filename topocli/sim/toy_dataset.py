"""Writes toy-world datasets in the native format: the ``toy`` preset of ``topocli simulate``,
and single-environment graphs of any size for ``topocli bench``.

Evaluation sets follow §IV-A of Felicioni et al., "Vision-based Topological Localization for MAVs",
with appearance styles: style A for ``train``, ``tr-t`` (same worlds, new flights) and ``tr-a`` (new
worlds); style B for ``test``; style C (dim, warm light, noisier sensor) for ``test-shift``, one
larger world.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from topocli.core.images import write_frame_images
from topocli.core.occupancy import Occupancy
from topocli.data.native import DatasetWriter, frame_row
from topocli.graph.io import save_graph
from topocli.graph.model import TopoGraph
from topocli.sim.toy import (
    RES,
    STYLES,
    Camera,
    ToyWorld,
    label_frame,
    make_world,
    random_flight,
    render,
)


@dataclass(frozen=True)
class ToyPreset:
    image_size: int = 64
    places: tuple[int, int] = (12, 16)  # min, max places per world
    train_worlds: int = 3
    flights_per_train_world: int = 2
    tra_worlds: int = 2
    test_worlds: int = 2
    shift_places: int = 25
    frames_per_flight: int = 60


TOY_PRESETS = {
    "toy": ToyPreset(),
    "tiny": ToyPreset(
        image_size=32,
        places=(6, 8),
        train_worlds=1,
        flights_per_train_world=1,
        tra_worlds=1,
        test_worlds=1,
        shift_places=9,
        frames_per_flight=24,
    ),
}


def world_occupancy(world: ToyWorld, height_m: float | None = None) -> Occupancy:
    """Extrude the 2D maze into (z, y, x) voxels: walls full height, floor and ceiling slabs."""
    h = height_m or world.ceiling_h
    nz = int(round(h / RES)) + 2
    occ = np.repeat((~world.free)[None, :, :], nz, axis=0)
    occ[0] = True
    occ[-1] = True
    return Occupancy(occ, RES, np.array([0.0, 0.0, -RES]))


def write_world_graph(
    world: ToyWorld,
    graph_dir: Path,
    cam: Camera,
    rng: np.random.Generator,
    env_id: str,
    views: int = 4,
) -> TopoGraph:
    """Render every micro view of ``world`` into ``graph_dir/images`` and save graph.json."""
    macros, edges = world.graph_parts(views=views)
    img_dir = graph_dir / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    for m in macros:
        new_views = []
        for v in m.views:
            stem = f"{m.id:03d}_{v.id - m.views[0].id}"
            files = write_frame_images(
                img_dir, stem, *render(world, (*m.position, v.yaw), cam, rng)
            )
            new_views.append(
                type(v)(v.id, v.macro, v.yaw, files["rgb"], files["depth"], files["semantics"])
            )
        m.views = new_views
    meta = {
        "source": "toy",
        "environment": env_id,
        "style": world.style.name,
        "spacing_m": world.spacing,
        "camera": cam.intrinsics(),
    }
    graph = TopoGraph(
        macros, edges, meta=meta, root=graph_dir, source=str(graph_dir / "graph.json")
    )
    save_graph(graph, graph_dir)
    return graph


def write_flight(
    world: ToyWorld,
    graph: TopoGraph,
    seq_dir: Path,
    cam: Camera,
    rng: np.random.Generator,
    n_frames: int,
    views: int = 4,
) -> list[dict]:
    """Render a random flight into ``seq_dir/images``; return frames.csv rows."""
    img_dir = seq_dir / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for k, pose in enumerate(random_flight(world, rng, n_frames)):
        files = write_frame_images(img_dir, f"{k:05d}", *render(world, pose, cam, rng))
        gt_micro, gt_macro = label_frame(world, graph.positions, graph.micro_yaw, views, pose)
        rows.append(frame_row(k, pose, files, gt_micro, gt_macro))
    return rows


def generate_toy_dataset(
    out: Path,
    preset: str = "toy",
    seed: int = 0,
    image_size: int | None = None,
    frames_per_flight: int | None = None,
    progress=None,
) -> Path:
    """Write a complete toy dataset into ``out`` (an empty or fresh directory)."""
    p = TOY_PRESETS[preset]
    size = image_size or p.image_size
    n_frames = frames_per_flight or p.frames_per_flight
    cam = Camera(size)
    root = np.random.SeedSequence(seed)
    writer = DatasetWriter(
        out,
        name=f"toy-{preset}",
        recall_radius_m=1.0,
        source="toy",
        preset=preset,
        seed=seed,
        image_size=size,
        camera=cam.intrinsics(),
    )
    writer.doc["ground_truth"] = {"policy": "nearest-visible-node", "unmatched": "excluded"}
    plan: list[tuple[str, str, int, list[tuple[str, int]]]] = []  # env, style, places, flights
    size_rng = np.random.default_rng(root.spawn(1)[0])
    for k in range(p.train_worlds):
        flights = [("train", n_frames)] * p.flights_per_train_world + [("tr-t", n_frames)]
        plan.append(
            (f"train-{k:03d}", "A", int(size_rng.integers(p.places[0], p.places[1] + 1)), flights)
        )
    for k in range(p.tra_worlds):
        plan.append(
            (
                f"tra-{k:03d}",
                "A",
                int(size_rng.integers(p.places[0], p.places[1] + 1)),
                [("tr-a", n_frames)],
            )
        )
    for k in range(p.test_worlds):
        plan.append(
            (
                f"test-{k:03d}",
                "B",
                int(size_rng.integers(p.places[0], p.places[1] + 1)),
                [("test", n_frames)],
            )
        )
    plan.append(("shift-000", "C", p.shift_places, [("test-shift", 2 * n_frames)]))
    total = len(plan)
    for e, (env_id, style, n_places, flights) in enumerate(plan):
        rng = np.random.default_rng(root.spawn(1)[0])
        world = make_world(rng, n_places=n_places, style=STYLES[style])
        env_dir = writer.env_dir(env_id)
        graph = write_world_graph(world, env_dir / "graph", cam, rng, env_id)
        world_occupancy(world).save(env_dir / "occupancy.npz")
        writer.add_environment(env_id, has_occupancy=True, style=style)
        for f, (split, nf) in enumerate(flights):
            seq_id = f"seq-{f:03d}"
            rows = write_flight(world, graph, writer.sequence_dir(env_id, seq_id), cam, rng, nf)
            writer.add_sequence(env_id, seq_id, split, rows)
        if progress:
            progress(e + 1, total)
    writer.finish()
    return out
