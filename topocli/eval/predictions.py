"""Per-frame prediction files: one CSV row per frame with the top-20 micro ids, their scores and
the ground truth (``-1`` = unknown)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from topocli.api import TOP_K
from topocli.core.storage import write_text_atomic
from topocli.eval.runner import SequenceRun


def columns(depth: int = TOP_K) -> list[str]:
    """The header of a predictions file whose rows keep ``depth`` candidates."""
    return (
        ["env", "sequence", "set", "frame", "t"]
        + [f"rank{k}" for k in range(1, depth + 1)]
        + [f"score{k}" for k in range(1, depth + 1)]
        + ["gt_micro", "gt_macro", "step_ms"]
    )


COLUMNS = columns()


def predictions_csv(runs: list[SequenceRun], header: bool = True) -> str:
    buf = io.StringIO()
    _write_rows(buf, runs, header)
    return buf.getvalue()


def _write_rows(fh, runs: list[SequenceRun], header: bool) -> None:
    w = csv.writer(fh, lineterminator="\n")
    if header:
        w.writerow(columns(runs[0].ranking.shape[1] if runs else TOP_K))
    for r in runs:
        for k in range(len(r.frame)):
            w.writerow(
                [r.env_id, r.seq_id, r.split, int(r.frame[k]), f"{r.t[k]:.6f}"]
                + [int(v) for v in r.ranking[k]]
                + [f"{v:.6g}" for v in r.scores[k]]
                + [int(r.gt_micro[k]), int(r.gt_macro[k]), f"{r.timings['total'][k] * 1e3:.3f}"]
            )


def write_predictions(runs: list[SequenceRun], path: str | Path) -> Path:
    return write_text_atomic(path, predictions_csv(runs))


def append_predictions(runs: list[SequenceRun], path: str | Path) -> Path:
    """Add ``runs``' rows to ``path`` (the header first when it is new): a streaming compare
    writes each environment's predictions as they arrive, inside its temporary output
    directory (which becomes ``--out`` only when complete)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    new = not path.exists()
    with open(path, "a", encoding="utf-8", newline="") as fh:
        _write_rows(fh, runs, header=new)  # row by row: no copy of an environment's rows
    return path
