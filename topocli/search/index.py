"""Nearest-neighbour search over a map's micro-node descriptors (large maps: docs/scale.md).

A retrieval backend scores a query descriptor against every micro node of the map. Up to
``index_above`` micro nodes that is one exact matrix-vector product (the papers' protocol, and
what every small map gets); above it, :class:`MapIndex` builds an approximate faiss index on the
map — 4-bit fast-scan product codes of every micro node, all read by each query (``pq``, the
default: at a million descriptors like real NetVLAD ones it keeps exact R@1 where an inverted
file has to visit half its lists for 0.99), an inverted file of such codes (``ivfpq``), or an
HNSW graph — searches it for a shortlist and re-scores the shortlist exactly against the float
descriptors, so the returned similarities are exact and only recall can suffer. Which search a
row used is stated in its ``results.json`` entry (``search``).

Builds and searches run on one faiss thread: deterministic (a multi-threaded HNSW insert order
depends on thread timing; k-means, PCA and the training sample are seeded), and faiss's OpenMP
threads, once started, slowed every later network step on 2 cores (a GRNN window step from 31
to 530 ms).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

KINDS = ("auto", "exact", "pq", "ivfpq", "hnsw")
SEARCH_FIELDS = frozenset(
    {"index", "index_above", "nlist", "nprobe", "pca", "pq", "shortlist", "hnsw_m", "ef_search"}
)


@dataclass
class SearchConfig:
    """Config fields of every retrieval backend (mixed into its Config)."""

    # auto: exact up to index_above micro nodes, pq above; exact | pq | ivfpq | hnsw: always that
    # (pq: every micro node's fast-scan product code read, the shortlist re-scored exactly —
    # on descriptors like real ones it keeps exact R@1 where an inverted file loses neighbours)
    index: str = "auto"
    index_above: int = 100_000
    nlist: int = 0  # IVF lists; 0: 4·√N rounded to a power of two, 64 … 65 536
    # IVF lists visited per query; 0: half of them — what keeps 0.99 of exact R@1 on
    # descriptors calibrated to real NetVLAD ones (docs/scale.md); fewer trade recall for speed
    nprobe: int = 0
    pca: int = 0  # unit descriptors PCA-reduced to this many dimensions first (0: none)
    # faiss code: auto: 4-bit fast-scan codes of 8 dims each for pq (PQ<d/8>x4fs), 4 for
    # ivfpq's lists (PQ<d/4>x4fs), SQ8 where d does not split so
    pq: str = "auto"
    shortlist: int = 256  # approximate candidates re-scored exactly (re-rankers ask for more)
    hnsw_m: int = 32  # HNSW links per node (index=hnsw)
    ef_search: int = 128  # HNSW search depth (index=hnsw)

    def __post_init__(self) -> None:
        check_search_config(self)


def check_search_config(c: Any) -> None:
    if c.index not in KINDS:
        raise ValueError(f"index must be one of {', '.join(KINDS)}")
    if c.index_above < 0 or c.nlist < 0 or c.nprobe < 0 or c.shortlist < 1 or c.pca < 0:
        raise ValueError(
            "index_above >= 0, nlist >= 0, nprobe >= 0, shortlist >= 1 and pca >= 0 required"
        )
    if c.hnsw_m < 4 or c.ef_search < 1:
        raise ValueError("hnsw_m >= 4 and ef_search >= 1 required")


def auto_nlist(n: int) -> int:
    """4·√N lists rounded to the nearest power of two, 64 … 65 536 (faiss's guideline)."""
    return int(min(65_536, max(64, 2 ** round(math.log2(4 * math.sqrt(max(n, 1)))))))


class MapIndex:
    """Search over the rows of ``db`` (N × D float32) by inner product.

    :meth:`search` returns the ``k`` best micro ids (descending similarity; ties to the lower
    id) and their exact similarities; :meth:`scores` a dense score per micro node (exact search:
    every node; approximate: the shortlist, ``-inf`` elsewhere).
    """

    def __init__(self, db: np.ndarray, config: Any, seed: int = 0):
        check_search_config(config)
        self.db = np.ascontiguousarray(db, dtype=np.float32)
        self.config = config
        self.seed = seed
        n = len(self.db)
        kind = config.index
        if kind == "auto":
            kind = "pq" if n > config.index_above else "exact"
        # an index needs enough points to train its lists (or codes); tiny maps are searched
        # exactly
        if (kind == "ivfpq" and n < 39 * self._nlist(n)) or (kind == "pq" and n < 39 * 16):
            kind = "exact"
        self.kind = kind
        self.build_s = 0.0
        self._index = None
        self.n = n
        if kind != "exact":
            t0 = time.perf_counter()
            # on one thread: faiss's OpenMP threads, once started, kept slowing the networks'
            # threads of every later step (a GRNN window step 31 → 530 ms on 2 cores)
            build = {"pq": self._build_pq, "ivfpq": self._build_ivf, "hnsw": self._build_hnsw}
            with _faiss_threads():
                self._index = build[kind]()
            self.build_s = time.perf_counter() - t0
            self.db = None  # the index holds the float descriptors it re-scores with

    @property
    def approximate(self) -> bool:
        return self.kind != "exact"

    def __len__(self) -> int:
        return self.n

    def _nlist(self, n: int) -> int:
        return self.config.nlist or auto_nlist(n)

    def _build_ivf(self):
        """PCA to ``pca`` dimensions (unit descriptors only), ``nlist`` inverted lists of
        fast-scan product codes, and an exact re-scoring of the shortlist against the float
        descriptors (faiss's RFlat), trained on 40 points a list."""
        import faiss

        n, d = self.db.shape
        nlist = self._nlist(n)
        metric = self._metric()
        pca = self.config.pca if self.unit and 0 < self.config.pca < d else 0
        self.codes = codes = self._codes(pca or d)
        spec = (f"PCA{pca}," if pca else "") + f"IVF{nlist},{codes},RFlat"
        index = self._fit(faiss.index_factory(d, spec, metric), 40 * nlist)
        self._ivf = faiss.extract_index_ivf(index)
        self._ivf.nprobe = self.nprobe = min(self.config.nprobe or max(1, nlist // 2), nlist)
        self.nlist, self.pca = nlist, pca
        return index

    def _codes(self, d: int, dims: int = 4) -> str:
        """The code: ``pq``, or for ``auto`` 4-bit fast-scan codes of ``dims`` dimensions each
        where ``d`` allows (an even number of them), 8-bit scalar codes otherwise."""
        if self.config.pq != "auto":
            return self.config.pq
        return f"PQ{d // dims}x4fs" if d % (2 * dims) == 0 else "SQ8"

    def _metric(self):
        """Unit vectors: L2, which ranks as the inner product does and survives a PCA's
        centring (the similarity is then 1 - ‖q - x‖² / 2 exactly); others: inner product."""
        import faiss

        self.unit = bool(np.abs(np.linalg.norm(self.db, axis=1) - 1.0).max() < 1e-3)
        return faiss.METRIC_L2 if self.unit else faiss.METRIC_INNER_PRODUCT

    def _build_pq(self):
        """Fast-scan product codes of every micro node (8 dimensions a 4-bit code), all read by
        each query, and the ``shortlist`` best re-scored exactly against the float descriptors
        (faiss's RFlat); the codes trained on up to 65,536 micro nodes."""
        import faiss

        d = self.db.shape[1]
        metric = self._metric()
        self.codes = self._codes(d, dims=8)
        return self._fit(faiss.index_factory(d, f"{self.codes},RFlat", metric), 65_536)

    def _fit(self, index, sample: int):
        """``index`` trained on ``sample`` micro nodes drawn with the seed, then every micro
        node added."""
        n = len(self.db)
        rng = np.random.default_rng(self.seed)
        index.train(self.db[np.sort(rng.choice(n, size=min(n, sample), replace=False))])
        index.add(self.db)
        return index

    def _build_hnsw(self):
        import faiss

        index = faiss.IndexHNSWFlat(
            self.db.shape[1], self.config.hnsw_m, faiss.METRIC_INNER_PRODUCT
        )
        index.add(self.db)
        index.hnsw.efSearch = max(self.config.ef_search, self.config.shortlist)
        return index

    def info(self) -> dict[str, Any]:
        """What ``results.json`` states about the search of one map."""
        out: dict[str, Any] = {"index": self.kind, "micro_nodes": self.n}
        if self.kind == "ivfpq":
            out.update(
                nlist=self.nlist,
                nprobe=self.nprobe,
                pca=self.pca,
                codes=self.codes,
                shortlist=self.config.shortlist,
            )
        elif self.kind == "pq":
            out.update(codes=self.codes, shortlist=self.config.shortlist)
        elif self.kind == "hnsw":
            out.update(m=self.config.hnsw_m, ef_search=self._index.hnsw.efSearch)
        if self.approximate:
            out["build_s"] = round(self.build_s, 3)
        return out

    # -- queries ----------------------------------------------------------------------------
    def candidates(self, q: np.ndarray, at_least: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """The shortlist (every node for exact search; approximate: ``shortlist`` nodes, or
        ``at_least`` for a re-ranker that needs more) and its exact similarities."""
        q = np.asarray(q, dtype=np.float32).reshape(1, -1)
        if not self.approximate:
            return np.arange(len(self.db)), _dot(self.db, q[0])
        ids, sims = self._search_index(q, at_least)
        keep = ids[0] >= 0
        return ids[0][keep], sims[0][keep]

    def _search_index(
        self, q: np.ndarray, at_least: int = 0, threads: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """Q × k shortlist ids (−1 where fewer were found) and their exact similarities."""
        k = min(max(self.config.shortlist, at_least), self.n)
        # on one thread by default: faiss's OpenMP threads would otherwise spin after each
        # search and starve the networks' threads (a GRNN window step went from 16 to 500 ms)
        with _faiss_threads(threads):
            dist, ids = self._index.search(np.ascontiguousarray(q), k)
        if self.kind in ("pq", "ivfpq") and self.unit:
            dist = 1.0 - 0.5 * dist  # squared L2 between unit vectors → cosine
        return ids, dist.astype(np.float32, copy=False)

    def search_batch(
        self, q: np.ndarray, k: int, threads: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`search` of every row of ``q`` (Q × D) in one call: Q × k ids (−1 past the
        end of a short list) and similarities, each row in :meth:`search`'s order. ``threads``:
        faiss's threads for an approximate search (the queries split among them; the same
        answers on any number)."""
        from topocli.api import top_order

        q = np.asarray(q, dtype=np.float32).reshape(len(q), -1)
        if self.approximate:
            ids, sims = self._search_index(q, threads=threads)
        else:
            sims = _dot_many(self.db, q)
            ids = np.broadcast_to(np.arange(self.n), sims.shape)
        k = min(k, ids.shape[1])
        out_ids = np.full((len(q), k), -1, dtype=np.int64)
        out_sims = np.full((len(q), k), -np.inf, dtype=np.float32)
        for j in range(len(q)):
            keep = ids[j] >= 0
            row_ids, row_sims = ids[j][keep], sims[j][keep]
            order = top_order(row_ids, row_sims, k)
            out_ids[j, : len(order)] = row_ids[order]
            out_sims[j, : len(order)] = row_sims[order]
        return out_ids, out_sims

    def search(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        from topocli.api import top_order

        ids, sims = self.candidates(q)
        order = top_order(ids, sims, k)
        return ids[order], sims[order]

    def scores(self, q: np.ndarray) -> np.ndarray:
        ids, sims = self.candidates(q)
        if not self.approximate:
            return sims.astype(np.float32, copy=False)
        out = np.full(self.n, -np.inf, dtype=np.float32)
        out[ids] = sims
        return out


def _dot_many(db: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Q × N: ``q @ db.T`` in torch (see :func:`_dot`)."""
    import torch

    with torch.inference_mode():
        return (torch.from_numpy(np.ascontiguousarray(q)) @ torch.from_numpy(db).T).numpy()


def _dot(db: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``db @ q`` in torch, on the networks' threads (numpy's BLAS threads keep spinning after a
    call and slow the next network step: topocli.features.pca)."""
    import torch

    with torch.inference_mode():
        return (torch.from_numpy(db) @ torch.from_numpy(q)).numpy()


class _faiss_threads:
    """faiss on ``threads`` OpenMP threads (one by default) inside the block (see the module
    docstring: deterministic builds, and no spinning OpenMP threads beside the networks')."""

    def __init__(self, threads: int = 1):
        self.threads = threads

    def __enter__(self):
        import faiss

        self._n = faiss.omp_get_max_threads()
        faiss.omp_set_num_threads(self.threads)

    def __exit__(self, *exc: object) -> None:
        import faiss

        faiss.omp_set_num_threads(self._n)


class SearchesMap:
    """Mixin of a retrieval backend whose Config is a :class:`SearchConfig`: ``index_map`` in
    ``prepare``, ``predict`` in ``step``; ``search_info`` is what results.json states."""

    search: MapIndex | None = None

    def index_map(self, db: np.ndarray) -> None:
        self.search = MapIndex(db, self.config, self.seed)

    def predict(self, q: np.ndarray, timer):
        from topocli.api import Prediction

        with timer("localize"):
            ids, sims = self.search.candidates(q)
        return Prediction.from_candidates(ids, sims, len(self.search), timer.timings)

    def search_info(self) -> dict[str, Any] | None:
        return self.search.info() if self.search is not None else None
