"""The Localizer interface, Prediction, and the entry-point registry (docs/architecture.md,
'The backend interface').

A backend is one :class:`Localizer` subclass with a ``Config`` dataclass; it registers under
the entry-point group ``topocli.backends``. Variants of a method (``patchnetvlad:5``,
``grnn:nogc``) are named config overrides in ``variants``; the registry is the only place that
maps names to classes.
"""

from __future__ import annotations

import abc
import contextlib
import contextvars
import dataclasses
import functools
import importlib
import json
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from topocli.errors import BackendError, closest

if TYPE_CHECKING:
    from topocli.data.model import Dataset, Frame, Sequence
    from topocli.graph.model import TopoGraph

ENTRY_POINT_GROUP = "topocli.backends"


@dataclass(frozen=True)
class BackendCard:
    """What ``topocli backends`` lists about a backend, readable without importing its model.

    A plugin package defines ``CARD = BackendCard(...)`` beside its entry point and keeps torch
    (and anything else heavy) in a submodule loaded on first use (:func:`lazy_attributes`); its
    Localizer class declares ``card = CARD`` and takes name, variants, modalities, trainable and
    temporal from it, so the two cannot disagree. A backend without a card is still listed, by
    importing its class.
    """

    name: str
    variants: dict[str, dict[str, Any]] = field(default_factory=dict)
    modalities: frozenset[str] = frozenset({"rgb"})
    trainable: bool = False
    temporal: bool = False

    @classmethod
    def of(cls, backend: type[Localizer]) -> BackendCard:
        return cls(
            backend.name,
            dict(backend.variants),
            frozenset(backend.modalities),
            bool(backend.trainable),
            bool(backend.temporal),
        )


def lazy_attributes(package: str, module: str) -> Callable[[str], Any]:
    """A module ``__getattr__`` (PEP 562) for a plugin package: any name the package does not
    define is looked up in ``module`` (relative to ``package``), imported on first use."""

    def __getattr__(attr: str) -> Any:
        if attr.startswith("__"):
            raise AttributeError(attr)
        mod = importlib.import_module(module, package)
        try:
            return getattr(mod, attr)
        except AttributeError:
            raise AttributeError(f"module {package!r} has no attribute {attr!r}") from None

    return __getattr__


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
        """A checkpoint directory: config.json + weights.safetensors, written atomically."""
        from safetensors.numpy import save_file

        from topocli.storage import atomic_directory, write_json_atomic

        path = Path(path)
        with atomic_directory(path, overwrite=overwrite, command="train") as tmp:
            from topocli import __version__

            doc = {
                "schema": "topocli.checkpoint/1",
                "topocli_version": __version__,
                "backend": self.name,
                "spec": self.name + (f":{self.variant}" if self.variant else ""),
                "backend_version": self.version,
                "variant": self.variant,
                "seed": self.seed,
                "config": dataclasses.asdict(self.config),
                "train": self.train_info,
                "metrics": metrics or {},
            }
            write_json_atomic(tmp / "config.json", doc)
            state = {k: np.ascontiguousarray(v) for k, v in self.state_dict().items()}
            save_file(state, str(tmp / "weights.safetensors"))
        return path

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> Localizer:
        from safetensors import SafetensorError
        from safetensors.numpy import load_file

        path = Path(path)
        cfile = path / "config.json"
        if not cfile.is_file():
            raise BackendError(f"{cfile}: checkpoint config.json not found")
        from topocli.storage import read_json

        doc = read_json(cfile, BackendError, "checkpoint config")
        if not isinstance(doc, dict):
            raise BackendError(f"{cfile}: a checkpoint config must be a JSON object")
        for key, types_ in (("config", dict), ("train", dict), ("metrics", dict), ("seed", int)):
            if key in doc and (not isinstance(doc[key], types_) or isinstance(doc[key], bool)):
                raise BackendError(f"{cfile}: {key}: expected {types_.__name__}, got {doc[key]!r}")
        if doc.get("variant") is not None and not isinstance(doc["variant"], str):
            raise BackendError(f"{cfile}: variant: expected a string or null")
        if doc.get("backend") != cls.name:
            raise BackendError(
                f"{cfile}: checkpoint is for backend {doc.get('backend')!r}, not {cls.name!r}"
            )
        config = config_from_dict(cls.Config, doc.get("config", {}), str(cfile))
        obj = cls(config, device=device, seed=int(doc.get("seed", 0)))
        obj.variant = doc.get("variant")
        obj.train_info = dict(doc.get("train", {}))
        wfile = path / "weights.safetensors"
        if not wfile.is_file():
            raise BackendError(f"{wfile}: checkpoint weights not found")
        try:
            state = load_file(str(wfile))
        except (SafetensorError, OSError) as exc:
            raise BackendError(f"{wfile}: unreadable weights ({exc})") from None
        try:
            obj.load_state_dict(state)
        except BackendError:
            raise
        except (RuntimeError, KeyError, ValueError, TypeError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise BackendError(
                f"{wfile}: weights do not fit backend {cls.name!r} ({first[:200]})"
            ) from None
        return obj


def _coerce(value: Any, tp: Any) -> tuple[bool, Any]:
    """(ok, value converted) for a config value against a field type: int (not bool), float
    (ints accepted), bool, str, tuples (from JSON lists, elements checked), unions, None."""
    import types
    import typing

    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            ok, v = _coerce(value, arg)
            if ok:
                return True, v
        return False, value
    if tp is type(None):
        return value is None, value
    if tp is bool:
        return isinstance(value, bool), value
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool), value
    if tp is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        return ok, float(value) if ok else value
    if tp is str:
        return isinstance(value, str), value
    if origin is tuple or tp is tuple:
        if not isinstance(value, list | tuple):
            return False, value
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        if not args:
            return True, tuple(value)
        out = []
        for v in value:
            ok, c = _coerce(v, args[0])
            if not ok:
                return False, value
            out.append(c)
        return True, tuple(out)
    return True, value  # a type we do not check


