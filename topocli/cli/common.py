"""Options and helpers shared by several commands."""

from __future__ import annotations

from pathlib import Path

from topocli.core.errors import InputError, closest
from topocli.data.model import Dataset


def split_list(value: str | None) -> list[str] | None:
    if value is None:
        return None
    items = [v.strip() for v in value.split(",") if v.strip()]
    return items or None


def did_you_mean(name: str, choices, cutoff: float = 0.5) -> str:
    """`` (did you mean X?)`` for the closest of ``choices`` to ``name``, or ``""``."""
    best = closest(name, choices, cutoff)
    return f" (did you mean {best}?)" if best else ""


def resolve_sets(ds: Dataset, names: list[str] | None, option: str = "--set") -> list[str]:
    """The dataset's sets named by ``names`` (matched case-insensitively: tables print
    ``Test-Shift``); every set but ``train`` when none is given. An unknown name is a usage
    error naming the closest set."""
    if not names:
        return default_eval_sets(ds)
    by_lower = {s.lower(): s for s in ds.sets}
    out = []
    for n in names:
        found = n if n in ds.sets else by_lower.get(n.lower())
        if found is None:
            raise InputError(
                f"{option} {n!r}: dataset {ds.root} has no such set{did_you_mean(n, ds.sets)}",
                hint=f"its sets: {', '.join(ds.sets)}",
            )
        if found not in out:
            out.append(found)
    return out


def join_lists(values: tuple[str, ...] | str | None) -> list[str] | None:
    """A repeatable, comma-separated option (``--set test --set test-ph`` or
    ``--set test,test-ph``) as one list, or None when not given."""
    if values is None:
        return None
    if isinstance(values, str):
        values = (values,)
    items = [x for v in values for x in (split_list(v) or [])]
    return items or None


def default_eval_sets(ds: Dataset) -> list[str]:
    """Every set but ``train`` in the dataset's order (``train`` only if it is all there is)."""
    names = list(ds.sets)
    evals = [s for s in names if s != "train"]
    return evals or names


def parse_checkpoints(values: tuple[str, ...]) -> dict[str, str]:
    """``--checkpoint SPEC=DIR`` (repeatable) → {spec: dir}; DIR may be ``models:NAME``, a
    model of the collection (topocli.api.collection)."""
    out = {}
    for v in values:
        spec, sep, path = v.partition("=")
        if not sep or not spec or not path:
            raise InputError(f"--checkpoint {v!r}: expected BACKEND=DIR")
        if path.startswith("models:"):
            _check_model(spec, path)
        elif not Path(path).is_dir():
            raise InputError(f"{path}: checkpoint directory not found")
        out[spec] = path
    return out


def _check_model(spec: str, ref: str) -> None:
    """A collection model's card against the installed backend, before any work (one line)."""
    from topocli.api.collection import check_card
    from topocli.backends import BackendSpec, backend_class
    from topocli.core.errors import BackendError

    try:
        check_card(ref, backend_class(BackendSpec.parse(spec).name))
    except BackendError as exc:
        raise InputError(exc.message, hint=exc.hint) from None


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


def load_config_file(path: Path | None) -> dict[str, dict]:
    """``--config FILE.toml``: one table per target, e.g. ``[netvlad]`` ``clusters = 32``,
    ``["patchnetvlad:5"]``, ``[seq]``; the same overrides as ``--param TARGET.KEY=VALUE``."""
    import tomllib

    if path is None:
        return {}
    try:
        doc = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: config file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: unreadable config file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    out: dict[str, dict] = {}
    for target, table in doc.items():
        if not isinstance(table, dict):
            raise InputError(
                f"{path}: {target} = {table!r} at the top level; give each setting in the table "
                f"of its backend or wrapper, e.g. [netvlad] then clusters = 32"
            )
        for key, value in table.items():
            if isinstance(value, dict):
                raise InputError(
                    f"{path}: [{target}] {key} is a table; a backend spec with a dot or colon "
                    f'is quoted, e.g. ["patchnetvlad:5"]'
                )
            out.setdefault(target, {})[key] = value
    return out


def gather_params(
    items: tuple[str, ...], config: Path | None
) -> tuple[dict[str, dict], frozenset[str]]:
    """``--config FILE`` then ``--param`` (which wins) as one {target: {key: value}}, and the
    targets only the file names (a file may hold tables for backends outside this run)."""
    out = load_config_file(config)
    from_file = frozenset(out)
    given = parse_params(items)
    for target, values in given.items():
        out.setdefault(target, {}).update(values)
    return out, from_file - frozenset(given)


