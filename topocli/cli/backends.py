"""``topocli backends``: what is installed."""

from __future__ import annotations

import click
from rich.table import Table

from topocli.backends import backend_card, installed_backends
from topocli.cli.console import out


@click.command("backends")
def backends_cmd() -> None:
    """List installed localizer backends (entry-point group topocli.backends).

    Reads each plugin's card, not its model: no torch import (a plugin without a card is
    listed by importing its class)."""
    t = Table(title="Installed backends", title_justify="left")
    for col in ("name", "variants", "modalities", "trainable", "temporal", "package"):
        t.add_column(col)
    for name, where in installed_backends().items():
        try:
            cls = backend_card(name)
        except Exception as exc:  # noqa: BLE001 - a broken plugin is listed, not fatal
            t.add_row(name, "", "", "", "", f"[red]failed to load: {exc}[/red]")
            continue
        t.add_row(
            name,
            ", ".join(sorted(cls.variants)) or "—",
            ", ".join(sorted(cls.modalities)),
            "yes" if cls.trainable else "no",
            "yes" if cls.temporal else "no",
            where.split(":")[0],
        )
    out.print(t)


COMMANDS = [backends_cmd]
