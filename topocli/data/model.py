"""The data model of DESIGN §4: Frame, Sequence, Environment, Dataset.

Images load lazily: a Sequence holds one light :class:`FrameRecord` per frame and reads the
image files only when a :class:`Frame` is requested, so nothing holds a whole dataset in memory.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from topocli.data.images import read_dataset_rgb, read_depth, read_semantics
from topocli.errors import DatasetError

if TYPE_CHECKING:
    from topocli.data.occupancy import Occupancy
    from topocli.graph.model import TopoGraph

MODALITIES = ("rgb", "depth", "semantics", "pose")
# Modalities of frames only: a map view always has a pose, so a graph never lacks this one.
FRAME_MODALITIES = frozenset({"pose"})
NO_GT = -1


@dataclass
class Frame:
    """One camera frame. ``pose`` is (x, y, z, yaw) in metres / radians when known."""

    rgb: np.ndarray
    t: float = 0.0
    depth: np.ndarray | None = None
    semantics: np.ndarray | None = None
    pose: tuple[float, float, float, float] | None = None
    gt_micro: int | None = None
    gt_macro: int | None = None
    index: int = 0
    path: Path | None = None  # the RGB file, when the frame came from disk (feature-cache key)


@dataclass(frozen=True, slots=True)
class FrameRecord:
    """What frames.csv says about one frame; image paths are absolute. Slotted: a sequence of
    100 000 frames keeps 100 000 of these in memory (no per-record ``__dict__``)."""

    index: int
    t: float
    pose: tuple[float, float, float, float] | None
    rgb: Path
    depth: Path | None = None
    semantics: Path | None = None
    gt_micro: int = NO_GT
    gt_macro: int = NO_GT
    # Every true match (micro ids) where a dataset gives a set, as place-recognition benchmarks
    # do: None = not given, () = known to have no true match (DESIGN §6 "report both").
    matches: tuple[int, ...] | None = None

    def has(self, modality: str) -> bool:
        return getattr(self, modality) is not None


@dataclass
class Sequence:
    """Ordered frames of one trajectory in one environment, with its evaluation-set name."""

    id: str
    env_id: str
    split: str
    records: list[FrameRecord]
    root: Path | None = None

    def __len__(self) -> int:
        return len(self.records)

    @property
    def modalities(self) -> frozenset[str]:
        return frozenset(m for m in MODALITIES if all(r.has(m) for r in self.records))

    def frame(self, k: int, modalities: frozenset[str] | set[str] | None = None) -> Frame:
        """Load frame ``k``; only the requested modalities are read (RGB always)."""
        r = self.records[k]
        want = set(modalities or self.modalities)
        rgb = read_dataset_rgb(r.rgb)
        depth = read_depth(r.depth) if ("depth" in want and r.depth) else None
        semantics = read_semantics(r.semantics) if ("semantics" in want and r.semantics) else None
        for name, img, path in (("depth", depth, r.depth), ("semantics", semantics, r.semantics)):
            if img is not None and img.shape != rgb.shape[:2]:
                raise DatasetError(
                    f"{path}: {name} image is {img.shape[1]} × {img.shape[0]} pixels, its RGB "
                    f"image {r.rgb.name} {rgb.shape[1]} × {rgb.shape[0]}"
                )
        return Frame(
            rgb=rgb,
            t=r.t,
            depth=depth,
            semantics=semantics,
            pose=r.pose,
            gt_micro=r.gt_micro if r.gt_micro != NO_GT else None,
            gt_macro=r.gt_macro if r.gt_macro != NO_GT else None,
            index=r.index,
            path=r.rgb,
        )

    def frames(self, modalities: frozenset[str] | set[str] | None = None) -> Iterator[Frame]:
        for k in range(len(self.records)):
            yield self.frame(k, modalities)

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()

    @property
    def gt_micro(self) -> np.ndarray:
        return np.array([r.gt_micro for r in self.records], dtype=np.int64)

    @property
    def gt_macro(self) -> np.ndarray:
        return np.array([r.gt_macro for r in self.records], dtype=np.int64)

    @property
    def matches(self) -> list[tuple[int, ...] | None]:
        return [r.matches for r in self.records]

    @property
    def positions(self) -> np.ndarray:
        """N × 3 frame positions (NaN where a frame has no pose)."""
        out = np.full((len(self.records), 3), np.nan)
        for k, r in enumerate(self.records):
            if r.pose is not None:
                out[k] = r.pose[:3]
        return out


@dataclass
class Environment:
    """A graph, its sequences and an optional occupancy map. The graph loads on first use."""

    id: str
    graph_dir: Path
    sequences: list[Sequence] = field(default_factory=list)
    occupancy_path: Path | None = None

    @functools.cached_property
    def graph(self) -> TopoGraph:
        from topocli.graph.io import load_graph

        return load_graph(self.graph_dir)

    @property
    def occupancy(self) -> Occupancy | None:
        if self.occupancy_path is None:
            return None
        from topocli.data.occupancy import load_occupancy

        return load_occupancy(self.occupancy_path)


@dataclass
class Dataset:
    """Environments plus named evaluation sets (each sequence belongs to one set)."""

    root: Path
    name: str
    environments: dict[str, Environment]
    recall_radius_m: float = 1.0
    ground_truth: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    set_order: list[str] = field(default_factory=list)

    @property
    def sets(self) -> dict[str, list[Sequence]]:
        """Set name → sequences, in the dataset's declared order."""
        out: dict[str, list[Sequence]] = {s: [] for s in self.set_order}
        for env in self.environments.values():
            for seq in env.sequences:
                out.setdefault(seq.split, []).append(seq)
        return {k: v for k, v in out.items() if v}

    def sequences(self, sets: list[str] | tuple[str, ...] | None = None) -> list[Sequence]:
        available = self.sets
        if sets is None:
            return [s for seqs in available.values() for s in seqs]
        out = []
        for name in sets:
            if name not in available:
                raise DatasetError(
                    f"{self.root / 'dataset.json'}: no evaluation set {name!r} "
                    f"(has: {', '.join(available) or 'none'})"
                )
            out.extend(available[name])
        return out

    def modalities(
        self,
        sets: list[str] | tuple[str, ...] | None = None,
        sequences: list[Sequence] | None = None,
    ) -> frozenset[str]:
        """Modalities present in every frame of the chosen sets (or sequences) and every view
        of their graphs."""
        seqs = sequences if sequences is not None else self.sequences(sets)
        mods = set(MODALITIES)
        for s in seqs:
            mods &= s.modalities
        for env_id in {s.env_id for s in seqs}:
            mods &= self.environments[env_id].graph.modalities | FRAME_MODALITIES
        return frozenset(mods)

    def env_of(self, seq: Sequence) -> Environment:
        return self.environments[seq.env_id]
