"""The Recall@N picture of a results document (``compare --plot``), like Fig. 6 of the MAV paper."""

from __future__ import annotations

import math
from pathlib import Path

from topocli.eval.tables import SET_LABELS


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
