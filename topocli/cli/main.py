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


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="topocli")
@click.option("--debug", is_flag=True, help="Show tracebacks on errors.")
def cli(debug: bool) -> None:
    """topocli: which node of a topological map is the camera at, and which method says so best."""


def _register() -> None:
    from topocli.cli import (
        backends,
        bench,
        build_graph,
        compare,
        features,
        graph,
        import_,
        localize,
        simulate,
        train,
    )

    for mod in (
        backends,
        build_graph,
        graph,
        simulate,
        import_,
        features,
        localize,
        train,
        compare,
        bench,
    ):
        for cmd in mod.COMMANDS:
            cli.add_command(cmd)


_register()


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
