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


def parse_overrides(items: tuple[str, ...], option: str = "--set") -> dict:
    """``KEY=VALUE`` pairs; VALUE is JSON where it parses (numbers, booleans, lists), else text."""
    import json

    out = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise InputError(f"{option} {item!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            out[key.strip()] = raw
    return out


def parse_params(items: tuple[str, ...]) -> dict[str, dict]:
    """``--param TARGET.KEY=VALUE`` → {target: {key: value}}; TARGET is a backend name (every
    variant of it), a ``name:variant`` spec, or a wrapper (``seq``)."""
    out: dict[str, dict] = {}
    for item in items:
        lhs, sep, _ = item.partition("=")
        target, dot, key = lhs.strip().rpartition(".")
        if not sep or not dot or not target or not key:
            raise InputError(f"--param {item!r}: expected BACKEND.KEY=VALUE (e.g. seq.length=5)")
        out.setdefault(target, {}).update(parse_overrides((item[len(target) + 1 :],), "--param"))
    return out


PARAM_HELP = (
    "Override a config field of a backend (name, name:variant) or wrapper (seq) as "
    "TARGET.KEY=VALUE, e.g. patchnetvlad:5.fusion=rrf or seq.length=5; repeatable."
)

GRIDS_HELP = (
    "Also write prediction grids (N queries, each beside its top-5 map images, framed green or "
    "red by the ground truth) and per-frame timelines of predicted vs true place."
)


DEPTH_MODEL_HELP = (
    "A local monocular depth network (e.g. an exported Monodepth2: a torch.export .pt2 or a "
    "TorchScript .pt) that gives depth to backends reading depth (tcgat) on data without "
    "depth images: float N×3×H×W RGB in [0, 1] → N×1×H×W metres. Loading it runs what the file holds: give only one you trust."
)


def with_depth_model(
    params: dict[str, dict], specs: list[str], path: Path | None
) -> dict[str, dict]:
    """``--depth-model FILE`` as ``--param NAME.depth_model=FILE`` for every backend among
    ``specs`` whose config has that field; an error when none has it."""
    import dataclasses

    from topocli.backend import backend_class, parse_spec

    if path is None:
        return params
    if not path.is_file():
        raise InputError(f"{path}: depth model file not found")
    names = sorted(
        {
            name
            for name in (parse_spec(s)[0] for s in specs)
            if dataclasses.is_dataclass(cfg := backend_class(name).Config)
            and "depth_model" in {f.name for f in dataclasses.fields(cfg)}
        }
    )
    if not names:
        raise InputError(
            f"--depth-model: none of {', '.join(specs)} reads depth from a depth model (tcgat does)"
        )
    out = {k: dict(v) for k, v in params.items()}
    for name in names:
        out.setdefault(name, {})["depth_model"] = str(path)
    return out
