"""``topocli simulate`` presets built on pybullet: procedural indoor scenes, skeleton graphs with
rendered micro views, MAV flights, and the evaluation sets of §IV-A of Felicioni et al.,
"Vision-based Topological Localization for MAVs".

Every environment is generated from its own seed (spawned from ``--seed`` by its index), in a
worker process with its own pybullet client, so the output is byte-identical for a seed whatever
the number of workers.
"""

from __future__ import annotations

import contextlib
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from topocli.core.images import write_frame_images
from topocli.core.storage import write_json_atomic
from topocli.data.labels import label_pose, views_per_macro
from topocli.data.native import DatasetWriter, frame_row
from topocli.graph.io import save_graph
from topocli.graph.model import MicroNode, TopoGraph
from topocli.graph.voxels import VoxelGraphParams, build_voxel_graph
from topocli.sim.flight import FlightPlanner
from topocli.sim.pool import map_tasks, register_results
from topocli.sim.render import FAR, NEAR, Camera, PybulletScene
from topocli.sim.scene import (
    CLASSES,
    CONDITIONS,
    STYLES,
    SceneSpec,
    condition_variant,
    generate_scene,
    scene_occupancy,
)

# Merge radius and edge length give the MAV paper's graph density (70 ± 10 micro nodes a scene,
# §IV-A) on the footprints of topocli.sim.scene.STYLES.
GRAPH_PARAMS = VoxelGraphParams(
    clearance=0.35, merge_radius=1.8, max_edge_length=5.0, coverage_radius=2.0
)
MAX_FLIGHT_FRAMES = 150
MAX_LAYOUT_TRIES = 25  # layouts drawn per scene to land its graph in the preset's density band


@dataclass(frozen=True)
class IndoorPreset:
    image_size: int = 128
    train_scenes: int = 3
    tra_scenes: int = 2
    test_scenes: int = 2
    frames_per_scene: int = 120  # training frames per scene (flights of <= 150 frames)
    trt_frames: int = 60  # tr-t frames per training scene
    eval_frames: int = 60  # frames per tr-a / test scene
    shift_frames: int = 120
    trt_scenes: int | None = None  # training scenes that get tr-t flights (default: all)
    ph_frames: int = 60  # test-ph: one small scene of style P (0: no test-ph set)
    condition_frames: int = 30  # per test scene and condition (test-night, test-season; 0: none)
    micro_band: tuple[int, int] | None = (56, 84)  # micro nodes a scene (styles A and B)
    ph_band: tuple[int, int] | None = (40, 56)  # micro nodes of the test-ph scene
    train_style: str = "A"  # style of the train and tr-a scenes ("R": randomised per scene)


INDOOR_PRESETS: dict[str, IndoorPreset] = {
    # six training scenes (tr-t in three): enough for the graph localizers' brief demo training
    # to hold out one scene for validation and still learn from five
    "demo": IndoorPreset(train_scenes=6, trt_scenes=3),
    "default": IndoorPreset(
        train_scenes=100,
        tra_scenes=10,
        test_scenes=10,
        frames_per_scene=400,
        trt_frames=100,
        eval_frames=200,
        shift_frames=400,
        trt_scenes=10,
        ph_frames=356,
        condition_frames=100,
    ),
    # default with domain-randomised training scenes (style R) for train, tr-t and tr-a; the
    # seeds are drawn in the same order, so every test set (test, test-ph, test-night,
    # test-season, test-shift) is the very same as default's: the experiment on training
    # diversity
    "paper": IndoorPreset(
        image_size=512,
        train_scenes=400,
        tra_scenes=20,
        test_scenes=20,
        frames_per_scene=390,
        trt_frames=410,
        eval_frames=300,
        shift_frames=356,
        trt_scenes=20,
        ph_frames=356,
        condition_frames=150,
    ),
}


# default with domain-randomised training scenes (style R) for train, tr-t and tr-a; the seeds
# are drawn in the same order, so every test set (test, test-ph, test-night, test-season,
# test-shift) is the very same as default's: the experiment on training diversity
INDOOR_PRESETS["diverse"] = replace(INDOOR_PRESETS["default"], train_style="R")


