"""The Localizer interface and what it returns (docs/architecture.md, 'The backend interface').

A backend is one :class:`Localizer` subclass with a ``Config`` dataclass; it registers under
the entry-point group ``topocli.backends`` (:mod:`topocli.backends.registry`). Variants of a
method (``patchnetvlad:5``, ``grnn:nogc``) are named config overrides in ``variants``.
"""

from __future__ import annotations

import abc
import contextlib
import contextvars
import dataclasses
import json
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from topocli.api.card import BackendCard
from topocli.api.checkpoint import load_checkpoint, save_checkpoint
from topocli.api.config import config_from_dict
from topocli.core.errors import BackendError

if TYPE_CHECKING:
    from topocli.data.model import Dataset, Frame, Sequence
    from topocli.graph.model import TopoGraph

TOP_K = 20  # predictions keep the top 20: Recall@20 (the RGB-D paper) is computable
MAX_DEPTH = 100  # --recall-at asks for Recall@N up to N = 100 (VPR-Bench-style reports)

# How many candidates a prediction ranks: TOP_K unless a run asks for more (``compare
# --recall-at ...,100``); the runner sets it around the steps of such a run.
_RANK_DEPTH: contextvars.ContextVar[int] = contextvars.ContextVar("rank_depth", default=TOP_K)


def rank_depth() -> int:
    """The number of candidates predictions keep in the current run."""
    return _RANK_DEPTH.get()


@contextlib.contextmanager
def ranking_depth(k: int | None):
    """Predictions made in the block keep ``k`` candidates (None: :data:`TOP_K`)."""
    k = TOP_K if k is None else int(k)
    if not 1 <= k <= MAX_DEPTH:
        raise ValueError(f"ranking depth {k} outside 1..{MAX_DEPTH}")
    token = _RANK_DEPTH.set(k)
    try:
        yield k
    finally:
        _RANK_DEPTH.reset(token)


STAGES = ("extract", "localize", "rerank")


def top_order(ids: np.ndarray, scores: np.ndarray, k: int) -> np.ndarray:
    """Positions of the ``k`` best of ``scores`` (descending; ties go to the lower id, NaN
    last): the one ranking rule of every prediction, shortlist re-ranking and search. Only the
    values at or above the k-th are sorted, so a step does not sort a whole map."""
    neg = -np.asarray(scores, dtype=np.float64)
    ids = np.asarray(ids)
    pos = np.arange(len(neg))
    if 0 < k < len(neg):
        kth = np.partition(neg, k - 1)[k - 1]
        if not np.isnan(kth):
            pos = np.flatnonzero(neg <= kth)
    return pos[np.lexsort((ids[pos], neg[pos]))][: max(k, 0)]


def rank_scores(scores: np.ndarray, k: int | None = None) -> np.ndarray:
    """Micro ids by descending score; ties go to the lower id (a stable, reproducible order);
    the first ``k`` (default: the run's :func:`rank_depth`)."""
    k = rank_depth() if k is None else k
    return top_order(np.arange(len(scores)), scores, k).astype(np.int64)


@dataclass
class Prediction:
    """A backend's answer for one frame.

    ``scores``: float32, one per micro node, higher is better. ``ranking``: micro ids, best
    first, at least the run's :func:`rank_depth` (20 unless a run asks for more; every node
    when fewer). ``timings``: seconds per stage.
    """

    scores: np.ndarray
    ranking: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)

    @classmethod
    def from_scores(
        cls, scores: np.ndarray, timings: dict[str, float] | None = None, k: int | None = None
    ):
        scores = np.asarray(scores, dtype=np.float32)
        return cls(scores=scores, ranking=rank_scores(scores, k), timings=dict(timings or {}))

    @classmethod
    def from_candidates(
        cls,
        ids: np.ndarray,
        sims: np.ndarray,
        n: int,
        timings: dict[str, float] | None = None,
        k: int | None = None,
    ):
        """From the scores of some micro nodes only (an approximate search's shortlist; the
        others score ``-inf``), ranked without sorting all ``n``; ties go to the lower id."""
        ids = np.asarray(ids, dtype=np.int64)
        sims = np.asarray(sims, dtype=np.float32)
        scores = np.full(n, -np.inf, dtype=np.float32)
        scores[ids] = sims
        k = rank_depth() if k is None else k
        return cls(scores=scores, ranking=ids[top_order(ids, sims, k)], timings=dict(timings or {}))


