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


SEGMENTER_HELP = (
    "A local semantic segmentation network (a torch.export .pt2 or a TorchScript .pt) that "
    "gives class images to backends reading semantics (s2g) instead of the dataset's: float "
    "N×3×H×W RGB in [0, 1] → class scores N×C×H×W or ids N×H×W in the label order of the "
    "backend's category table (e.g. --param s2g.categories=cityscapes). Loading it runs what "
    "the file holds: give only one you trust."
)
FUSION_HELP = (
    "rrf: the multi-view Bayes filter of the semantic-scene-graph paper (noise-free odometry "
    "motion, reciprocal rank fusion of the last views) over each backend's per-frame scores "
    "(NAME+rrf; settings with --param rrf.KEY=VALUE)."
)


def with_model_file(
    params: dict[str, dict], specs: list[str], path: Path | None, field: str, flag: str, what: str
) -> dict[str, dict]:
    """``FLAG FILE`` as ``--param NAME.FIELD=FILE`` for every backend among ``specs`` whose
    config has ``field``; an error when none has it. ``what`` names the file in errors."""
    import dataclasses

    from topocli.backend import backend_class, parse_spec

    if path is None:
        return params
    if not path.is_file():
        raise InputError(f"{path}: {what} file not found")
    names = sorted(
        {
            name
            for name in (parse_spec(s)[0] for s in specs)
            if dataclasses.is_dataclass(cfg := backend_class(name).Config)
            and field in {f.name for f in dataclasses.fields(cfg)}
        }
    )
    if not names:
        raise InputError(f"{flag}: none of {', '.join(specs)} reads a {what}")
    out = {k: dict(v) for k, v in params.items()}
    for name in names:
        out.setdefault(name, {})[field] = str(path)
    return out


def with_depth_model(
    params: dict[str, dict], specs: list[str], path: Path | None
) -> dict[str, dict]:
    """``--depth-model FILE`` for the backends that read depth from a depth model (tcgat)."""
    return with_model_file(params, specs, path, "depth_model", "--depth-model", "depth model")


def with_segmenter(params: dict[str, dict], specs: list[str], path: Path | None) -> dict[str, dict]:
    """``--segmenter FILE`` for the backends that read semantics from a segmenter (s2g)."""
    return with_model_file(params, specs, path, "segmenter", "--segmenter", "segmenter")


def with_fusion(spec: str, fusion: str | None) -> str:
    """``spec`` wrapped in the ``--fusion`` wrapper (``netvlad`` → ``netvlad+rrf``), a row
    label kept last; unchanged when it is wrapped so already or no fusion is asked."""
    from topocli.backend import split_label, split_wrappers

    if not fusion or fusion in split_wrappers(spec)[1]:
        return spec
    body, label = split_label(spec)
    return f"{body}+{fusion}" + (f"@{label}" if label else "")
