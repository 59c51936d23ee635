"""Print the benchmark card of a simulated dataset (docs/benchmark.md): per evaluation set the
scenes, flights, frames and micro / macro nodes per scene (mean ± std), beside the MAV paper's
numbers (Felicioni et al., "Vision-based Topological Localization for MAVs" §IV-A), and the scene
styles and texture families used.

    python benchmarks/benchmark_card.py data/default
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

# §IV-A: 400 training scenes / 156,820 images; Tr-T 20 graphs / 8,244 observations, Tr-A 20 /
# 5,958, Test 20 / 6,286, Test-Ph 1 / 356; 70 ± 10 micro nodes (Tr-T, Tr-A, Test), Test-Ph 48.
PAPER = {
    "train": ("400", "156,820", "—"),
    "tr-t": ("20", "8,244", "70 ± 10"),
    "tr-a": ("20", "5,958", "70 ± 10"),
    "test": ("20", "6,286", "70 ± 10"),
    "test-ph": ("1", "356", "48"),
}


def card(root: Path) -> str:
    doc = json.loads((root / "dataset.json").read_text())
    envs = {e["id"]: e for e in doc["environments"]}
    rows = []
    for name in doc["sets"]:
        members = [e for e in envs.values() if any(s["set"] == name for s in e["sequences"])]
        if not members:
            continue
        micro = np.array([e["micro_nodes"] for e in members], float)
        macro = np.array([e["macro_nodes"] for e in members], float)
        seqs = [s for e in members for s in e["sequences"] if s["set"] == name]
        frames = sum(s["frames"] for s in seqs)
        styles = sorted({e.get("style", "?") for e in members})
        p = PAPER.get(name, ("", "", ""))
        rows.append(
            f"| {name} | {'/'.join(styles)} | {len(members)} | {len(seqs)} | {frames:,} | "
            f"{micro.mean():.1f} ± {micro.std():.1f} | {macro.mean():.1f} | "
            f"{p[0]} | {p[1]} | {p[2]} |"
        )
    head = (
        "| set | style | scenes | flights | frames | micro nodes / scene | macro / scene | "
        "paper scenes | paper frames | paper micro / scene |\n|---|---|---:|---:|---:|---|---:|"
        "---:|---:|---|"
    )
    meta = doc.get("meta", {})
    size = meta.get("image_size")
    return (
        f"{head}\n" + "\n".join(rows) + f"\n\nimages {size} × {size}, preset {meta.get('preset')}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    print(card(ap.parse_args().dataset))


if __name__ == "__main__":
    main()
