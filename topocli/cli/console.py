"""Shared terminal output: tables go to stdout, progress and messages to stderr."""

from __future__ import annotations

from contextlib import contextmanager

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

out = Console(soft_wrap=False, width=200)
err = Console(stderr=True)


def info(msg: str) -> None:
    err.print(msg, highlight=False)


@contextmanager
def progress_bar(description: str, total: int):
    """A rich progress bar on stderr; yields a no-argument ``advance`` callable."""
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err,
        transient=False,
        disable=not err.is_terminal,
    ) as prog:
        task = prog.add_task(description, total=total)
        yield lambda n=1: prog.advance(task, n)