CONFIG_FILE_HELP = (
    "A TOML file of overrides, one table per backend or wrapper ([netvlad] clusters = 32); "
    "the same as --param, which wins where both set a key. Recorded in the outputs."
)


def plot_option(help_text: str):
    """``--plot``: a flag that writes the picture into the command's output folder (the old
    ``--plot PATH`` form still works for one release)."""
    import click

    return click.option(
        "--plot", "plot", is_flag=False, flag_value="", default=None, metavar="", help=help_text
    )


def plot_target(value: str | None, folder: Path | None, name: str, command: str) -> Path | None:
    """Where ``--plot`` writes: ``folder/name`` for the flag, the old path form with a
    deprecation line, None without ``--plot``."""
    from topocli.cli.console import deprecated

    if value is None:
        return None
    if value == "":
        if folder is None:
            raise InputError(f"{command} --plot writes into the output folder: give --out DIR")
        return folder / name
    deprecated(
        f"{command} --plot {value}: --plot is a flag now ({name} in the output folder); the "
        "path form goes in the next release"
    )
    return Path(value)


SET_HELP = (
    "Evaluation set(s), comma-separated or repeated (default: every set but train); matched "
    "case-insensitively."
)
RECALL_RADIUS_HELP = "Recall@N@ρ radius in metres (default: the dataset's)."
OVERWRITE_HELP = (
    "Replace an earlier output of topocli in --out (only the files its manifest lists; a folder "
    "holding anything else is refused)."
)

RECALL_AT_HELP = (
    "The recall table at these N: hop R@N (within one hop) and Recall@N@ρ (within the recall "
    "radius), e.g. 1,5,20 as the RGB-D paper."
)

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


def backends_with_field(specs: list[str], field: str) -> list[str]:
    """The names of the backends among ``specs`` whose config has ``field``, sorted."""
    import dataclasses

    from topocli.backends import BackendSpec, backend_class

    return sorted(
        {
            name
            for name in (BackendSpec.parse(s).name for s in specs)
            if dataclasses.is_dataclass(cfg := backend_class(name).Config)
            and field in {f.name for f in dataclasses.fields(cfg)}
        }
    )


def with_model_file(
    params: dict[str, dict], specs: list[str], path: Path | None, field: str, flag: str, what: str
) -> dict[str, dict]:
    """``FLAG FILE`` as ``--param NAME.FIELD=FILE`` for every backend among ``specs`` whose
    config has ``field``; an error when none has it. ``what`` names the file in errors."""
    if path is None:
        return params
    if not path.is_file():
        raise InputError(f"{path}: {what} file not found")
    names = backends_with_field(specs, field)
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
    import dataclasses

    from topocli.backends import BackendSpec

    parsed = BackendSpec.parse(spec)
    if not fusion or fusion in parsed.wrappers:
        return spec
    return str(dataclasses.replace(parsed, wrappers=(*parsed.wrappers, fusion)))


PRECISION_HELP = (
    "Mixed precision of the backends that support it (netvlad, patchnetvlad, grnn, goln, "
    "stgln, csmg, tcgat): fp32 (results as ever), bf16, or fp16 (inference only); the others "
    "run in fp32."
)


def precision_option(fn):
    """``--precision``, default fp32."""
    import click

    return click.option(
        "--precision",
        type=click.Choice(["fp32", "bf16", "fp16"]),
        default="fp32",
        show_default=True,
        help=PRECISION_HELP,
    )(fn)


def with_precision(params: dict[str, dict], specs: list[str], precision: str) -> dict[str, dict]:
    """``--precision P`` as ``--param NAME.precision=P`` for every backend among ``specs``
    whose config has the field (a ``--param`` of its own wins); fp32 changes nothing, and a
    precision none of them supports is an error."""
    if precision == "fp32":
        return params
    names = backends_with_field(specs, "precision")
    if not names:
        raise InputError(f"--precision {precision}: none of {', '.join(specs)} runs in another "
                         "precision than fp32")  # fmt: skip
    out = {k: dict(v) for k, v in params.items()}
    for name in names:
        out.setdefault(name, {}).setdefault("precision", precision)
    return out


DEVICE_HELP = (
    "Torch device: auto (a GPU where there is one, for the backends that run on one), cpu, "
    "cuda, cuda:N or mps."
)


def device_option(fn):
    """``--device``, default auto."""
    import click

    return click.option("--device", default="auto", show_default=True, help=DEVICE_HELP)(fn)


def resolve_device_option(value: str) -> str:
    """The ``--device`` value resolved against this machine (exit 2 for a device it lacks)."""
    from topocli.features.runtime import resolve_device

    return resolve_device(value)
