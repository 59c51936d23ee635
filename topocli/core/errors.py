"""Errors with a one-line message and an optional hint (docs/architecture.md, 'Errors').

The CLI prints ``error: <message>`` (and ``hint: <hint>``) to stderr and exits with
``exit_code``: 2 for bad input, 1 for an internal failure.
"""

from __future__ import annotations


class TopocliError(Exception):
    """Base class: something the user can act on."""

    exit_code = 1

    def __init__(self, message: str, hint: str | None = None):
        super().__init__(message)
        self.message = message
        self.hint = hint

    def __str__(self) -> str:
        return self.message


class InputError(TopocliError):
    """Bad input: a file, an argument or a dataset that cannot be used as given."""

    exit_code = 2


class GraphError(InputError):
    """An invalid topological graph (graph.json or its files)."""


class DatasetError(InputError):
    """An invalid dataset (dataset.json, frames.csv or images)."""


class BackendError(InputError):
    """An unknown backend, variant, checkpoint, or a backend that cannot run on the given data."""


def closest(name: str, choices, cutoff: float = 0.5) -> str | None:
    """The choice a misspelt ``name`` most likely meant: one equal but for case, else the
    closest by difflib's ratio at or above ``cutoff``; None when nothing is close. The one
    suggestion rule of every "did you mean …?" message."""
    import difflib

    choices = list(choices)
    lowered = {c.lower(): c for c in choices}
    if name.lower() in lowered:
        return lowered[name.lower()]
    close = difflib.get_close_matches(name, choices, n=1, cutoff=cutoff)
    return close[0] if close else None
