"""Scene-graph statistics of a dataset's frames, beside the §4.4 figures of Yoshida et al.,
"Classification and Embedding of Semantic Scene Graphs for Active Cross-Domain Self-Localization"
(7.2 nodes per graph with region merging, 19.8 without; 8 bits a node; 57.8 + 12.5 bits per graph;
0.16 ms per localisation with RM, 0.82 ms without): nodes, node and edge bits per graph (one byte a
node code, the upper triangle of the adjacency for the edges), and the milliseconds to build one
graph, with and without region merging.

    python benchmarks/s2g_stats.py data/default --sets test-night,test-season
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from topocli.data.native import load_dataset
from topocli.features.scene_graph import SceneGraphConfig, build_scene_graph, category_lookup


def stats(root: str, sets: list[str], table: str = "indoor") -> str:
    ds = load_dataset(root)
    lut = category_lookup(table)
    images = [r.semantics for s in ds.sequences(sets) for r in s.records if r.semantics]
    if not images:
        raise SystemExit(f"{root}: no semantics images in {', '.join(sets)}")
    from topocli.core.images import read_modality

    classes = [read_modality(p, "semantics") for p in images]
    lines = [
        f"{len(classes)} frames of {', '.join(sets)} ({classes[0].shape[1]} × "
        f"{classes[0].shape[0]} px)",
        "",
        "| | nodes / graph | edges / graph | node bits | edge bits | ms / graph |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for merge in (True, False):
        cfg = SceneGraphConfig(merge=merge)
        t0 = time.perf_counter()
        graphs = [build_scene_graph(c, lut, cfg) for c in classes]
        ms = 1000 * (time.perf_counter() - t0) / len(graphs)
        nodes = np.array([g.n_nodes for g in graphs])
        edges = np.array([len(g.edges) for g in graphs])
        bits = np.array([g.bits() for g in graphs])
        lines.append(
            f"| {'with' if merge else 'without'} RM | {nodes.mean():.1f} ± {nodes.std():.1f} | "
            f"{edges.mean():.1f} | {bits[:, 0].mean():.1f} | {bits[:, 1].mean():.1f} | {ms:.2f} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--sets", default="test-night,test-season")
    ap.add_argument("--categories", default="indoor")
    a = ap.parse_args()
    print(stats(a.dataset, a.sets.split(","), a.categories))


if __name__ == "__main__":
    main()
