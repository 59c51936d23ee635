"""``topocli models [list|verify|add]``: the model collection (topocli.api.collection)."""

from __future__ import annotations

import json
from pathlib import Path

import click
from rich.table import Table

from topocli.cli.console import out
from topocli.core.errors import InputError


@click.group("models", invoke_without_command=True)
@click.pass_context
def models_group(ctx: click.Context) -> None:
    """The model collection: trained checkpoints shipped with topocli (or TOPOCLI_MODELS=DIR),
    used as --checkpoint BACKEND=models:NAME."""
    if ctx.invoked_subcommand is None:
        ctx.invoke(list_cmd)


def _row_text(card: dict) -> str:
    row = card.get("results") or {}
    parts = []
    for name in ("test", "test-ph"):
        m = row.get(name) or {}
        if "mna" in m:
            parts.append(f"{name} {m['mna']:.2f}/{m.get('oha', float('nan')):.2f}")
    return ", ".join(parts) or "—"


@models_group.command("list")
@click.option(
    "--format", "fmt", type=click.Choice(["rich", "json"]), default="rich", show_default=True
)
def list_cmd(fmt: str = "rich") -> None:
    """List the models: backend, epochs, size and the MNA / OHA their card records."""
    from topocli.api.collection import cards, collection_root

    found = cards()
    if fmt == "json":
        click.echo(json.dumps(found, indent=2))
        return
    t = Table(title=f"models in {collection_root()}", title_justify="left")
    for col in ("name", "backend", "data", "epochs", "MB", "MNA / OHA"):
        t.add_column(col, justify="right" if col in ("epochs", "MB") else "left")
    for c in found:
        data = c.get("data") or {}
        t.add_row(
            f"models:{c['name']}",
            c.get("spec", c.get("backend", "?")),
            str(data.get("preset", "—")),
            str(c.get("epochs_run") or "—"),
            f"{c.get('weights', {}).get('bytes', 0) / 1e6:.1f}",
            _row_text(c),
        )
    out.print(t)
    if not found:
        click.echo("(no models)")


@models_group.command("verify")
def verify_cmd() -> None:
    """Check every model: its card, its weights' sha256, and that it loads into the
    installed backend. Exit 1 when any fails."""
    from topocli.api.collection import PREFIX, cards
    from topocli.backends import create_backend
    from topocli.core.errors import TopocliError

    failed = 0
    found = cards()
    for card in found:
        ref = PREFIX + card["name"]
        try:  # loading a models:NAME checks its card first (topocli.api.checkpoint)
            create_backend(card.get("spec", card["backend"]), checkpoint=ref)
            w = card.get("weights", {})
            click.echo(
                f"ok      {ref}  {w.get('bytes', 0) / 1e6:.1f} MB  sha256 {w['sha256'][:16]}…"
            )
        except TopocliError as exc:
            failed += 1
            click.echo(f"FAILED  {ref}: {exc.message}")
    click.echo(f"{len(found) - failed} of {len(found)} models verified")
    if failed:
        raise SystemExit(1)


@models_group.command("add")
@click.argument("name")
@click.option("--checkpoint", type=click.Path(path_type=Path), required=True)
@click.option(
    "--results",
    type=click.Path(path_type=Path),
    default=None,
    help="A compare results.json: the card records this model's row (its metrics per set) "
    "and the fingerprint of the dataset it was compared on.",
)
@click.option("--row", default=None, help="The row of --results (default: the backend's spec).")
@click.option("--data-preset", default=None, help="The simulator preset of the training data.")
@click.option("--wall-seconds", type=float, default=None, help="The training's wall time.")
@click.option(
    "--commit",
    default=None,
    help="The project commit that trained it (default: the checkpoint's record, else this one).",
)
@click.option("--overwrite", is_flag=True)
def add_cmd(
    name: str,
    checkpoint: Path,
    results: Path | None,
    row: str | None,
    data_preset: str | None,
    wall_seconds: float | None,
    commit: str | None,
    overwrite: bool,
) -> None:
    """Add a checkpoint directory to the collection as NAME (weights stored in float16)."""
    import re

    from topocli.api.collection import add_model, collection_root
    from topocli.core.provenance import git_commit
    from topocli.core.storage import read_json

    if not re.fullmatch(r"[a-z0-9][a-z0-9._-]*", name):
        raise InputError(f"{name!r}: a model name is lower-case letters, digits, '.', '_', '-'")
    if not (checkpoint / "config.json").is_file():
        raise InputError(f"{checkpoint}: not a checkpoint directory (no config.json)")
    doc = read_json(checkpoint / "config.json", InputError, "checkpoint config")
    extra: dict = {
        "data": {"preset": data_preset},  # its name and fingerprint: the training record's
        "commit": commit or (doc.get("train") or {}).get("commit") or git_commit(),
        "wall_seconds": wall_seconds,
    }
    if results is not None:
        res = read_json(results, InputError, "results")
        want = row or doc.get("spec", doc["backend"])
        rows = {b["spec"]: b for b in res.get("backends", [])}
        if want not in rows:
            raise InputError(f"{results}: no row {want!r} (rows: {', '.join(rows)})")
        extra["results"] = {
            s: {k: v.get("mean") for k, v in d.get("metrics", {}).items()}
            for s, d in rows[want].get("sets", {}).items()
        }
        extra["results_dataset_fingerprint"] = res.get("dataset", {}).get("fingerprint")
    path = add_model(name, checkpoint, extra, collection_root(), overwrite)
    click.echo(f"added models:{name} ({path})")


COMMANDS = [models_group]
