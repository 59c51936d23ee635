"""A backend's card: what ``topocli backends`` lists about it, readable without importing its
model, and the lazy module attributes that keep a plugin package light."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from topocli.api.localizer import Localizer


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
