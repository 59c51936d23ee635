"""Simulating environments in worker processes, in order, with progress."""

from __future__ import annotations

import os
from collections.abc import Callable


def map_tasks(
    fn: Callable[[dict], dict],
    tasks: list[dict],
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[dict]:
    """``[fn(t) for t in tasks]``, in ``workers`` spawned processes (default: one per CPU, at
    most one per task); results come back in task order, so the output does not depend on the
    number of workers. ``progress(done, total)`` after each."""
    workers = workers or min(len(tasks), os.cpu_count() or 1)
    results: list[dict] = []
    if workers <= 1:
        for t in tasks:
            results.append(fn(t))
            if progress:
                progress(len(results), len(tasks))
        return results
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers) as pool:
        for r in pool.imap(fn, tasks):
            results.append(r)
            if progress:
                progress(len(results), len(tasks))
    return results
