"""Results documents and their tables and plots.

``results.json`` (schema ``topocli.results/1``) holds everything needed to re-render: per backend
and set the per-environment metrics, their mean ± std, the R@N curves, and latency per stage.
Tables are laid out like Table I of Felicioni et al., "Vision-based Topological Localization for
MAVs" (rows = backends, column groups = sets, MNA and OHA as mean ± std), plus a second table with
R@1/5/10, Recall@1@ρ and latency.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from topocli.errors import InputError, closest

RESULTS_SCHEMA = "topocli.results/1"
FORMATS = ("rich", "md", "csv", "latex", "json")
SET_LABELS = {
    "train": "Train",
    "tr-t": "Tr-T",
    "tr-a": "Tr-A",
    "test": "Test",
    "test-ph": "Test-Ph",
    "test-night": "Test-Night",
    "test-season": "Test-Season",
    "test-shift": "Test-Shift",
}


@dataclass
class Table:
    """A two-level table: column groups (label, sub-columns) and rows of cells.

    A cell is a float, a (mean, std) pair, a string, or None; a row whose backend failed has a
    ``note`` that spans the value columns instead.
    """

    title: str
    stub: str
    groups: list[tuple[str, list[str]]]
    rows: list[tuple[str, list[Any], str | None]]

    @property
    def columns(self) -> list[str]:
        return [f"{g} {c}".strip() for g, cols in self.groups for c in cols]


def metric_label(key: str, rho: float | None = None) -> str:
    """The one printed name of a results.json metric key, used by every table and picture:
    hop recall (``r@N``: a place within one hop of the truth in the top N), place recall
    (``p@N``: the true place in the top N), metric recall (``recall@N@rho``: a place within ρ
    metres), place-recognition recall (``vpr@N``: a true match in the top N), and the
    precision–recall summaries; ``/all`` marks the over-all-queries form."""
    base, _, over = key.partition("/")
    fixed = {
        "mna": "MNA",
        "oha": "OHA",
        "micro": "micro-node acc.",
        "top1": "top-1 acc.",
        "pr_auc": "PR AUC",
        "pr_r100p": "R@100%P",
    }
    if base in fixed:
        label = fixed[base]
    else:
        kind, _, rest = base.partition("@")
        n = rest.split("@")[0]
        label = {
            "r": f"hop R@{n}",
            "p": f"place R@{n}",
            "vpr": f"VPR R@{n}",
            "recall": f"R@{n}@{rho:g}m" if rho is not None else f"R@{n}@ρ",
        }.get(kind, key)
    return label + (" (all queries)" if over else "")


def _fmt(cell: Any, digits: int = 2) -> str:
    if cell is None:
        return "—"
    if isinstance(cell, tuple):
        m, s = cell
        if math.isnan(m):
            return "—"
        # one environment has no spread: its mean alone (the column says n = 1)
        return f"{m:.{digits}f}" if s is None else f"{m:.{digits}f} ± {s:.{digits}f}"
    if isinstance(cell, float):
        return "—" if math.isnan(cell) else f"{cell:.{digits}f}"
    return str(cell)


def _metric(res: dict, split: str, name: str) -> tuple[float, float | None] | None:
    st = res.get("sets", {}).get(split, {})
    m = st.get("metrics", {}).get(name)
    if m is None:
        return None
    return (m["mean"], None if st.get("n_envs", 0) == 1 else m["std"])


def set_label(results: dict, split: str) -> str:
    """A set's column label with its number of environments (``Test (n=4)``): the ± after a
    mean is the spread over those environments; with one there is none."""
    label = SET_LABELS.get(split, split)
    ns = {
        b["sets"][split]["n_envs"]
        for b in results["backends"]
        if b.get("status") == "ok" and split in b.get("sets", {})
    }
    return f"{label} (n={ns.pop()})" if len(ns) == 1 else label


def _note(b: dict) -> str | None:
    return None if b["status"] == "ok" else f"not run: {b['error']}"


def table_accuracy(results: dict) -> Table:
    """Table I layout: MNA and OHA, mean ± std over the environments of each set."""
    sets = results["sets"]
    groups = [(set_label(results, s), ["MNA", "OHA"]) for s in sets]
    rows = []
    for b in results["backends"]:
        cells = [_metric(b, s, k) for s in sets for k in ("mna", "oha")]
        rows.append((b["spec"], cells, _note(b)))
    return Table(
        "Macro-node accuracy (MNA) and one-hop accuracy (OHA), mean ± std over the n environments",
        "Backend",
        groups,
        rows,
    )


def table_recall(results: dict, at: tuple[int, ...] | None = None) -> Table:
    """R@1/5/10, P@5/10 and Recall@1@ρ on the recall set, then step latency (ms) over all sets;
    with ``at`` (e.g. 1, 5, 20, the RGB-D paper's), R@N by hops and Recall@N@ρ by metres at
    those N instead."""
    split = results["recall_set"]
    rho = results["dataset"]["recall_radius_m"]
    label = set_label(results, split)
    if at:
        keys = tuple(f"r@{n}" for n in at) + tuple(f"recall@{n}@rho" for n in at)
    else:
        keys = ("r@1", "r@5", "r@10", "p@5", "p@10", "recall@1@rho")
    if not _has(results, "recall@1@rho", finite=True):  # no positions: no metric recall
        keys = tuple(k for k in keys if not k.startswith("recall@"))
    cols = [metric_label(k, rho) for k in keys]
    groups = [(label, cols), ("Latency per step [ms]", ["median", "p95"])]
    rows = []
    for b in results["backends"]:
        cells: list[Any] = [_metric(b, split, k) for k in keys]
        total = b.get("latency", {}).get("total")
        cells += [total["median"] * 1e3, total["p95"] * 1e3] if total else [None, None]
        rows.append((b["spec"], cells, _note(b)))
    return Table(
        f"Recall on {SET_LABELS.get(split, split)} (hop R@N: a place within one hop in the top "
        f"N; place R@N: the true place; R@N@ρ: a place within ρ metres) and latency",
        "Backend",
        groups,
        rows,
    )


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
                rt.add_row(name, *[_fmt(c, d) for c, d in zip(cells, digits, strict=True)])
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
            vals = [note] + [""] * (len(t.columns) - 1) if note else [_fmt(c) for c in cells]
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
                    _latex_escape(_fmt(c)).replace("±", r"$\pm$").replace("—", "--") for c in cells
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


def _has(results: dict, name: str, finite: bool = False) -> bool:
    """Whether some row has metric ``name`` (with ``finite``: a value that is not NaN)."""
    return any(
        name in s.get("metrics", {}) and (not finite or not math.isnan(s["metrics"][name]["mean"]))
        for b in results["backends"]
        for s in b["sets"].values()
    )


def table_place_recognition(results: dict, at: tuple[int, ...] | None = None) -> Table:
    """Recall@N as place-recognition papers report it (a query is right when one of its top N
    is a true match; N = 1, 5, 10 or ``at``), the area under the precision–recall curve and the
    recall at 100 % precision (VPR-Bench's), next to MNA and OHA; where some queries have no
    true match, also over all queries (those count as failures), since papers use both
    denominators."""
    sets = results["sets"]
    both = _has(results, "vpr@1/all")
    ns = at or (1, 5, 10)
    vpr = [f"vpr@{n}" for n in ns]
    pr = [k for k in ("pr_auc", "pr_r100p") if _has(results, k)]
    groups, keys = [], []
    for s in sets:
        label = set_label(results, s)
        names = ["mna", "oha", *vpr, *pr]
        groups.append((label, [metric_label(k) for k in names]))
        keys += [(s, k) for k in names]
        if both:
            names = ["mna", *vpr]
            groups.append((f"{label}, all queries", [metric_label(k) for k in names]))
            keys += [(s, f"{k}/all") for k in names]
    rows = [(b["spec"], [_metric(b, s, k) for s, k in keys], _note(b)) for b in results["backends"]]
    title = (
        "Place recognition: VPR R@N (a true match in the top N), PR AUC and R@100%P (precision–"
        "recall of the top-1 match by its score), MNA and OHA"
    )
    if both:
        title += "; queries with a true match, then all queries (no match = failure)"
    return Table(title, "Backend", groups, rows)


def parse_switches(text: str) -> list[tuple[str, str, str | None]]:
    """``LABEL=FIELD`` or ``LABEL=FIELD!=VALUE`` items, comma-separated, for ablation tables
    (e.g. ``MLF=mlf,TC=temporal,GC=rerank!=none``): (label, config field, value meaning off)."""
    out = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        label, sep, rest = item.partition("=")
        if not sep or not label or not rest:
            raise InputError(f"--switches {item!r}: expected LABEL=FIELD or LABEL=FIELD!=VALUE")
        field, _, off = rest.partition("!=")
        out.append((label, field, off or None))
    return out


def _switch_cell(spec: str, field: str, off: str | None) -> str:
    from topocli.backend import BackendSpec, backend_class

    parsed = BackendSpec.parse(spec)
    cfg = backend_class(parsed.name).config_for(parsed.variant)
    if not hasattr(cfg, field):
        return "—"  # another backend's row: the component does not exist there
    value = getattr(cfg, field)
    on = (str(value) != off) if off is not None else bool(value)
    return "✓" if on else "✗"


def table_ablation(results: dict, switches: list[tuple[str, str, str | None]]) -> Table:
    """Table II layout: a check mark per component (from each row's variant config), then MNA
    and OHA per set."""
    base = table_accuracy(results)
    rows = [
        (spec, [_switch_cell(spec, f, off) for _, f, off in switches] + cells, note)
        for spec, cells, note in base.rows
    ]
    return Table(
        "Ablation: components enabled (✓), MNA and OHA mean ± std over environments",
        base.stub,
        [("", [label for label, _, _ in switches]), *base.groups],
        rows,
    )


def _ci(res: dict, split: str, name: str) -> str | None:
    m = res.get("sets", {}).get(split, {}).get("metrics", {}).get(name)
    if m is None or "ci95" not in m or any(math.isnan(v) for v in m["ci95"]):
        return None
    lo, hi = m["ci95"]
    return f"{lo:.2f}–{hi:.2f}"


def table_intervals(results: dict) -> Table:
    """95 % bootstrap intervals (environments and frames resampled, seeded) of the means of
    the accuracy table, and of place-recognition R@1 where the data has match sets."""
    sets = results["sets"]
    names = [("mna", "MNA"), ("oha", "OHA")] + (
        [("vpr@1", metric_label("vpr@1"))] if _has(results, "vpr@1") else []
    )
    groups = [(set_label(results, s), [label for _, label in names]) for s in sets]
    rows = [
        (b["spec"], [_ci(b, s, k) for s in sets for k, _ in names], _note(b))
        for b in results["backends"]
    ]
    return Table(
        "95 % bootstrap intervals of the means (environments and frames resampled)",
        "Backend",
        groups,
        rows,
    )


def _row(results: dict, spec: str) -> dict:
    for b in results["backends"]:
        if b["spec"] == spec:
            return b
    specs = [b["spec"] for b in results["backends"]]
    raise InputError(
        f"--paired: no row {spec!r} in the results (rows: {', '.join(specs)})"
        + _did_you_mean(spec, specs)
    )


def _did_you_mean(name: str, choices) -> str:
    best = closest(name, choices)
    return f"; did you mean {best}?" if best else ""


def paired_tests(results: dict, a: str, b: str, seed: int = 0) -> list[dict]:
    """Row ``a`` against row ``b`` on the same frames, per set and hit metric
    (:func:`~topocli.eval.metrics.paired_difference`)."""
    from topocli.eval import metrics as M
    from topocli.eval.runner import HIT_METRICS, unpack_hits

    ra, rb = _row(results, a), _row(results, b)
    out = []
    for split in results["sets"]:
        ha = ra.get("sets", {}).get(split, {}).get("hits")
        hb = rb.get("sets", {}).get(split, {}).get("hits")
        if not ha or not hb:
            continue
        if sorted(ha) != sorted(hb):
            raise InputError(f"--paired {a},{b}: the rows cover different environments of {split}")
        for name in HIT_METRICS:
            envs = [e for e in sorted(ha) if name in ha[e] and name in hb[e]]
            if not envs:
                continue
            xa = [unpack_hits(ha[e][name]) for e in envs]
            xb = [unpack_hits(hb[e][name]) for e in envs]
            if [len(x) for x in xa] != [len(x) for x in xb]:
                raise InputError(f"--paired {a},{b}: the rows cover different frames of {split}")
            out.append({"set": split, "metric": name, **M.paired_difference(xa, xb, seed=seed)})
    if not out:
        raise InputError(
            f"--paired {a},{b}: no per-frame hits in these results (re-run compare to record them)"
        )
    return out


def table_paired(results: dict, a: str, b: str, seed: int = 0) -> Table:
    rows = []
    for t in paired_tests(results, a, b, seed):
        label = f"{SET_LABELS.get(t['set'], t['set'])} {metric_label(t['metric'])}"
        rows.append(
            (
                label,
                [
                    f"{t['diff']:+.3f}",
                    f"{t['ci_low']:+.3f} … {t['ci_high']:+.3f}",
                    f"{t['p_bootstrap']:.3f}",
                    f"{t['a_only']} / {t['b_only']}",
                    f"{t['p_mcnemar']:.3g}",
                    f"{t['frames']} ({t['envs']})",
                ],
                None,
            )
        )
    return Table(
        f"Paired test: {a} − {b} on the same frames",
        "Set, metric",
        [
            (
                "",
                [
                    "difference",
                    "95 % CI",
                    "p (bootstrap)",
                    "only A / only B right",
                    "p (McNemar exact)",
                    "frames (envs)",
                ],
            )
        ],
        rows,
    )


def tables_for(
    results: dict,
    switches=None,
    paired: tuple[str, str] | None = None,
    recall_at: tuple[int, ...] | None = None,
) -> list[Table]:
    if paired:
        return [table_paired(results, *paired, seed=results.get("seed", 0))]
    if switches:
        return [table_ablation(results, switches)]
    tables = [table_accuracy(results), table_recall(results, recall_at)]
    if _has(results, "vpr@1"):
        tables.append(table_place_recognition(results, recall_at))
    if any(
        "ci95" in m
        for b in results["backends"]
        for st in b["sets"].values()
        for m in st.get("metrics", {}).values()
    ):
        tables.append(table_intervals(results))
    return tables


def render(results: dict, fmt: str, switches=None, paired=None, recall_at=None) -> str | list:
    """Render the tables (with ``switches``: the ablation table; with ``paired`` = (A, B): the
    paired test of two rows); ``rich`` returns renderables, the others text."""
    tables = tables_for(results, switches, paired, recall_at)
    if fmt == "rich":
        return render_rich(tables)
    if fmt == "md":
        return render_md(tables)
    if fmt == "csv":
        return render_csv(tables)
    if fmt == "latex":
        return render_latex(tables)
    if fmt == "json":
        return json.dumps(results, indent=2) + "\n"
    raise InputError(f"unknown format {fmt!r} (one of {', '.join(FORMATS)})")


def load_results(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: results file not found")
    from topocli.storage import read_json

    doc = read_json(path, InputError, "results file")
    if not isinstance(doc, dict) or doc.get("schema") != RESULTS_SCHEMA:
        raise InputError(f"{path}: not a topocli results file (expected schema {RESULTS_SCHEMA!r})")
    for key in ("sets", "backends", "recall_set", "dataset"):
        if key not in doc:
            raise InputError(f"{path}: results file lacks {key!r}")
    return doc


def merge_results(docs: list[dict], paths: list[Path]) -> dict:
    """One results document from several ``compare`` runs on the same dataset (same fingerprint,
    radius and sets): their backend rows in order. A backend spec in two files is refused."""
    base = docs[0]
    seen = {b["spec"]: paths[0] for b in base["backends"]}
    merged = {**base, "backends": list(base["backends"]), "merged_from": [str(p) for p in paths]}
    for doc, path in zip(docs[1:], paths[1:], strict=True):
        for key in ("fingerprint", "recall_radius_m"):
            if doc["dataset"].get(key) != base["dataset"].get(key):
                raise InputError(
                    f"{path}: another dataset ({key} differs from {paths[0]}): cannot merge"
                )
        if doc["sets"] != base["sets"]:
            raise InputError(
                f"{path}: sets {', '.join(doc['sets'])} differ from {paths[0]}'s "
                f"({', '.join(base['sets'])}): cannot merge"
            )
        for b in doc["backends"]:
            if b["spec"] in seen:
                raise InputError(f"{path}: backend {b['spec']!r} is also in {seen[b['spec']]}")
            seen[b["spec"]] = path
            merged["backends"].append(b)
    return merged


def select_backends(results: dict, specs: list[str], where: str) -> dict:
    """Only these backend rows, in this order."""
    by_spec = {b["spec"]: b for b in results["backends"]}
    missing = [s for s in specs if s not in by_spec]
    if missing:
        raise InputError(
            f"{where}: no backend {missing[0]!r} (has: {', '.join(by_spec)})"
            + _did_you_mean(missing[0], by_spec)
        )
    return {**results, "backends": [by_spec[s] for s in specs]}


def recall_panels(results: dict, split: str) -> tuple[list, list[tuple[str, str]]]:
    """The rows (spec, set results) a recall picture draws and its panels (curve key, title):
    hop R@N always; R@N@ρ, VPR R@N and the precision–recall curve only where some row has
    them (no empty panel on data without positions or match sets)."""
    rho = results["dataset"]["recall_radius_m"]
    rows = [
        (b["spec"], b["sets"][split])
        for b in results["backends"]
        if b["status"] == "ok"
        and b.get("sets", {}).get(split)
        and b["sets"][split]["hop_recall_curve"]
    ]

    def finite(curve) -> bool:
        return any(v is not None and not math.isnan(v) for v in curve or [])

    label = SET_LABELS.get(split, split)
    panels = [("hop_recall_curve", f"hop R@N (a place within 1 hop) on {label}")]
    if any(finite(s.get("metric_recall_curve")) for _, s in rows):
        panels.append(
            ("metric_recall_curve", f"R@N@{rho:g}m (a place within {rho:g} m) on {label}")
        )
    if any(finite(s.get("vpr_recall_curve")) for _, s in rows):
        panels.append(("vpr_recall_curve", f"VPR R@N (a true match) on {label}"))
    if any(s.get("pr_curve") for _, s in rows):
        panels.append(("pr_curve", f"precision–recall of the top-1 match on {label}"))
    return rows, panels


def plot_recall(results: dict, out: str | Path, split: str | None = None) -> Path:
    """Recall@N curves (N = 1 .. the predictions' depth) on one set, one line per backend,
    like Fig. 6 of the MAV paper: hop R@N, R@N@ρ where frames have positions, VPR R@N where
    they have match sets, and the precision–recall curve of the top-1 match. A panel without
    data is left out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    split = split or results["recall_set"]
    rows, panels = recall_panels(results, split)
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4), dpi=110, squeeze=False)
    axes = axes[0]
    longest = 1
    for drawn, (spec, s) in enumerate(rows):
        n = list(range(1, len(s["hop_recall_curve"]) + 1))
        longest = max(longest, len(n))
        # Ten colours, then the same colours dashed with other markers: no two lines look alike.
        style = {
            "color": f"C{drawn % 10}",
            "linestyle": ("-", "--", ":")[drawn // 10 % 3],
            "marker": ("o", "s", "^")[drawn // 10 % 3],
            "markersize": 3 if len(n) > 20 else 5,
            "label": spec,
        }
        for ax, (key, _) in zip(axes, panels, strict=True):
            if key == "pr_curve":
                c = s.get("pr_curve")
                if c:
                    ax.plot(
                        c["recall"],
                        c["precision"],
                        **{**style, "marker": None, "label": f"{spec} (AUC {c['auc']:.2f})"},
                    )
            elif s.get(key):
                ax.plot(n, s[key], **style)
    for ax, (key, title) in zip(axes, panels, strict=True):
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        if key == "pr_curve":
            ax.set_xlabel("recall (of the right top-1 matches)")
            ax.set_ylabel("precision")
            ax.set_xlim(0, 1.02)
            ax.set_ylim(0, 1.02)
            continue
        ax.set_xlabel("N")
        ax.set_ylabel("recall")
        ax.set_ylim(0, 1.02)
        if longest > 30:
            ax.set_xscale("log")
            ax.set_xticks([t for t in (1, 5, 10, 20, 50, 100) if t <= longest])
            ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
        else:
            ax.set_xticks([1, *range(5, longest + 1, 5)] if longest > 10 else range(1, longest + 1))
    from topocli.graph.plot import save_png

    return save_png(fig, out)