def config_from_dict(config_cls: type, values: dict[str, Any], where: str):
    """Build a Config dataclass, refusing unknown keys and values of the wrong type with a
    message naming ``where`` and the field."""
    import typing

    names = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise BackendError(f"{where}: unknown config field(s) {unknown} (known: {sorted(names)})")
    try:
        hints = typing.get_type_hints(config_cls)
    except Exception:  # noqa: BLE001 - an annotation we cannot resolve: no type check then
        hints = {}
    values = dict(values)
    for key, value in values.items():
        if key in hints:
            ok, converted = _coerce(value, hints[key])
            if not ok:
                raise BackendError(
                    f"{where}: {key}: expected {_type_name(hints[key])}, got {value!r}"
                )
            values[key] = converted
    try:
        return config_cls(**values)
    except (TypeError, ValueError) as exc:
        raise BackendError(f"{where}: invalid config ({exc})") from None


def _type_name(tp: Any) -> str:
    import typing

    if typing.get_args(tp):  # tuple[int, ...], int | None
        return str(tp).replace("typing.", "")
    return getattr(tp, "__name__", str(tp))


# -- registry -------------------------------------------------------------------------------
_extra: dict[str, type[Localizer]] = {}


def register(cls: type[Localizer]) -> type[Localizer]:
    """Register a backend class in-process (tests, notebooks); packages use entry points."""
    _extra[cls.name] = cls
    return cls


def unregister(name: str) -> None:
    _extra.pop(name, None)


def installed_backends() -> dict[str, str]:
    """Backend name → where it comes from (``module:attr`` of its entry point)."""
    out = {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}
    for name, cls in _extra.items():
        out[name] = f"{cls.__module__}:{cls.__qualname__}"
    return dict(sorted(out.items()))


def _entry_point(name: str):
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name == name:
            return ep
    names = ", ".join(installed_backends()) or "none"
    raise BackendError(
        f"unknown backend {name!r} (installed: {names})", hint="list them with `topocli backends`"
    )


def backend_class(name: str) -> type[Localizer]:
    if name in _extra:
        return _extra[name]
    ep = _entry_point(name)
    cls = ep.load()
    if not (isinstance(cls, type) and issubclass(cls, Localizer)):
        raise BackendError(f"entry point {ep.value!r} for backend {name!r} is not a Localizer")
    return cls


def backend_card(name: str) -> BackendCard:
    """The backend's card: from its package's ``CARD`` without importing the model when the
    plugin has one, else from its class."""
    if name in _extra:
        return BackendCard.of(_extra[name])
    ep = _entry_point(name)
    card = getattr(importlib.import_module(ep.module), "CARD", None)
    if isinstance(card, BackendCard) and card.name == name:
        return card
    return BackendCard.of(backend_class(name))


# Wrappers that turn any backend's per-frame scores into something else, addressed as a suffix
# of the backend spec (``netvlad:kmeans+seq``; docs/architecture.md, 'Backend specs').
WRAPPERS = ("seq", "rrf")


LABEL_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.-")


