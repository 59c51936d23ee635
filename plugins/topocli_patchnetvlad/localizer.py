"""The Localizer of ``patchnetvlad`` (and the modules it needs), loaded on first use: the package
(topocli_patchnetvlad/__init__.py) holds the description and the card that ``topocli backends`` reads."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from topocli.api import Prediction, StageTimer, top_order
from topocli.methods.rerank.fusion import FUSIONS, fuse_orders, reordered_candidates
from topocli.methods.rerank.verifier import GeometricVerifier, RerankConfig
from topocli.methods.retrieval import NetVLADBase, NetVLADConfig
from topocli.search.index import SEARCH_FIELDS
from topocli_patchnetvlad import CARD

log = logging.getLogger(__name__)


@dataclass
class PatchNetVLADConfig(NetVLADConfig):
    pca_dim: int = 512  # WPCA of the global descriptor, reused for patches (the speed config's 512)
    rerank_top: int = 0  # candidates to re-rank (0: every micro node)
    patch_sizes: tuple[int, ...] = (2, 5, 8)  # in feature-map cells
    patch_weights: tuple[float, ...] = (0.45, 0.15, 0.4)
    patch_stride: int = 1
    scorer: str = "ransac"  # "ransac" (GC) or "rapid" (s-GC)
    # the re-ranked candidates' final order: "replace" (the paper: geometric consistency alone)
    # or "rrf" (reciprocal rank fusion of the NetVLAD and geometric-consistency orders)
    fusion: str = "replace"
    rrf_k: float = 60.0
    # re-rank only maps whose shorter side has at least this many feature cells (0: every map);
    # on smaller ones the retrieval's order stands and the results row says so. Measured: on
    # 16 × 20 maps (160 × 120 photographs) every re-ranker fell below the retrieval it re-ranks
    # and on 16 × 16 renders re-ranking was about even (night +0.044, Test-Ph −0.045); on 30 × 40
    # maps (320 × 240 and larger) none fell below (docs/results.md)
    min_map_side: int = 24

    def __post_init__(self) -> None:
        super().__post_init__()
        self.patch_sizes = tuple(self.patch_sizes)
        self.patch_weights = tuple(self.patch_weights)
        if self.min_map_side < 0:
            raise ValueError("min_map_side must be >= 0 (0: re-rank every map)")
        if self.fusion not in FUSIONS:
            raise ValueError(f"fusion must be one of {FUSIONS}")
        if len(self.patch_sizes) != len(self.patch_weights):
            raise ValueError("one patch weight per patch size")


class PatchNetVLADLocalizer(NetVLADBase):
    card = CARD
    Config = PatchNetVLADConfig
    inference_fields = SEARCH_FIELDS | {
        "rerank_top",
        "scorer",
        "fusion",
        "rrf_k",
        "patch_sizes",
        "patch_weights",
        "patch_stride",
        "min_map_side",
    }
    verifier: GeometricVerifier | None = None
    rerank_off: str | None = None  # why the last prepared map is not re-ranked

    def prepare(self, graph) -> None:
        super().prepare(graph)
        c = self.config
        _, h, w = self.map_shape
        self.verifier = None
        if min(h, w) < c.min_map_side:
            self.rerank_off = f"{h} × {w} cells, below min_map_side {c.min_map_side}"
            log.info("%s: re-ranking off: %s (retrieval order kept)", self.name, self.rerank_off)
            return
        self.rerank_off = None
        cell_px = self.cell_px
        rc = RerankConfig(c.patch_sizes, c.patch_weights, c.patch_stride, c.scorer)
        self.verifier = GeometricVerifier(
            self.layer, self.map_shape, cell_px, rc, self.pca_mean, self.pca_proj, self.pca_bias
        )
        self.verifier.prepare(self.db_maps.reshape(-1, *self.map_shape))

    def search_info(self):
        info = super().search_info()
        if info is None:
            return None
        return {**info, "rerank": "off: " + self.rerank_off if self.rerank_off else "on"}

    def step(self, frame) -> Prediction:
        if self.verifier is None:  # a map below min_map_side: the retrieval alone
            return super().step(frame)
        timer = StageTimer()
        qmap, ids, sims = self.retrieve(frame, timer, self.config.rerank_top)
        with timer("rerank"):
            n = len(ids) if self.config.rerank_top <= 0 else min(self.config.rerank_top, len(ids))
            cand = ids[top_order(ids, sims, n)]
            gc = self.verifier.score(self.verifier.describe(qmap.reshape(self.map_shape)), cand)
            order = fuse_orders(
                cand, cand[np.argsort(-gc, kind="stable")], self.config.fusion, self.config.rrf_k
            )
            ids, sims = reordered_candidates(ids, sims, cand, order)
        return Prediction.from_candidates(ids, sims, len(self.search), timer.timings)
