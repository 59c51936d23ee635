"""Options and helpers shared by several commands."""

from __future__ import annotations

from pathlib import Path

from topocli.data.model import Dataset
from topocli.errors import InputError


def split_list(value: str | None) -> list[str] | None:
    if value is None:
        return None
    items = [v.strip() for v in value.split(",") if v.strip()]
    return items or None


def default_eval_sets(ds: Dataset) -> list[str]:
    """Every set but ``train`` in the dataset's order (``train`` only if it is all there is)."""
    names = list(ds.sets)
    evals = [s for s in names if s != "train"]
    return evals or names


def parse_checkpoints(values: tuple[str, ...]) -> dict[str, str]:
    """``--checkpoint SPEC=DIR`` (repeatable) → {spec: dir}."""
    out = {}
    for v in values:
        spec, sep, path = v.partition("=")
        if not sep or not spec or not path:
            raise InputError(f"--checkpoint {v!r}: expected BACKEND=DIR")
        if not Path(path).is_dir():
            raise InputError(f"{path}: checkpoint directory not found")
        out[spec] = path
    return out


def safe_name(spec: str) -> str:
    return spec.replace(":", "-").replace("/", "-")
