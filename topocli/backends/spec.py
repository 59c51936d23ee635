"""The backend spec grammar, ``name[:variant][+wrapper…][@label]``: parsed once where a spec
enters (the command line, a config file, a library call) into a typed :class:`BackendSpec`,
which is what every later step and every worker process receives."""

from __future__ import annotations

import functools
from dataclasses import dataclass

from topocli.core.errors import BackendError, closest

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
                + close_to(w, WRAPPERS)
            )
    name, _, variant = base.strip().partition(":")
    if not name:
        raise BackendError(f"backend spec {text!r}: empty backend name")
    return BackendSpec(name, variant or None, tuple(wrappers), label if sep else None)


def close_to(name: str, choices) -> str:
    """'; did you mean X?' for the closest of ``choices``, or ''."""
    best = closest(name, sorted(choices))
    return f"; did you mean {best}?" if best else ""
