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


def register_results(writer, results: list[dict], extra: Callable[[dict], dict] | None = None):
    """Add every simulated environment (``env``, ``sequences``, ``macro_nodes``,
    ``micro_nodes``; ``extra(result)`` more fields of its entry) and its sequences to a
    :class:`topocli.data.native.DatasetWriter`, then finish the dataset with the totals."""
    for r in results:
        writer.add_environment(  # extra first: dataset.json keeps its key order
            r["env"],
            **(extra(r) if extra else {}),
            macro_nodes=r["macro_nodes"],
            micro_nodes=r["micro_nodes"],
        )
        for seq_id, split, rows in r["sequences"]:
            writer.add_sequence(r["env"], seq_id, split, rows)
    writer.finish(
        environments=len(results),
        macro_nodes=sum(r["macro_nodes"] for r in results),
        micro_nodes=sum(r["micro_nodes"] for r in results),
    )
