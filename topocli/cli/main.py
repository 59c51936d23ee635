"""Entry point: the click group and the error policy (docs/architecture.md, 'Errors').

Bad input prints one ``error: …`` line (and a ``hint: …``) on stderr and exits 2; an internal
failure exits 1; Ctrl-C exits 130. ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import sys
import traceback

import click

from topocli.core.errors import TopocliError
from topocli.core.version import __version__

# Command name → (module under topocli.cli, attribute, one-line help). Modules are imported
# only when their command runs, so ``--help`` and ``--version`` never import torch, faiss or
# pybullet (tests/test_cli.py checks every entry resolves to its command, and no torch import).
COMMANDS = {
    "active": ("active", "active_group", "Active localisation: next-best-view planning."),
    "backends": ("backends", "backends_cmd", "List installed localizer backends."),
    "bench": ("bench", "bench_cmd", "Measure prepare and per-stage step latency."),
    "build-graph": ("build_graph", "build_graph_cmd", "Build a topological graph from a map."),
    "compare": ("compare", "compare_cmd", "Compare backends on a dataset: tables and plots."),
    "export": ("import_", "export_group", "Write a dataset in another tool's layout."),
    "features": ("features", "features_group", "Backbone features: cache and diagnostics."),
    "graph": ("graph", "graph_group", "Inspect a topological graph."),
    "import": ("import_", "import_group", "Convert recordings into a topocli dataset."),
    "localize": ("localize", "localize_cmd", "Localize every frame of a dataset's sequences."),
    "markers": ("markers", "markers_group", "ID markers: make, detect, label a walk."),
    "models": ("models", "models_group", "The model collection: list, verify, add."),
    "report": ("compare", "report_cmd", "Re-render the tables of a results.json."),
    "simulate": ("simulate", "simulate_cmd", "Generate worlds, graphs and flights."),
    "train": ("train", "train_cmd", "Train a backend and write a checkpoint."),
}


class LazyGroup(click.Group):
    """A click group that imports a command's module only when that command is used."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in COMMANDS:
            return None
        import importlib

        module, attr, _ = COMMANDS[name]
        return getattr(importlib.import_module(f"topocli.cli.{module}"), attr)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        with formatter.section("Commands"):
            formatter.write_dl([(name, COMMANDS[name][2]) for name in self.list_commands(ctx)])


@click.group(
    cls=LazyGroup,
    context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100},
)
@click.version_option(__version__, prog_name="topocli")
@click.option(
    "--debug", is_flag=True, help="Show tracebacks on errors (before or after the command)."
)
@click.option(
    "--quiet", "-q", is_flag=True, help="Only tables and errors: no progress or messages."
)
def cli(debug: bool, quiet: bool) -> None:
    """topocli: which node of a topological map is the camera at, and which method says so best."""


# Options of the whole program, accepted before or after the sub-command.
GLOBAL_FLAGS = ("--debug", "--quiet", "-q")

# Old spellings that keep working for one release: (command path, old) → new.
RENAMED = {
    ("compare", "--sets"): "--set",
    ("compare", "--radius"): "--recall-radius",
    ("localize", "--radius"): "--recall-radius",
    ("train", "--sets"): "--train-set",
    ("features extract", "--sets"): "--set",
    ("import posed", "--radius"): "--recall-radius",
    ("import tum", "--radius"): "--recall-radius",
    ("import vpr", "--ref"): "--map",
    ("import vpr", "--ref-positions"): "--map-positions",
}


def _command_path(argv: list[str]) -> str:
    """``import vpr`` for ``import vpr --ref …``: the command and its sub-command."""
    words = [a for a in argv[:2] if not a.startswith("-")]
    if words and words[0] in ("import", "export", "active", "graph", "features", "markers"):
        return " ".join(words[:2])
    return words[0] if words else ""


def normalise_argv(argv: list[str]) -> tuple[list[str], set[str]]:
    """Global flags moved in front of the sub-command (they may be typed anywhere before a
    ``--``), and old option spellings replaced by their new ones with a deprecation line."""
    from topocli.cli.console import deprecated

    end = argv.index("--") if "--" in argv else len(argv)
    flags = {a for a in argv[:end] if a in GLOBAL_FLAGS}
    rest = [a for i, a in enumerate(argv) if i >= end or a not in GLOBAL_FLAGS]
    path = _command_path(rest)
    end = rest.index("--") if "--" in rest else len(rest)
    out = []
    for i, a in enumerate(rest):
        name, eq, value = a.partition("=")
        new = RENAMED.get((path, name)) if i < end and name.startswith("--") else None
        if new:
            deprecated(f"topocli {path} {name} is now {new}; {name} goes in the next release")
            a = new + eq + value
        out.append(a)
    return sorted(flags) + out, flags


def main(argv: list[str] | None = None) -> None:
    from topocli.cli import console
    from topocli.core import provenance

    argv = list(sys.argv[1:] if argv is None else argv)
    provenance.ARGV = ["topocli", *argv]
    argv, flags = normalise_argv(argv)
    debug = "--debug" in flags
    console.QUIET = bool(flags & {"--quiet", "-q"})
    console.reset_clock()
    try:
        with console.noise_to_log(), console.topocli_warnings():
            rc = cli.main(args=argv, prog_name="topocli", standalone_mode=False)
        sys.exit(rc or 0)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except (click.Abort, KeyboardInterrupt):
        print("error: interrupted; nothing was written", file=sys.stderr)
        sys.exit(130)
    except TopocliError as exc:
        if debug:
            traceback.print_exc()
        print(f"error: {exc.message}", file=sys.stderr)
        if exc.hint:
            print(f"hint: {exc.hint}", file=sys.stderr)
        sys.exit(exc.exit_code)
    except Exception as exc:  # noqa: BLE001 - the last line of defence: one line, exit 1
        if debug:
            traceback.print_exc()
        print(f"error: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        print("hint: re-run with --debug for the traceback and report it", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
