"""The geometric-consistency module: precomputes candidate patch descriptors in ``prepare`` and
re-scores a query's candidates (GC = RANSAC, s-GC = rapid spatial scoring)."""

from __future__ import annotations

import contextlib
import hashlib
import os
import weakref
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from topocli.core.digest import update_digest
from topocli.methods.layers.netvlad import NetVLAD
from topocli.methods.layers.patches import patch_descriptors, patch_descriptors_batch, patch_grid
from topocli.methods.rerank.scoring import (
    fuse_scales,
    mutual_nearest_neighbours,
    ransac_score,
    rapid_spatial_score,
)


@dataclass
class RerankConfig:
    patch_sizes: tuple[int, ...] = (2, 5, 8)  # Patch-NetVLAD performance configuration
    patch_weights: tuple[float, ...] = (0.45, 0.15, 0.4)
    stride: int = 1
    scorer: str = "ransac"  # "ransac" (GC) or "rapid" (s-GC)
    ransac_threshold_cells: float = 1.5  # reprojection threshold: 1.5 × stride, in feature cells


# digests of large read-only arrays by identity, computed once for all maps: a published WPCA
# (512 MB at 4096-d), frozen when read (topocli.features.published); a weak reference drops the
# entry when its array goes, so a new array that reuses the id is digested afresh
_FROZEN: dict[int, tuple[weakref.ref, bytes]] = {}


def _digest(a: np.ndarray) -> bytes:
    h = hashlib.blake2b(digest_size=20)
    update_digest(h, a)
    return h.digest()


def _array_digest(a: np.ndarray) -> bytes:
    if a.flags.writeable or a.nbytes < 1 << 20:
        return _digest(a)
    hit = _FROZEN.get(id(a))
    if hit is None or hit[0]() is not a:
        key = id(a)
        _FROZEN[key] = hit = (weakref.ref(a, lambda _: _FROZEN.pop(key, None)), _digest(a))
    return hit[1]


class PatchStore:
    """Patch descriptors of prepared maps, kept in memory across backends of one process.

    Every variant that shares a NetVLAD layer (``patchnetvlad``, ``:5``, ``:s``; ``grnn`` and
    ``grnn:sgc``) needs the same patch descriptors of the same map images; a ``compare`` of
    them computed those once per variant (4 of a ``patchnetvlad:5`` run's 16 minutes on the
    default benchmark). Entries are keyed by a digest of the layer's weights, the WPCA, the
    patch configuration and the map values themselves, so a changed model or map never hits a
    stale entry; least recently used entries go when the store exceeds its budget
    (``TOPOCLI_PATCH_CACHE_MB``, default 3072; 0 turns the store off).
    """

    def __init__(self, budget_bytes: int):
        self.budget = budget_bytes
        self.entries: OrderedDict[str, tuple[list[list[np.ndarray]], int]] = OrderedDict()
        self.bytes = 0
        self.hits = self.misses = 0

    @staticmethod
    def key(layer: NetVLAD, pca, cfg: RerankConfig, maps: np.ndarray) -> str:
        h = hashlib.blake2b(digest_size=20)
        for name, t in sorted(layer.state_dict().items()):
            h.update(name.encode())
            update_digest(h, t.detach().cpu().numpy())
        for a in pca:
            h.update(b"-" if a is None else _array_digest(a))
        h.update(repr((cfg.patch_sizes, cfg.stride, maps.shape, str(maps.dtype))).encode())
        update_digest(h, maps)
        return h.hexdigest()

    @property
    def enabled(self) -> bool:
        return self.budget > 0

    @contextlib.contextmanager
    def disabled(self):
        """No hits and no new entries inside (``topocli bench`` times the cold ``prepare``)."""
        budget, self.budget = self.budget, 0
        try:
            yield self
        finally:
            self.budget = budget

    def get(self, key: str) -> list[list[np.ndarray]] | None:
        hit = self.entries.get(key) if self.enabled else None
        if hit is None:
            self.misses += 1
            return None
        self.hits += 1
        self.entries.move_to_end(key)
        return hit[0]

    def put(self, key: str, db: list[list[np.ndarray]]) -> None:
        size = sum(a.nbytes for per_map in db for a in per_map)
        if size > self.budget:
            return
        if key in self.entries:
            self.bytes -= self.entries.pop(key)[1]
        self.entries[key] = (db, size)
        self.bytes += size
        while self.bytes > self.budget:
            _, (_, old) = self.entries.popitem(last=False)
            self.bytes -= old


def patch_cache_budget() -> int:
    """``TOPOCLI_PATCH_CACHE_MB`` in bytes (default 3072 MB; 0 turns the store off)."""
    from topocli.core.errors import InputError

    raw = os.environ.get("TOPOCLI_PATCH_CACHE_MB", "3072")
    try:
        mb = float(raw)
    except ValueError:
        mb = -1.0
    if not mb >= 0:  # also NaN
        raise InputError(
            f"TOPOCLI_PATCH_CACHE_MB={raw!r}: expected a size in MB >= 0",
            hint="e.g. TOPOCLI_PATCH_CACHE_MB=1024, or 0 to turn the patch store off",
        )
    return int(mb * 2**20)


class _LazyPatchStore(PatchStore):
    """The process-wide store; its budget is read from the environment on first use, so a bad
    value is a clear error of the command that uses it, not a traceback at import."""

    def __init__(self) -> None:
        super().__init__(None)  # None: not read yet

    @property
    def budget(self) -> int:
        if self._budget is None:
            self._budget = patch_cache_budget()
        return self._budget

    @budget.setter
    def budget(self, value: int | None) -> None:
        self._budget = value


