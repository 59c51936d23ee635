"""The backend registry: entry points of the group ``topocli.backends`` (one per plugin), and
classes registered in-process (tests, notebooks). The only place that maps names to classes."""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points

from topocli.api.card import BackendCard
from topocli.api.localizer import Localizer
from topocli.core.errors import BackendError

ENTRY_POINT_GROUP = "topocli.backends"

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
