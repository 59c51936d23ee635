"""The comparison tables of a results document, laid out like Table I of Felicioni et al.,
"Vision-based Topological Localization for MAVs" (rows = backends, column groups = sets, MNA and
OHA as mean ± std), with R@1/5/10, Recall@1@ρ and latency, place recognition, confidence
intervals, an ablation and a paired test. Rendering them is :mod:`topocli.eval.render`'s."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from topocli.core.errors import InputError
from topocli.eval.statistics import paired_tests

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


def format_cell(cell: Any, digits: int = 2) -> str:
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
    from topocli.backends import BackendSpec, backend_class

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


def run_notes(results: dict) -> list[str]:
    """One line per row that ran differently from its name on some maps: a re-ranker that kept
    its retrieval's order (``search`` entries whose ``rerank`` is ``off: …``, e.g. maps below
    Patch-NetVLAD's ``min_map_side``)."""
    notes = []
    for b in results.get("backends", []):
        search = b.get("search") or {}
        off = {
            env: str(s["rerank"])
            for env, s in search.items()
            if str(s.get("rerank", "")).startswith("off")
        }
        if off:
            reasons = ", ".join(dict.fromkeys(r.removeprefix("off: ") for r in off.values()))
            notes.append(
                f"{b['spec']}: not re-ranked on {len(off)} of {len(search)} maps ({reasons}): "
                "its rows are its retrieval's"
            )
    return notes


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
