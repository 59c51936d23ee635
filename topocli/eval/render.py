"""The tables of :mod:`topocli.eval.tables` as a terminal table (rich), Markdown, CSV or LaTeX,
or the results document itself as JSON."""

from __future__ import annotations

import csv
import io
import json

from topocli.core.errors import InputError
from topocli.eval.tables import Table, format_cell, run_notes, tables_for

FORMATS = ("rich", "md", "csv", "latex", "json")


def render_rich(tables: list[Table]):
    from rich.table import Table as RichTable

    out = []
    for t in tables:
        rt = RichTable(title=t.title, title_justify="left", show_lines=False)
        rt.add_column(t.stub, style="bold")
        for g, cols in t.groups:
            for c in cols:
                rt.add_column(f"{g}\n{c}", justify="right")
        ncols = len(t.columns)
        for name, cells, note in t.rows:
            if note:
                rt.add_row(name, f"[red]{note}[/red]", *[""] * (ncols - 1))
            else:
                digits = [2] * ncols
                rt.add_row(name, *[format_cell(c, d) for c, d in zip(cells, digits, strict=True)])
        out.append(rt)
    return out


def render_md(tables: list[Table]) -> str:
    parts = []
    for t in tables:
        lines = [
            f"**{t.title}**",
            "",
            "| " + " | ".join([t.stub, *t.columns]) + " |",
            "|" + "---|" + "---:|" * len(t.columns),
        ]
        for name, cells, note in t.rows:
            vals = [note] + [""] * (len(t.columns) - 1) if note else [format_cell(c) for c in cells]
            lines.append("| " + " | ".join([name, *vals]) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def render_csv(tables: list[Table]) -> str:
    """One block per table; mean and std in separate numeric columns."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    for k, t in enumerate(tables):
        if k:
            buf.write("\n")
        header = ["table", t.stub]
        for col in t.columns:
            header += [f"{col} mean", f"{col} std"]
        w.writerow([*header, "note"])
        for name, cells, note in t.rows:
            row = [k + 1, name]
            for c in cells:
                if isinstance(c, tuple):  # std empty for one environment
                    row += [f"{c[0]:.6f}", "" if c[1] is None else f"{c[1]:.6f}"]
                elif isinstance(c, float):
                    row += [f"{c:.6f}", ""]
                elif isinstance(c, str):  # a label such as an ablation check mark
                    row += [c, ""]
                else:
                    row += ["", ""]
            w.writerow([*row, note or ""])
    return buf.getvalue()


def _latex_escape(s: str) -> str:
    for a, b in (
        ("\\", r"\textbackslash{}"),
        ("&", r"\&"),
        ("%", r"\%"),
        ("_", r"\_"),
        ("#", r"\#"),
        ("@", "@"),
        ("✓", r"$\checkmark$"),  # amssymb
        ("✗", r"$\times$"),
    ):
        s = s.replace(a, b)
    return s


def render_latex(tables: list[Table]) -> str:
    parts = []
    for t in tables:
        ncols = len(t.columns)
        lines = [
            r"\begin{table}[t]",
            r"\centering",
            r"\begin{tabular}{l" + "c" * ncols + "}",
            r"\toprule",
        ]
        lines.append(
            " & ".join(
                [""]
                + [rf"\multicolumn{{{len(c)}}}{{c}}{{{_latex_escape(g)}}}" for g, c in t.groups]
            )
            + r" \\"
        )
        lines.append(
            " & ".join(
                [_latex_escape(t.stub)] + [_latex_escape(c) for _, cols in t.groups for c in cols]
            )
            + r" \\"
        )
        lines.append(r"\midrule")
        for name, cells, note in t.rows:
            if note:
                lines.append(
                    f"{_latex_escape(name)} & \\multicolumn{{{ncols}}}{{l}}{{{_latex_escape(note)}}} \\\\"
                )
            else:
                vals = [
                    _latex_escape(format_cell(c)).replace("±", r"$\pm$").replace("—", "--")
                    for c in cells
                ]
                lines.append(" & ".join([_latex_escape(name), *vals]) + r" \\")
        lines += [
            r"\bottomrule",
            r"\end{tabular}",
            rf"\caption{{{_latex_escape(t.title)}}}",
            r"\end{table}",
        ]
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def render(results: dict, fmt: str, switches=None, paired=None, recall_at=None) -> str | list:
    """Render the tables (with ``switches``: the ablation table; with ``paired`` = (A, B): the
    paired test of two rows); ``rich`` returns renderables, the others text."""
    tables = tables_for(results, switches, paired, recall_at)
    notes = run_notes(results)
    if fmt == "rich":
        from rich.text import Text

        return render_rich(tables) + [Text(f"note: {n}", style="yellow") for n in notes]
    if fmt == "md":
        return render_md(tables) + "".join(f"\nNote: {n}.\n" for n in notes)
    if fmt == "csv":
        return render_csv(tables)
    if fmt == "latex":
        return render_latex(tables)
    if fmt == "json":
        return json.dumps(results, indent=2) + "\n"
    raise InputError(f"unknown format {fmt!r} (one of {', '.join(FORMATS)})")
