"""Entry point: the click group and the error policy of DESIGN §7.

Bad input prints one ``error: …`` line (and a ``hint: …``) on stderr and exits 2; an internal
failure exits 1; Ctrl-C exits 130. ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import sys
import traceback

import click

from topocli import __version__
from topocli.errors import TopocliError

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
@click.option("--debug", is_flag=True, help="Show tracebacks on errors.")
def cli(debug: bool) -> None:
    """topocli: which node of a topological map is the camera at, and which method says so best."""


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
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
