"""Fusing a retrieval order with a re-ranker's order.

Patch-NetVLAD replaces NetVLAD's order of the top candidates by their geometric-consistency order.
When retrieval is already strong that throws its order away; reciprocal rank fusion (Cormack,
Clarke & Büttcher, SIGIR 2009) keeps both: score(c) = Σ_o 1 / (k + rank_o(c)), ranks from 1.
"""

from __future__ import annotations

import numpy as np

FUSIONS = ("replace", "rrf")


def reciprocal_rank_fusion(orders: list[np.ndarray], k: float = 60.0) -> np.ndarray:
    """Fused order of the ids in ``orders`` (each a permutation of the same ids, best first);
    ties go to the first order's ranking."""
    first = np.asarray(orders[0])
    score = {int(c): 0.0 for c in first}
    for order in orders:
        for r, c in enumerate(np.asarray(order), start=1):
            score[int(c)] += 1.0 / (k + r)
    fused = np.array([score[int(c)] for c in first])
    return first[np.argsort(-fused, kind="stable")]


def fuse_orders(retrieval: np.ndarray, reranked: np.ndarray, fusion: str, k: float = 60.0):
    """The final order of the re-ranked candidates: ``replace`` (the paper's rule) or ``rrf``."""
    if fusion == "replace":
        return np.asarray(reranked)
    if fusion == "rrf":
        return reciprocal_rank_fusion([retrieval, reranked], k)
    raise ValueError(f"fusion must be one of {FUSIONS}")


def reordered_scores(scores: np.ndarray, cand: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Retrieval ``scores`` of every candidate with the re-ranked candidates ``cand`` put in
    ``order`` (best first): their similarities are permuted into that order, so the scores stay
    similarities (what ``+seq`` and any score fusion read), and every other id keeps its
    retrieval order below them."""
    return reordered_candidates(np.arange(len(scores)), scores, cand, order)[1]


def reordered_candidates(
    ids: np.ndarray, sims: np.ndarray, cand: np.ndarray, order: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`reordered_scores` over the searched ids only (every micro node, or an approximate
    index's shortlist): (the ids sorted, their scores with ``cand`` put in ``order``)."""
    ids = np.asarray(ids, dtype=np.int64)
    by_id = np.argsort(ids, kind="stable")
    ids = ids[by_id]
    out = np.asarray(sims, dtype=np.float32)[by_id].copy()
    if len(cand) == 0:
        return ids, out
    at = np.searchsorted(ids, np.asarray(cand))
    top = np.sort(out[at])[::-1]
    rest = np.ones(len(out), bool)
    rest[at] = False
    out[rest] = np.minimum(out[rest], np.nextafter(top[-1], np.float32(-np.inf)))
    out[np.searchsorted(ids, np.asarray(order))] = top
    return ids, out
