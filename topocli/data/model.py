"""The data model (docs/architecture.md, 'Datasets'): Frame, Sequence, Environment, Dataset.

Images load lazily: a Sequence holds what frames.csv says about its frames — a :class:`FrameTable`
of columns, about 90 bytes a frame, each frame's :class:`FrameRecord` made when asked for — and
reads the image files only when a :class:`Frame` is requested, so nothing holds a whole dataset
in memory.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Iterable, Iterator
from collections.abc import Sequence as SequenceABC
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from topocli.core.errors import DatasetError
from topocli.core.images import read_dataset_rgb, read_depth, read_semantics

if TYPE_CHECKING:
    from topocli.core.occupancy import Occupancy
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
    # do: None = not given, () = known to have no true match (docs/metrics.md: both denominators).
    matches: tuple[int, ...] | None = None

    def has(self, modality: str) -> bool:
        return getattr(self, modality) is not None


class FrameTable(SequenceABC):
    """A sequence's frame records in columns: what a list of :class:`FrameRecord` holds in
    about 0.85 KB a frame (a record, its tuple and its ``Path`` objects), in about 90 bytes — the
    numbers in arrays and each image path as UTF-8 bytes relative to the paths' common
    directory. Indexing makes the record (a slice: a list of them); equal to a list of the same
    records. A 100 000-frame evaluation's frame index is 9 MB instead of 85 (docs/scale.md)."""

    __slots__ = ("_index", "_t", "_pose", "_posed", "_gt", "_base", "_paths", "_matches")

    def __init__(self, records: Iterable[FrameRecord]):
        records = list(records)
        n = len(records)
        self._index = np.fromiter((r.index for r in records), np.int64, n)
        self._t = np.fromiter((r.t for r in records), np.float64, n)
        self._pose = np.zeros((n, 4))
        self._posed = np.fromiter((r.pose is not None for r in records), bool, n)
        for k in np.flatnonzero(self._posed):
            self._pose[k] = records[k].pose
        self._gt = np.array([(r.gt_micro, r.gt_macro) for r in records], np.int64).reshape(n, 2)
        self._base: dict[str, str] = {}
        self._paths: dict[str, np.ndarray] = {}
        for mod in ("rgb", "depth", "semantics"):
            paths = [getattr(r, mod) for r in records]
            given = [str(p) for p in paths if p is not None]
            if not given:
                continue
            base = os.path.commonpath(given) if len(given) > 1 else os.path.dirname(given[0])
            if os.path.normpath(base) in map(os.path.normpath, given):  # one file for all
                base = os.path.dirname(base)
            cut = len(base.rstrip(os.sep)) + 1 if base else 0
            self._base[mod] = base
            # b"" for a missing path: a given one is never empty (its name follows the base)
            self._paths[mod] = np.array(
                [
                    b"" if p is None else str(p)[cut:].encode("utf-8", "surrogateescape")
                    for p in paths
                ],
                dtype=bytes,
            )
        has = [r.matches for r in records]
        self._matches = None if all(m is None for m in has) else has

    def __len__(self) -> int:
        return len(self._index)

    def _path(self, mod: str, k: int) -> Path | None:
        names = self._paths.get(mod)
        if names is None or not names[k]:
            return None
        return Path(self._base[mod], names[k].decode("utf-8", "surrogateescape"))

    def _record(self, k: int) -> FrameRecord:
        return FrameRecord(
            index=int(self._index[k]),
            t=float(self._t[k]),
            pose=tuple(float(v) for v in self._pose[k]) if self._posed[k] else None,
            rgb=self._path("rgb", k),  # type: ignore[arg-type]
            depth=self._path("depth", k),
            semantics=self._path("semantics", k),
            gt_micro=int(self._gt[k, 0]),
            gt_macro=int(self._gt[k, 1]),
            matches=None if self._matches is None else self._matches[k],
        )

    def __getitem__(self, k):  # type: ignore[override]
        if isinstance(k, slice):
            return [self._record(j) for j in range(*k.indices(len(self)))]
        n = len(self)
        if not -n <= k < n:
            raise IndexError("frame index out of range")
        return self._record(k % n)

    def __iter__(self) -> Iterator[FrameRecord]:
        return (self._record(k) for k in range(len(self)))

    def __eq__(self, other: object) -> bool:
        if isinstance(other, FrameTable | list | tuple):
            return len(self) == len(other) and all(a == b for a, b in zip(self, other, strict=True))
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"FrameTable({len(self)} frames)"

    # columns without making records (the runner's and the metrics' reads)
    @property
    def gt_micro(self) -> np.ndarray:
        return self._gt[:, 0].copy()

    @property
    def gt_macro(self) -> np.ndarray:
        return self._gt[:, 1].copy()

    @property
    def frame_index(self) -> np.ndarray:
        return self._index.copy()

    @property
    def times(self) -> np.ndarray:
        return self._t.copy()

    @property
    def positions(self) -> np.ndarray:
        out = self._pose[:, :3].copy()
        out[~self._posed] = np.nan
        return out

    def has(self, modality: str) -> bool:
        """Every frame has ``modality``."""
        if modality == "pose":
            return bool(self._posed.all())
        names = self._paths.get(modality)
        return names is not None and bool(np.all(names != b""))

    @property
    def matches(self) -> list[tuple[int, ...] | None]:
        return [None] * len(self) if self._matches is None else list(self._matches)


@dataclass
class Sequence:
    """Ordered frames of one trajectory in one environment, with its evaluation-set name.
    ``records``: a :class:`FrameTable` (a list of records given is made one)."""

    id: str
    env_id: str
    split: str
    records: FrameTable  # a list of FrameRecord is made a FrameTable
    root: Path | None = None

    def __len__(self) -> int:
        return len(self.records)

    def __setattr__(self, name: str, value) -> None:
        # records given or assigned as a list of FrameRecord become a table
        if name == "records" and not isinstance(value, FrameTable):
            value = FrameTable(value)
        super().__setattr__(name, value)

    @property
    def modalities(self) -> frozenset[str]:
        return frozenset(m for m in MODALITIES if self.records.has(m))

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
        return self.records.gt_micro

    @property
    def gt_macro(self) -> np.ndarray:
        return self.records.gt_macro

    @property
    def matches(self) -> list[tuple[int, ...] | None]:
        return self.records.matches

    @property
    def frame_index(self) -> np.ndarray:
        return self.records.frame_index

    @property
    def times(self) -> np.ndarray:
        return self.records.times

    @property
    def positions(self) -> np.ndarray:
        """N × 3 frame positions (NaN where a frame has no pose)."""
        return self.records.positions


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
        from topocli.core.occupancy import load_occupancy

        return load_occupancy(self.occupancy_path)


@dataclass
class Dataset:
    """Environments plus named evaluation sets (each sequence belongs to one set)."""

    root: Path
    name: str
    environments: dict[str, Environment]
    recall_radius_m: float | None = 1.0  # None: frames have no positions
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
