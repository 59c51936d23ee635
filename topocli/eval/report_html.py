"""``report.html``: one self-contained page of a comparison (``compare --html``) — the tables
with their intervals, the recall and precision–recall curves, each row's prediction grid and
timeline, each row's config, training record and model card, and the command line — with every
picture embedded, so that it reads offline, from any folder, without a server."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Any

from topocli.eval.tables import format_cell, run_notes, tables_for

STYLE = """
body { font: 14px/1.45 system-ui, sans-serif; margin: 2em auto; max-width: 1400px; color: #222 }
h1 { font-size: 1.5em } h2 { font-size: 1.2em; margin-top: 2em; border-bottom: 1px solid #ccc }
table { border-collapse: collapse; margin: 0.5em 0 1.5em } caption { text-align: left;
  font-weight: 600; padding: 0.3em 0 }
th, td { border: 1px solid #ddd; padding: 0.25em 0.6em; text-align: right }
td { white-space: nowrap } th:first-child, td:first-child { text-align: left }
td.note { color: #b00; text-align: left; white-space: normal } p.note { color: #a60 }
img { max-width: 100%; border: 1px solid #eee } figure { margin: 1em 0 }
figcaption { color: #555 } pre { background: #f6f6f6; padding: 0.6em; overflow-x: auto }
details { margin: 0.4em 0 } summary { cursor: pointer; font-weight: 600 }
"""


def _png(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def _table(t) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in [t.stub, *t.columns])
    rows = []
    for name, cells, note in t.rows:
        if note:
            body = f'<td class="note" colspan="{len(t.columns)}">{html.escape(note)}</td>'
        else:
            body = "".join(f"<td>{html.escape(format_cell(c))}</td>" for c in cells)
        rows.append(f'<tr data-row="{html.escape(name)}"><td>{html.escape(name)}</td>{body}</tr>')
    return (
        f"<table><caption>{html.escape(t.title)}</caption><thead><tr>{head}</tr></thead>"
        f"<tbody>{''.join(rows)}</tbody></table>"
    )


def _figure(path: Path, caption: str) -> str:
    return (
        f'<figure><img alt="{html.escape(caption)}" src="{_png(path)}">'
        f"<figcaption>{html.escape(caption)}</figcaption></figure>"
    )


def _json_block(title: str, doc: Any) -> str:
    text = json.dumps(doc, indent=1, sort_keys=True, default=str)
    return (
        f"<details><summary>{html.escape(title)}</summary><pre>{html.escape(text)}</pre></details>"
    )


def render_report(results: dict, folder: Path, cards: dict[str, dict] | None = None) -> str:
    """The page of ``results`` (a compare results document) whose pictures lie under
    ``folder`` (recall.png, grids/, timelines/); ``cards``: spec → model card of the rows run
    from the model collection."""
    ds = results.get("dataset", {})
    run = results.get("run", {})
    argv = run.get("argv") or []
    parts = [
        f"<h1>topocli compare: {html.escape(str(ds.get('name', '')))}</h1>",
        "<p>Sets: " + html.escape(", ".join(results.get("sets", []))) + "; dataset "
        f"fingerprint <code>{html.escape(str(ds.get('fingerprint', '')))}</code>.</p>",
        f"<pre>{html.escape(' '.join(map(str, argv)))}</pre>" if argv else "",
        "<h2>Tables</h2>",
        *(_table(t) for t in tables_for(results)),
        *(f'<p class="note">Note: {html.escape(n)}.</p>' for n in run_notes(results)),
    ]
    curves = folder / "recall.png"
    if curves.is_file():
        parts += ["<h2>Recall and precision–recall</h2>", _figure(curves, "recall.png")]
    pictures = results.get("pictures") or {}
    rows = []
    for b in results.get("backends", []):
        spec = b["spec"]
        block = [f'<h3 id="row-{html.escape(spec)}">{html.escape(spec)}</h3>']
        if b.get("status") != "ok":
            block.append(f'<p class="note">{html.escape(str(b.get("error")))}</p>')
        for kind, caption in (("grid", "prediction grid"), ("timeline", "timeline")):
            rel = (pictures.get(spec) or {}).get(kind)
            if rel and (folder / rel).is_file():
                block.append(_figure(folder / rel, f"{spec}: {caption}"))
        if b.get("config") is not None:
            block.append(_json_block("config", b["config"]))
        if b.get("trained"):
            block.append(_json_block("training record", b["trained"]))
        card = (cards or {}).get(spec)
        if card:
            block.append(_json_block("model card", card))
        rows.append("".join(block))
    parts += ["<h2>Rows</h2>", *rows]
    return (
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
        f"<title>topocli compare: {html.escape(str(ds.get('name', '')))}</title>"
        f"<style>{STYLE}</style></head><body>{''.join(parts)}</body></html>\n"
    )