@dataclass
class FitReport:
    """What training did: epochs, wall time, per-epoch history and final validation metrics."""

    epochs: int = 0
    seconds: float = 0.0
    history: list[dict[str, float]] = field(default_factory=list)
    metrics: dict[str, float] = field(default_factory=dict)


@dataclass
class NoConfig:
    """A backend without hyperparameters."""


class Localizer(abc.ABC):
    """Base class of every localizer backend.

    Subclasses set the class attributes and implement :meth:`prepare` (embed the map once),
    :meth:`reset` (a new sequence begins) and :meth:`step` (one frame online). Trainable
    backends implement :meth:`fit` and :meth:`state_dict` / :meth:`load_state_dict`.
    """

    name: ClassVar[str]
    modalities: ClassVar[frozenset[str]] = frozenset({"rgb"})
    temporal: ClassVar[bool] = False
    trainable: ClassVar[bool] = False
    Config: ClassVar[type] = NoConfig
    variants: ClassVar[dict[str, dict[str, Any]]] = {}
    # Config fields that only change inference: variants differing only in these share one
    # training (``compare`` trains once and loads the weights into the others).
    inference_fields: ClassVar[frozenset[str]] = frozenset()
    # The kinds of torch device the backend runs its work on (``--device``; ``cpu``, ``cuda``,
    # ``mps``). A backend without torch runs on the CPU whatever the device and lists them all.
    devices: ClassVar[frozenset[str]] = frozenset({"cpu"})
    # the plugin's BackendCard; when a class declares one, the attributes above come from it
    card: ClassVar[BackendCard | None] = None
    version: ClassVar[str] = "1"

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        card = cls.__dict__.get("card")
        if card is not None:
            cls.name = card.name
            cls.variants = dict(card.variants)
            cls.modalities = frozenset(card.modalities)
            cls.trainable = card.trainable
            cls.temporal = card.temporal

    def __init__(self, config: Any = None, *, device: str = "cpu", seed: int = 0):
        self.config = config if config is not None else self.Config()
        if not isinstance(self.config, self.Config):
            raise TypeError(f"{self.name}: config must be a {self.Config.__name__}")
        self.device = device
        self.seed = seed
        self.variant: str | None = None
        self.train_info: dict[str, Any] = {}
        self.work_dir: Path | None = None  # where fit() may keep a resumable training state

    # -- configuration ----------------------------------------------------------------------
    @classmethod
    def config_for(cls, variant: str | None = None, overrides: dict[str, Any] | None = None):
        """The Config of ``variant`` (``None`` = defaults) with ``overrides`` applied."""
        values: dict[str, Any] = {}
        if variant is not None:
            if variant not in cls.variants:
                known = ", ".join(sorted(cls.variants)) or "none"
                raise BackendError(
                    f"backend {cls.name!r} has no variant {variant!r} (variants: {known})"
                )
            values.update(cls.variants[variant])
        values.update(overrides or {})
        return config_from_dict(cls.Config, values, f"backend {cls.name}")

    def training_key(self) -> tuple:
        """Equal for two backends whose fit() would learn the same weights."""
        cfg = dataclasses.asdict(self.config)
        defaults = dataclasses.asdict(self.Config())
        for f in self.inference_fields:
            cfg[f] = defaults[f]
        return (self.name, self.seed, json.dumps(cfg, sort_keys=True, default=str))

    # -- lifecycle --------------------------------------------------------------------------
    def fit(
        self, data: Dataset, sets: Iterable[str] = ("train",), progress: Callable | None = None
    ) -> FitReport:
        raise BackendError(
            f"backend {self.name!r} is training-free: there is nothing to train",
            hint=f"run it directly: topocli localize --backend {self.name} DATASET",
        )

    @property
    def needs_training(self) -> bool:
        """Whether :meth:`fit` would learn anything with this configuration (``compare`` trains
        only such rows); a trainable backend may be configured training-free."""
        return self.trainable

    def init_untrained(self) -> None:  # noqa: B027 - most backends run untrained as they are
        """Make an untrained instance runnable with random weights, for latency benchmarks only
        (``topocli bench`` without ``--checkpoint``); its predictions mean nothing."""

    def explain(self, graph: TopoGraph, record: Any, micro: int) -> np.ndarray:
        """An RGB picture of why frame ``record`` (a recorded frame) matched micro node
        ``micro`` of ``graph`` (``topocli localize --explain``); backends that can show it
        override this."""
        raise BackendError(f"backend {self.name!r} draws no --explain pictures")

    def flops_per_step(self) -> int | None:
        """Floating-point operations of one ``step``'s network work on the prepared graph, where
        the backend can count them (``topocli bench`` reports them against a matmul peak)."""
        return None

    @abc.abstractmethod
    def prepare(self, graph: TopoGraph) -> None:
        """Embed the map once (everything that does not depend on the current frame)."""

    def reconfigured(self) -> None:  # noqa: B027 - most backends read the config when used
        """``config`` was replaced after construction (a checkpoint loaded with overrides or an
        inference variant): refresh what was derived from it."""

    def search_info(self) -> dict[str, Any] | None:
        """How the last prepared map is searched (retrieval backends: exact or which
        approximate index, topocli.search.index); None for backends that do not search."""
        return None

    def reset(self) -> None:  # noqa: B027 - stateless backends need no reset
        """A new sequence begins: clear any temporal state."""

    def config_doc(self) -> dict[str, Any]:
        """The settings this backend runs with, as results.json records them: its config's
        fields (a wrapper adds its own under its name)."""
        cfg = self.config
        return dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else {}

    def feature_providers(self, first_view: Path | None = None) -> list:
        """The feature providers (``topocli.features.provider.FeatureProvider``) whose image
        features this backend reads, so that a parallel ``compare`` can extract them into the
        dataset's shared cache ahead of the run jobs; ``first_view`` (a map view) resolves an
        input size chosen per map. Default: none."""
        return []

    def warm(self, seq: Sequence) -> None:  # noqa: B027 - optional hook
        """Before a recorded sequence is stepped through: batch work that ``step`` would otherwise
        do frame by frame (e.g. fill the feature cache). Not part of the per-step latency."""

    @abc.abstractmethod
    def step(self, frame: Frame) -> Prediction:
        """Localize one frame online."""

    def localize(self, seq: Sequence) -> list[Prediction]:
        self.warm(seq)
        self.reset()
        return [self.step(f) for f in seq.frames(self.modalities)]

    # -- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        """Learned arrays to store in weights.safetensors (none for training-free backends)."""
        return {}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        if state:
            raise BackendError(
                f"backend {self.name!r} has no weights but the checkpoint carries some"
            )

    def save(
        self, path: str | Path, metrics: dict[str, Any] | None = None, overwrite: bool = True
    ) -> Path:
        """A checkpoint directory: config.json + weights.safetensors, written atomically
        (:func:`topocli.api.checkpoint.save_checkpoint`)."""
        return save_checkpoint(self, path, metrics, overwrite)

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> Localizer:
        """A backend from a checkpoint directory written by :meth:`save`
        (:func:`topocli.api.checkpoint.load_checkpoint`)."""
        return load_checkpoint(cls, path, device)


def check_modalities(
    cls: type[Localizer] | Localizer, available: frozenset[str], where: str
) -> None:
    """Refuse, before any work starts, a backend (class or instance: a wrapper's modalities are
    its inner backend's) that needs a modality the data lacks."""
    missing = sorted(set(cls.modalities) - set(available))
    if missing:
        raise BackendError(
            f"backend {cls.name!r} needs {', '.join(missing)}, which {where} lacks "
            f"(has: {', '.join(sorted(available)) or 'nothing'})"
        )


class StageTimer:
    """Collects seconds per stage: ``with timer("extract"): ...``."""

    def __init__(self) -> None:
        self.timings: dict[str, float] = {}
        self._stage = ""
        self._t0 = 0.0

    def __call__(self, stage: str) -> StageTimer:
        self._stage = stage
        return self

    def __enter__(self) -> StageTimer:
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.timings[self._stage] = (
            self.timings.get(self._stage, 0.0) + time.perf_counter() - self._t0
        )
