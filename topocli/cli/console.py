"""Shared terminal output: tables go to stdout, progress and messages to stderr.

In a terminal, progress is a rich bar; elsewhere (a log file, CI) it is plain lines, one per
stage and one per quarter of the work, each with the elapsed time. ``--quiet`` keeps only
errors, deprecation lines and the tables.
"""

from __future__ import annotations

import logging
import time
from contextlib import contextmanager, suppress
from pathlib import Path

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
err = Console(stderr=True, soft_wrap=True)  # one line a message, also in logs

QUIET = False
_T0 = time.perf_counter()


def reset_clock() -> None:
    """Elapsed times count from here (the start of a command)."""
    global _T0
    _T0 = time.perf_counter()


def elapsed() -> float:
    return time.perf_counter() - _T0


def info(msg: str) -> None:
    if not QUIET:
        err.print(msg, highlight=False, markup=False)


def stage(msg: str) -> None:
    """One line for a stage of the work, with the elapsed time (terminal or not)."""
    info(f"[{elapsed():7.1f} s] {msg}")


def deprecated(msg: str) -> None:
    """A deprecated spelling still works for one release; say so even with --quiet."""
    err.print(f"deprecated: {msg}", highlight=False, markup=False)


class _Bar:
    """Advance by steps and name the current one: a rich bar in a terminal, plain lines at
    each quarter of the total elsewhere."""

    def __init__(self, prog: Progress | None, description: str, total: int):
        self.prog, self.description, self.total, self.done = prog, description, total, 0
        self.task = prog.add_task(description, total=total) if prog is not None else None
        self._quarter = 0

    def __call__(self, n: int = 1) -> None:
        self.done += n
        if self.prog is not None:
            self.prog.advance(self.task, n)
            return
        quarter = 4 * self.done // max(self.total, 1)
        if quarter > self._quarter and self.done < self.total:
            self._quarter = quarter
            stage(f"{self.description}: {self.done}/{self.total} steps")

    def grow(self, n: int = 1) -> None:
        """Count ``n`` more steps (work found on the way: a training)."""
        self.total += n
        if self.prog is not None:
            self.prog.update(self.task, total=self.total)

    def describe(self, what: str, line: bool = False) -> None:
        """Name the step now running (``grnn: preparing env-003``); with ``line``, off a
        terminal, also say it in a plain line (a stage that can take minutes)."""
        if self.prog is not None:
            self.prog.update(self.task, description=f"{self.description} · {what}")
        elif line:
            stage(f"{self.description}: {what}")


@contextmanager
def progress_bar(description: str, total: int):
    """Yields a callable ``advance(n=1)`` with a ``describe(text)`` method."""
    if QUIET or not err.is_terminal:
        bar = _Bar(None, description, total)
        stage(f"{description}: {total} steps")
        yield bar
        stage(f"{description}: {bar.done}/{total} steps done")
        return
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err,
        transient=False,
    ) as prog:
        yield _Bar(prog, description, total)


def written_files(folder: Path) -> list[str]:
    """The files under ``folder`` (relative), as a summary lists them."""
    from topocli.core.storage import MANIFEST, files_under

    return [f for f in files_under(Path(folder)) if f != MANIFEST]


def summarise_written(folder: Path, files: list[str], show: int = 6) -> None:
    """The final summary: every file written into ``folder``, folders of many files as a
    count (the folder's manifest lists each)."""
    from collections import defaultdict

    from topocli.core.storage import MANIFEST

    groups: dict[str, list[str]] = defaultdict(list)
    for f in files:
        head, sep, _ = f.partition("/")
        groups[head + "/" if sep else f].append(f)
    lines = []
    for key in sorted(groups):
        members = groups[key]
        if key.endswith("/") and len(members) > show:
            lines.append(f"  {folder / key}  ({len(members)} files, listed in {MANIFEST})")
        else:
            lines.extend(f"  {folder / m}" for m in members)
    info(f"wrote {len(files)} files into {folder}:")
    for line in lines:
        info(line)


# -- third-party noise -----------------------------------------------------------------------
# Libraries print to the process's stderr on their own (faiss's clustering warnings from C++,
# Python warnings of torch or scikit-learn). While a command runs, those go to a log file; the
# command's own lines keep the terminal. A command with an output folder keeps the log there.
_log_path: Path | None = None
_kept = False


@contextmanager
def noise_to_log():
    """Send the process's stderr (file descriptor 2) and Python warnings to a log file for
    the block; this module's console keeps writing to the original stderr. Where stderr is
    not a real file descriptor (a test's captured stream) only the warnings are redirected."""
    import os
    import sys
    import tempfile
    import warnings

    global _log_path, _kept
    _kept = False
    fd, name = tempfile.mkstemp(prefix="topocli-", suffix=".log")
    _log_path = Path(name)
    log = os.fdopen(fd, "a", encoding="utf-8", buffering=1)
    saved = None
    try:
        sys.stderr.flush()
        if sys.stderr.fileno() == 2:
            saved = os.dup(2)
    except (AttributeError, OSError, ValueError):
        saved = None
    old_file = err._file  # None: rich writes to whatever sys.stderr is at each call
    if saved is not None:
        err.file = os.fdopen(os.dup(saved), "w", encoding="utf-8", buffering=1)
        os.dup2(log.fileno(), 2)
    old_show = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        log.write(warnings.formatwarning(message, category, filename, lineno, line))

    warnings.showwarning = show
    try:
        yield _log_path
    finally:
        warnings.showwarning = old_show
        if saved is not None:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            err.file.close()
            err.file = old_file
        log.close()
        path, _log_path, kept, _kept = _log_path, None, _kept, False
        if kept:
            path.unlink(missing_ok=True)
        elif path.exists() and path.stat().st_size:
            info(f"third-party messages of this run: {path}")
        else:
            path.unlink(missing_ok=True)


def keep_log(folder: Path) -> None:
    """Copy the third-party messages so far into ``folder``/log.txt (an output folder being
    written) when there are any."""
    import shutil
    import sys

    if _log_path is None:
        return
    with suppress(AttributeError, OSError, ValueError):
        sys.stderr.flush()
    global _kept
    if _log_path.exists() and _log_path.stat().st_size:
        shutil.copyfile(_log_path, Path(folder) / "log.txt")
        _kept = True


def warn(msg: str) -> None:
    """A warning the user should read (shown even with --quiet)."""
    err.print(f"warning: {msg}", highlight=False, markup=False)


class WarningHandler(logging.Handler):
    """topocli's own log warnings (logger ``topocli``) as ``warning:`` lines on the console
    (library messages go to the run's log file instead)."""

    def emit(self, record: logging.LogRecord) -> None:
        warn(record.getMessage())


@contextmanager
def topocli_warnings():
    logger = logging.getLogger("topocli")
    handler = WarningHandler(logging.WARNING)
    logger.addHandler(handler)  # root has none: lastResort (stderr, now the log) is not used
    try:
        yield
    finally:
        logger.removeHandler(handler)