@dataclass(frozen=True)
class BackendSpec:
    """A backend spec, ``name[:variant][+wrapper…][@label]``, parsed once where it enters
    (the command line, a config file, a library call) and passed on as this object, to worker
    processes too. ``grnn:nogc+seq@diverse`` → name ``grnn``, variant ``nogc``, wrappers
    ``("seq",)``, label ``diverse``: a row label lets one comparison hold a backend twice (two
    checkpoints, two ``--param`` settings); it names the row and its ``--checkpoint`` /
    ``--param`` keys and is not part of the backend. ``str(spec)`` is the canonical text."""

    name: str
    variant: str | None = None
    wrappers: tuple[str, ...] = ()
    label: str | None = None

    @classmethod
    def parse(cls, spec: str | BackendSpec) -> BackendSpec:
        """The parsed spec (a :class:`BackendSpec` is returned as it is); a malformed one is a
        :class:`BackendError` naming it. Whether the backend and variant exist is
        :func:`validate_spec`'s question."""
        return spec if isinstance(spec, BackendSpec) else _parse_spec_text(spec)

    @property
    def base(self) -> str:
        """``name[:variant]``: the backend without wrappers or label."""
        return self.name if self.variant is None else f"{self.name}:{self.variant}"

    @property
    def body(self) -> str:
        """``name[:variant][+wrapper…]``: the row's backend, without its label."""
        return self.base + "".join(f"+{w}" for w in self.wrappers)

    def __str__(self) -> str:
        return self.body if self.label is None else f"{self.body}@{self.label}"


@functools.lru_cache(maxsize=1024)
def _parse_spec_text(text: str) -> BackendSpec:
    body, sep, label = text.strip().partition("@")
    if sep and (not label or not set(label) <= LABEL_CHARS):
        raise BackendError(
            f"backend spec {text!r}: a row label after '@' is letters, digits, '_', '.' or '-'"
        )
    base, *wrappers = body.strip().split("+")
    for w in wrappers:
        if w not in WRAPPERS:
            raise BackendError(
                f"backend spec {text!r}: unknown wrapper {w!r} (known: {', '.join(WRAPPERS)})"
                + _close(w, WRAPPERS)
            )
    name, _, variant = base.strip().partition(":")
    if not name:
        raise BackendError(f"backend spec {text!r}: empty backend name")
    return BackendSpec(name, variant or None, tuple(wrappers), label if sep else None)


def _close(name: str, choices) -> str:
    best = closest(name, sorted(choices))
    return f"; did you mean {best}?" if best else ""


def validate_spec(spec: str | BackendSpec) -> BackendSpec:
    """Refuse, before any work, a spec whose backend, variant or wrapper does not exist, with
    the closest valid name (``netvlad:kmean`` → did you mean netvlad:kmeans?); returns it
    parsed."""
    parsed = BackendSpec.parse(spec)
    name, variant = parsed.name, parsed.variant
    installed = installed_backends()
    if name not in installed:
        raise BackendError(
            f"unknown backend {name!r} (installed: {', '.join(installed) or 'none'})"
            + _close(name, installed),
            hint="list them with `topocli backends`",
        )
    variants = backend_card(name).variants
    if variant and variant not in variants:
        raise BackendError(
            f"backend {name!r} has no variant {variant!r} (variants: "
            f"{', '.join(sorted(variants)) or 'none'})"
            + _close(f"{name}:{variant}", [f"{name}:{v}" for v in variants]),
            hint="list them with `topocli backends`",
        )
    return parsed


def wrapper_config(name: str) -> type:
    """The config dataclass of wrapper ``name``."""
    from topocli.temporal import RRFConfig, SeqConfig

    return {"seq": SeqConfig, "rrf": RRFConfig}[name]


def validate_params(
    params: dict[str, dict[str, Any]],
    specs: list[str | BackendSpec],
    extra: dict[str, type] | None = None,
    option: str = "--param",
    optional: frozenset[str] = frozenset(),
) -> dict[str, dict[str, Any]]:
    """Refuse, before any work, an override whose target is neither a backend (name, spec or
    labelled row) of ``specs``, nor one of their wrappers, nor a target of ``extra`` (name →
    config dataclass, e.g. ``active``), or whose key is not a field of that target's config;
    the message names the closest valid target or key. Targets in ``optional`` (the tables of a
    ``--config`` file, which may serve several runs) that name a real backend or wrapper outside
    this run are dropped instead. Returns the overrides that apply."""
    extra = extra or {}
    targets: dict[str, type] = dict(extra)
    for spec in map(BackendSpec.parse, specs):
        cls = backend_class(spec.name)
        base, label = spec.base, spec.label
        for t in (spec.name, base) + ((f"{base}@{label}",) if label else ()):
            targets[t] = cls.Config
        for w in spec.wrappers:
            targets[w] = wrapper_config(w)
    params = dict(params)
    for target in [t for t in params if t in optional and t not in targets]:
        if target not in WRAPPERS:  # a file's table for another run: a real backend, no typo
            validate_spec(target)
        del params[target]
    for target, values in params.items():
        if target not in targets:
            raise BackendError(
                f"{option} {target}.…: {target!r} is not a backend or wrapper of this run "
                f"(targets: {', '.join(sorted(targets))})" + _close(target, targets)
            )
        fields = {f.name for f in dataclasses.fields(targets[target])}
        for key in values:
            if key not in fields:
                raise BackendError(
                    f"{option} {target}.{key}: {target} has no setting {key!r}"
                    + _close(key, fields),
                    hint=f"its settings: {', '.join(sorted(fields))}",
                )
    return params


