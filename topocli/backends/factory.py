"""Backends from specs: validation of a spec and of its ``--param`` overrides before any work,
and the factory that builds a backend (from a checkpoint when given) and wraps it in the
spec's temporal wrappers."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from topocli.api.config import config_from_dict
from topocli.api.localizer import Localizer
from topocli.backends.registry import backend_card, backend_class, installed_backends
from topocli.backends.spec import WRAPPERS, BackendSpec, close_to
from topocli.core.errors import BackendError
from topocli.methods.temporal import RRFConfig, RRFLocalizer, SeqConfig, SequenceLocalizer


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
            + close_to(name, installed),
            hint="list them with `topocli backends`",
        )
    variants = backend_card(name).variants
    if variant and variant not in variants:
        raise BackendError(
            f"backend {name!r} has no variant {variant!r} (variants: "
            f"{', '.join(sorted(variants)) or 'none'})"
            + close_to(f"{name}:{variant}", [f"{name}:{v}" for v in variants]),
            hint="list them with `topocli backends`",
        )
    return parsed


def wrapper_config(name: str) -> type:
    """The config dataclass of wrapper ``name``."""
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
                f"(targets: {', '.join(sorted(targets))})" + close_to(target, targets)
            )
        fields = {f.name for f in dataclasses.fields(targets[target])}
        for key in values:
            if key not in fields:
                raise BackendError(
                    f"{option} {target}.{key}: {target} has no setting {key!r}"
                    + close_to(key, fields),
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
    ``params`` overrides that apply to it (see :func:`overrides_for`), on ``device``: a torch
    device (``cpu``, ``cuda:0``, ``mps``), or alternatives in order of preference separated by
    ``|`` (``--device auto`` on a machine with a GPU is ``cuda:0|cpu``: the GPU for backends that
    run on one, the CPU for the others)."""
    spec = BackendSpec.parse(spec)
    over = overrides_for(spec, params)
    cls = backend_class(spec.name)
    obj = _create_base(cls, spec, checkpoint, seed, pick_device(cls, device), over["backend"])
    for w in spec.wrappers:
        if w == "seq":
            obj = SequenceLocalizer(obj, config_from_dict(SeqConfig, over[w], f"wrapper {w}"))
        elif w == "rrf":
            obj = RRFLocalizer(obj, config_from_dict(RRFConfig, over[w], f"wrapper {w}"))
    return obj


def pick_device(cls: type[Localizer], device: str) -> str:
    """The first of the ``|``-separated devices whose kind ``cls`` runs on; a backend that
    runs on none of them is refused by name (exit 2)."""
    choices = [d.strip() for d in str(device).split("|") if d.strip()] or ["cpu"]
    for d in choices:
        if d.split(":", 1)[0] in cls.devices:
            return d
    raise BackendError(
        f"backend {cls.name!r} runs on {', '.join(sorted(cls.devices))} only, not {device}",
        hint="use --device cpu, or auto to take a GPU only for the backends that run on one",
    )


def effective_config(backend: Localizer) -> dict[str, Any]:
    """The configuration a row ran with, for results.json: the backend's config fields, and
    each wrapper's under its name (:meth:`Localizer.config_doc`)."""
    return backend.config_doc()


def _create_base(
    cls: type[Localizer],
    spec: BackendSpec,
    checkpoint: str | Path | None,
    seed: int,
    device: str,
    overrides: dict[str, Any],
) -> Localizer:
    variant = spec.variant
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
