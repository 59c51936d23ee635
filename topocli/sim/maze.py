"""Random connected layouts: a random spanning tree of a candidate adjacency, plus loops."""

from __future__ import annotations

from collections.abc import Hashable, Sequence

import numpy as np
from scipy.cluster.hierarchy import DisjointSet


def spanning_tree_with_loops(
    nodes: Sequence[Hashable],
    candidates: Sequence[tuple],
    rng: np.random.Generator,
    loop_fraction: float,
) -> list[tuple]:
    """A random spanning tree over ``candidates`` (randomised Kruskal), plus ``loop_fraction``
    of the remaining candidate edges (chosen at random) to create cycles. Sorted edge list."""
    sets = DisjointSet(nodes)
    tree, rest = [], []
    for k in rng.permutation(len(candidates)):
        a, b = candidates[k]
        (tree if sets.merge(a, b) else rest).append(candidates[k])
    return sorted(tree + rest[: int(round(loop_fraction * len(rest)))])