def overrides_for(
    spec: str | BackendSpec, params: dict[str, dict[str, Any]] | None
) -> dict[str, dict]:
    """The ``--param`` overrides that apply to ``spec``, per target: ``"backend"`` (keys given
    for the backend's name or for exactly this base spec; the exact spec wins) and each wrapper
    (keys given for ``seq``). ``params`` maps a target (``patchnetvlad``, ``patchnetvlad:5``,
    ``seq``) to its ``{key: value}``."""
    params = params or {}
    spec = BackendSpec.parse(spec)
    base, label = spec.base, spec.label
    out = {"backend": {**params.get(spec.name, {}), **params.get(base, {})}}
    if label:  # keys given for this labelled row (``base@label``) win over its backend's
        out["backend"].update(params.get(f"{base}@{label}", {}))
    for w in spec.wrappers:
        out[w] = dict(params.get(w, {}))
    return out


def create_backend(
    spec: str | BackendSpec,
    checkpoint: str | Path | None = None,
    seed: int = 0,
    device: str = "cpu",
    params: dict[str, dict[str, Any]] | None = None,
) -> Localizer:
    """Instantiate ``name[:variant][+wrapper]``, from a checkpoint when given, with the
    ``params`` overrides that apply to it (see :func:`overrides_for`)."""
    spec = BackendSpec.parse(spec)
    over = overrides_for(spec, params)
    obj = _create_base(spec, checkpoint, seed, device, over["backend"])
    for w in spec.wrappers:
        if w == "seq":
            from topocli.temporal import SeqConfig, SequenceLocalizer

            obj = SequenceLocalizer(obj, config_from_dict(SeqConfig, over[w], f"wrapper {w}"))
        elif w == "rrf":
            from topocli.temporal import RRFConfig, RRFLocalizer

            obj = RRFLocalizer(obj, config_from_dict(RRFConfig, over[w], f"wrapper {w}"))
    return obj


def effective_config(backend: Localizer) -> dict[str, Any]:
    """The configuration a row ran with, for results.json: the backend's config fields, and
    each wrapper's under its name (:meth:`Localizer.config_doc`)."""
    return backend.config_doc()


def _create_base(
    spec: BackendSpec,
    checkpoint: str | Path | None,
    seed: int,
    device: str,
    overrides: dict[str, Any],
) -> Localizer:
    variant = spec.variant
    cls = backend_class(spec.name)
    if checkpoint is not None and overrides:
        learned = sorted(set(overrides) - cls.inference_fields)
        if learned:
            raise BackendError(
                f"{checkpoint}: --param {', '.join(learned)} changes what training learns; "
                "train a checkpoint with it instead",
                hint=f"topocli train --backend {spec} DATASET --set KEY=VALUE --out DIR",
            )
    if checkpoint is not None:
        obj = _from_checkpoint(cls, spec, checkpoint, device)
        if overrides:  # validated and type-converted like any config
            obj.config = cls.config_for(None, {**dataclasses.asdict(obj.config), **overrides})
            obj.reconfigured()
        return obj
    obj = cls(cls.config_for(variant, overrides), device=device, seed=seed)
    obj.variant = variant
    return obj


def _from_checkpoint(cls, spec: BackendSpec, checkpoint, device: str) -> Localizer:
    """A checkpoint, with a command-line variant applied where it changes inference only."""
    variant = spec.variant
    obj = cls.load(checkpoint, device=device)
    if variant is not None and variant != obj.variant:
        # A variant on the command line overrides the checkpoint's inference settings.
        cls.config_for(variant)  # validates the variant name first
        changes = {k: v for k, v in cls.variants[variant].items() if getattr(obj.config, k) != v}
        learned = sorted(set(changes) - cls.inference_fields)
        if learned:
            raise BackendError(
                f"{checkpoint}: variant {str(spec)!r} changes what training learns "
                f"({', '.join(learned)}); train it separately",
                hint=f"topocli train --backend {spec} DATASET --out DIR",
            )
        obj.config = dataclasses.replace(obj.config, **changes)
        obj.variant = variant
        obj.reconfigured()
    return obj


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