def plan_environments(preset: IndoorPreset, seed: int) -> list[dict]:
    """One task per environment: id, style, seed, density band, flights [(split, frames,
    condition)] — condition None, or one of scene.CONDITIONS for the condition-change sets."""
    ph = 1 if preset.ph_frames > 0 else 0
    seeds = np.random.SeedSequence(seed).spawn(
        preset.train_scenes + preset.tra_scenes + preset.test_scenes + 1 + ph
    )
    tasks = []

    def flights(split: str, total: int, condition: str | None = None) -> list[tuple]:
        if total <= 0:
            return []
        n = max(1, math.ceil(total / MAX_FLIGHT_FRAMES))
        return [(split, total // n + (1 if k < total % n else 0), condition) for k in range(n)]

    def test_flights(i: int) -> list[tuple]:
        out = flights("test", preset.eval_frames)
        for c in CONDITIONS:
            out += flights(f"test-{c}", preset.condition_frames, c)
        return out

    trt = preset.train_scenes if preset.trt_scenes is None else preset.trt_scenes
    groups = [  # (environment prefix, style, scenes, flights of scene i) in seed order
        (
            "train",
            preset.train_style,
            preset.train_scenes,
            lambda i: (
                flights("train", preset.frames_per_scene)
                + (flights("tr-t", preset.trt_frames) if i < trt else [])
            ),
        ),
        (
            "tra",
            preset.train_style,
            preset.tra_scenes,
            lambda i: flights("tr-a", preset.eval_frames),
        ),
        ("test", "B", preset.test_scenes, test_flights),
        ("shift", "C", 1, lambda i: flights("test-shift", preset.shift_frames)),
        ("ph", "P", ph, lambda i: flights("test-ph", preset.ph_frames)),
    ]
    for prefix, style, n, make in groups:
        band = {"C": None, "P": preset.ph_band}.get(style, preset.micro_band)
        for i in range(n):
            tasks.append(
                {
                    "env": f"{prefix}-{i:03d}",
                    "style": style,
                    "seed": seeds[len(tasks)],
                    "band": band,
                    "flights": make(i),
                }
            )
    return tasks


class _Relit:
    """A pybullet scene rendered under another spec's light (the night condition): the same
    bodies and textures, so no second scene is loaded."""

    def __init__(self, scene: PybulletScene, lit: SceneSpec):
        self.scene, self.lit = scene, lit

    def render(self, pose, cam):
        base = self.scene.spec
        self.scene.spec = self.lit
        try:
            return self.scene.render(pose, cam)
        finally:
            self.scene.spec = base


def _draw_layout(task: dict, rng: np.random.Generator, style):
    """(spec, occupancy, graph, tries) of a scene whose graph has a micro-node count inside
    ``task['band']``: layouts are redrawn up to MAX_LAYOUT_TRIES times, and the closest one is
    kept if none lands inside (recorded in scene.json as ``layout_tries``)."""
    band = task.get("band")
    best = None
    for tries in range(1, MAX_LAYOUT_TRIES + 1):
        spec = generate_scene(
            rng, style, markers=task.get("markers", False), marker_base=task.get("marker_base", 0)
        )
        with PybulletScene(spec):  # small objects get their boxes for the occupancy
            occ = scene_occupancy(spec)
        graph = build_voxel_graph(occ, GRAPH_PARAMS, source=f"{task['env']}/occupancy")
        if band is None:
            return spec, occ, graph, tries
        miss = max(band[0] - graph.n_micro, graph.n_micro - band[1], 0)
        if best is None or miss < best[0]:
            best = (miss, spec, occ, graph, tries)
        if miss == 0:
            break
    _, spec, occ, graph, _ = best
    return spec, occ, graph, tries


def simulate_environment(task: dict) -> dict:
    """Generate, render and write one environment under ``task['root']``; return its record."""
    rng = np.random.default_rng(task["seed"])
    style = STYLES[task["style"]]
    spec, occ, graph, tries = _draw_layout(task, rng, style)
    cam = Camera(task["image_size"])
    env_dir = Path(task["root"]) / "envs" / task["env"]
    variants: dict[str, tuple] = {}  # condition → (renderer, occupancy, flight planner)
    with contextlib.ExitStack() as stack:
        scene = stack.enter_context(PybulletScene(spec))
        gdir = env_dir / "graph"
        (gdir / "images").mkdir(parents=True, exist_ok=True)
        for m in graph.macro_nodes:
            new = []
            for j, v in enumerate(m.views):
                files = write_frame_images(
                    gdir / "images", f"{m.id:03d}_{j}", *scene.render((*m.position, v.yaw), cam)
                )
                new.append(
                    MicroNode(
                        v.id, v.macro, v.yaw, files["rgb"], files["depth"], files["semantics"]
                    )
                )
            m.views = new
        graph = TopoGraph(
            graph.macro_nodes,
            graph.edges,
            meta={
                **graph.meta,
                "environment": task["env"],
                "style": task["style"],
                "camera": {**cam.intrinsics(), "near": NEAR, "far": FAR},
            },
            root=gdir,
            source=str(gdir / "graph.json"),
        )
        save_graph(graph, gdir)
        occ.save(env_dir / "occupancy.npz")
        views = views_per_macro(graph)
        planner = FlightPlanner(occ)
        sequences = []
        flights = [tuple(f) + (None,) * (3 - len(f)) for f in task["flights"]]
        for f, (split, n_frames, condition) in enumerate(flights):
            if condition is None:
                world, world_occ, world_planner = scene, occ, planner
            else:
                if condition not in variants:  # built once, flown by every flight of it
                    changed = condition_variant(spec, style, rng, condition)
                    if changed.parts is spec.parts:  # only the light changed
                        variants[condition] = (_Relit(scene, changed), occ, planner)
                    else:  # the scene first: it measures the small objects' boxes
                        renderer = stack.enter_context(PybulletScene(changed))
                        changed_occ = scene_occupancy(changed)
                        # fly where both the map's and the moved furniture leave room
                        variants[condition] = (
                            renderer,
                            changed_occ,
                            FlightPlanner(occ.union(changed_occ)),
                        )
                world, world_occ, world_planner = variants[condition]
            poses = None
            for _ in range(5):
                poses = world_planner.fly(rng, n_frames)
                if poses is not None:
                    break
            if poses is None:
                raise RuntimeError(f"{task['env']}: no flight of {n_frames} frames found")
            seq_id = f"seq-{f:03d}"
            sdir = env_dir / "sequences" / seq_id
            (sdir / "images").mkdir(parents=True, exist_ok=True)
            rows = []
            for k, pose in enumerate(poses):
                files = write_frame_images(sdir / "images", f"{k:05d}", *world.render(pose, cam))
                gt_micro, gt_macro, _ = label_pose(graph, world_occ, pose, views)
                rows.append(frame_row(k, pose, files, gt_micro, gt_macro))
            sequences.append((seq_id, split, rows))
    scene_doc = {
        "style": task["style"],
        "size_m": list(spec.size),
        "ceiling_m": spec.ceiling,
        "rooms": spec.rooms,
        "doors": spec.doors,
        "light": {
            "direction": list(spec.light_direction),
            "colour": list(spec.light_colour),
            "ambient": spec.ambient,
            "diffuse": spec.diffuse,
        },
        "classes": CLASSES,
        "markers": spec.markers,
        "objects": len(spec.parts) + len(spec.small_objects),
        "layout_tries": tries,
        "conditions": sorted(variants),
    }
    write_json_atomic(env_dir / "scene.json", scene_doc)
    return {
        "env": task["env"],
        "style": task["style"],
        "sequences": sequences,
        "macro_nodes": graph.n_macro,
        "micro_nodes": graph.n_micro,
    }


def resolve_preset(
    preset: str | IndoorPreset, scenes: int | None = None, frames_per_scene: int | None = None
) -> IndoorPreset:
    """A preset (by name or as given) with the ``--scenes`` / ``--frames-per-scene`` overrides."""
    p = INDOOR_PRESETS[preset] if isinstance(preset, str) else preset
    if scenes is not None:
        p = replace(
            p,
            train_scenes=scenes,
            tra_scenes=max(1, scenes // 4),
            test_scenes=max(1, scenes // 4),
            trt_scenes=None if p.trt_scenes is None else min(p.trt_scenes, scenes),
        )
    if frames_per_scene is not None:
        p = replace(p, frames_per_scene=frames_per_scene)
    return p


def generate_indoor_dataset(
    out: Path,
    preset: str | IndoorPreset = "demo",
    seed: int = 0,
    image_size: int | None = None,
    scenes: int | None = None,
    frames_per_scene: int | None = None,
    markers: bool = False,
    workers: int | None = None,
    progress=None,
) -> Path:
    """Write a complete pybullet dataset into ``out``."""
    p = resolve_preset(preset, scenes, frames_per_scene)
    size = image_size or p.image_size
    tasks = plan_environments(p, seed)
    for k, t in enumerate(tasks):
        t.update(root=str(out), image_size=size, markers=markers, marker_base=9 * k)
    results = map_tasks(simulate_environment, tasks, workers, progress)
    name = preset if isinstance(preset, str) else "custom"
    writer = DatasetWriter(
        out,
        name=f"indoor-{name}",
        recall_radius_m=1.0,
        source="pybullet",
        preset=name,
        seed=seed,
        image_size=size,
        camera={**Camera(size).intrinsics(), "near": NEAR, "far": FAR},
        markers=markers,
        styles={k: v.name for k, v in STYLES.items()},
    )
    writer.doc["ground_truth"] = {"policy": "nearest-visible-node", "unmatched": "excluded"}
    register_results(writer, results, lambda r: {"has_occupancy": True, "style": r["style"]})
    return out


def contact_sheet(dataset: Path, out: Path, style: str, n: int = 12, thumb: int = 128) -> Path:
    """A PNG grid of frames from the environments of one style, for people to look at."""
    import cv2

    from topocli.core.images import encode_png, read_rgb
    from topocli.core.storage import write_bytes_atomic
    from topocli.data.native import load_dataset

    ds = load_dataset(dataset, check_files=False)
    doc = json.loads((Path(dataset) / "dataset.json").read_text())
    envs = [e["id"] for e in doc["environments"] if e.get("style") == style]
    frames = []
    for env_id in envs:
        for seq in ds.environments[env_id].sequences:
            idx = np.linspace(0, len(seq) - 1, max(1, n // max(1, len(envs)))).astype(int)
            frames += [read_rgb(seq.records[i].rgb) for i in idx]
    frames = frames[:n] or [np.zeros((thumb, thumb, 3), np.uint8)]
    frames = [cv2.resize(f, (thumb, thumb), interpolation=cv2.INTER_AREA) for f in frames]
    cols = 6
    while len(frames) % cols:
        frames.append(np.zeros_like(frames[0]))
    grid = np.concatenate(
        [
            np.concatenate(frames[r * cols : (r + 1) * cols], axis=1)
            for r in range(len(frames) // cols)
        ],
        axis=0,
    )
    return write_bytes_atomic(out, encode_png(np.ascontiguousarray(grid[:, :, ::-1])))