PATCH_STORE = _LazyPatchStore()

_POOL: tuple[int, ThreadPoolExecutor] | None = None


def _ransac_pool() -> ThreadPoolExecutor | None:
    """Threads for the RANSAC fits, as many as torch's threads (None: one, fit in place); made
    again when that number changes (a worker process set to one thread)."""
    global _POOL
    n = torch.get_num_threads()
    if n < 2:
        return None
    if _POOL is None or _POOL[0] != n:
        if _POOL is not None:
            _POOL[1].shutdown(wait=False)
        _POOL = (n, ThreadPoolExecutor(n, thread_name_prefix="topocli-ransac"))
    return _POOL[1]


class GeometricVerifier:
    def __init__(
        self,
        layer: NetVLAD,
        map_shape: tuple[int, int, int],
        cell_px: float,
        cfg: RerankConfig,
        pca_mean: np.ndarray | None = None,
        pca_proj: np.ndarray | None = None,
        pca_bias: np.ndarray | None = None,
    ):
        if len(cfg.patch_sizes) != len(cfg.patch_weights):
            raise ValueError("one weight per patch size")
        if cfg.scorer not in ("ransac", "rapid"):
            raise ValueError("scorer must be 'ransac' or 'rapid'")
        self.layer, self.cfg, self.pca = layer, cfg, (pca_mean, pca_proj, pca_bias)
        _, h, w = map_shape
        self.grids = [patch_grid(h, w, min(p, h, w), cfg.stride, cell_px) for p in cfg.patch_sizes]
        self.cell_px = cell_px
        self.db: list[list[np.ndarray]] = []

    def describe(self, fmap: np.ndarray) -> list[np.ndarray]:
        return patch_descriptors(
            self.layer, self._on_device(fmap), self.cfg.patch_sizes, self.cfg.stride, *self.pca
        )

    def _on_device(self, maps: np.ndarray) -> torch.Tensor:
        """Stage maps as a tensor where the NetVLAD layer's weights are."""
        return torch.as_tensor(maps, device="cpu").to(self.layer.centroids.device)

    def prepare(self, maps: np.ndarray, store: PatchStore | None = PATCH_STORE) -> None:
        """Patch descriptors of every candidate (micro-node) map, computed once per graph and
        model (:class:`PatchStore`)."""
        maps = np.ascontiguousarray(maps, dtype=np.float32)
        # No digest of the maps when the store is off (``topocli bench`` times the cold cost).
        use = store is not None and store.enabled
        key = PatchStore.key(self.layer, self.pca, self.cfg, maps) if use else None
        cached = store.get(key) if use else None
        if cached is not None:
            self.db = cached
            return
        self.db = []
        for s in range(0, len(maps), 32):
            self.db.extend(
                patch_descriptors_batch(
                    self.layer,
                    self._on_device(maps[s : s + 32]),
                    self.cfg.patch_sizes,
                    self.cfg.stride,
                    *self.pca,
                )
            )
        if use:
            store.put(key, self.db)

    def score(self, query: list[np.ndarray], candidates: np.ndarray) -> np.ndarray:
        """Fused geometric-consistency scores (higher better) of ``candidates`` for a query:
        each patch size standardised over the candidates, then weighted (Patch-NetVLAD)."""
        return fuse_scales(self.per_scale(query, candidates), self.cfg.patch_weights)

    def consistency(self, query: list[np.ndarray], candidates: np.ndarray) -> np.ndarray:
        """Non-negative consistency s^g in [0, 1] per candidate: the weighted per-scale scores
        without standardisation (RANSAC: inlier fraction; rapid: score over its maximum), for
        multiplying with a probability as GRNN does (§III-B5)."""
        return self.per_scale(query, candidates) @ np.asarray(self.cfg.patch_weights)

    def per_scale(self, query: list[np.ndarray], candidates: np.ndarray) -> np.ndarray:
        """C × S scores in [0, 1], one column per patch size.

        The RANSAC fits (OpenCV's, single-threaded, each with its own fixed random state) run
        on a pool of this process's torch threads while the next matches are found: the same
        scores, in about half the time on two cores."""
        per = np.zeros((len(candidates), len(self.cfg.patch_sizes)))
        pool = _ransac_pool() if self.cfg.scorer == "ransac" else None
        fits = []
        for s, (idx, centres) in enumerate(self.grids):
            qd = query[s]
            gmax = (int(idx[:, 0].max()), int(idx[:, 1].max()))
            for ci, cand in enumerate(candidates):
                i, j = mutual_nearest_neighbours(qd, self.db[cand][s])
                if self.cfg.scorer == "ransac":
                    thr = self.cfg.ransac_threshold_cells * self.cfg.stride * self.cell_px
                    args = (centres[i], centres[j], len(qd), thr)
                    if pool is None:
                        per[ci, s] = ransac_score(*args)
                    else:
                        fits.append((ci, s, pool.submit(ransac_score, *args)))
                else:
                    top = max(gmax[0] ** 2 + gmax[1] ** 2, 1)
                    per[ci, s] = rapid_spatial_score(idx[i], idx[j], len(qd), gmax) / top
        for ci, s, fit in fits:
            per[ci, s] = fit.result()
        return per
