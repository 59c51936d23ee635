"""The Localizer of ``grnn`` (and the modules it needs), loaded on first use: the package
(topocli_grnn/__init__.py) holds the description and the card that ``topocli backends`` reads."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from topocli.api import Prediction, StageTimer, top_order
from topocli.features.extract import FeatureSpec
from topocli.features.input_size import ImageSize, InputSize
from topocli.methods.graph_localizer import SUBGRAPH_FIELDS, GraphLocalizer, GraphTrainingConfig
from topocli.methods.layers.grnn import GRNN
from topocli.methods.rerank.consistency import GeometricConsistency
from topocli.methods.rerank.verifier import RerankConfig
from topocli.methods.retrieval import NetVLADConfig
from topocli_grnn import CARD


@dataclass
class GRNNConfig(GraphTrainingConfig):
    # features (§III-B1); backbone, PCA and training fields: GraphTrainingConfig
    mlf: bool = True  # multi-level features; False: the last block only (Table II ablation)
    # network (§III-B2 – B4, sizes of §III-C2)
    hidden: int = 512
    phi_v_out: int = 256  # §III-B2 says 256, §III-C2 128; 256 makes Φ^{v,u}'s 1280 inputs add up
    dropout: float = 0.2
    temporal: bool = True  # TC: the temporal-correlation module
    # which views the temporal GCN moves state between: "heading" (a view and the same-heading
    # views of adjacent places: Â Z W with W shared over the view axis, the paper's equation
    # read literally) or "place" (every view of itself and of each adjacent place, averaged)
    tc_views: str = "heading"
    # experiment, not in the paper: the first Node Model also gets X ⊙ u (grnn:xu)
    product_input: bool = False
    # re-ranking (§III-B5)
    rerank: str = "gc"  # "gc" (RANSAC), "sgc" (rapid spatial scoring) or "none"
    rerank_top: int = 5
    gc_backbone: str = "efficientnet-lite0"
    gc_stage: str = "block10"  # stride 16, as the NetVLAD / Patch-NetVLAD backends
    gc_image_size: ImageSize = "long:640"
    gc_pca_dim: int = 512
    # samples of the GC module's WPCA fit (NetVLAD's pca_samples): on the training set when the
    # module is trained, on each map when it is training-free (make demo keeps this fit brief)
    gc_pca_samples: int = 20_000
    gc_train: bool = True  # train the GC module's NetVLAD (as Patch-NetVLAD does) or k-means only
    gc_epochs: int = 8
    # an authors' NetVLAD model for the GC module (Patch-NetVLAD's checkpoints, pytorch-NetVlad's,
    # hloc's .mat: topocli.features.published), used as published: no GC training, and the
    # GRNN checkpoint stores no GC weights (they stay in this file)
    gc_weights: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        InputSize.parse(self.gc_image_size)  # ValueError names the bad value
        if self.rerank not in ("gc", "sgc", "none"):
            raise ValueError("rerank must be 'gc', 'sgc' or 'none'")
        if self.tc_views not in ("heading", "place"):
            raise ValueError("tc_views must be 'heading' or 'place'")


class GRNNLocalizer(GraphLocalizer):
    card = CARD
    Config = GRNNConfig
    # gc_pca_samples: the per-map WPCA fit of a training-free GC module (a trained one's WPCA
    # is in its checkpoint; training_key keeps it apart for those)
    inference_fields = SUBGRAPH_FIELDS | {
        "rerank",
        "rerank_top",
        "precision",
        "gc_weights",
        "gc_pca_samples",
    }

    @property
    def graph_ops(self) -> tuple[str, ...]:
        return ("mean", "gcn" if self.config.tc_views == "heading" else "gcn_place")

    def __init__(self, config=None, *, device="cpu", seed=0):
        super().__init__(config, device=device, seed=seed)
        c = self.config
        self.gc = GeometricConsistency(
            NetVLADConfig(
                stage=c.gc_stage,
                image_size=c.gc_image_size,
                pca_dim=c.gc_pca_dim,
                pca_samples=c.gc_pca_samples,
                train=c.gc_train,
                epochs=c.gc_epochs,
                backbone=c.gc_backbone,
                weights=c.gc_weights,
            ),
            self._rerank_config(),
            seed=seed,
        )

    def _rerank_config(self) -> RerankConfig:
        return RerankConfig(scorer="ransac" if self.config.rerank == "gc" else "rapid")

    def feature_spec(self) -> FeatureSpec:
        c = self.config
        return FeatureSpec(
            backbone=c.backbone,
            weights=c.weights,
            layers=("mlf",) if c.mlf else ("last",),
            image_size=c.feature_input(),
        )

    def build_model(self) -> GRNN:
        c = self.config
        return GRNN(c.feature_dim, c.hidden, c.phi_v_out, c.dropout, c.temporal, c.product_input)

    def reconfigured(self) -> None:
        """A loaded checkpoint's ``--param grnn.gc_pca_samples`` reaches the GC module's per-map
        WPCA fit (its descriptor was built with the checkpoint's value)."""
        super().reconfigured()
        d = self.gc.descriptor
        d.config = dataclasses.replace(d.config, pca_samples=self.config.gc_pca_samples)

    def training_key(self) -> tuple:
        """As the base's, but a trained GC module's WPCA depends on ``gc_pca_samples``."""
        key = super().training_key()
        return (*key, self.config.gc_pca_samples) if self.config.gc_train else key

    def fit_extra(self, data, sets, progress) -> dict:
        c = self.config
        if (c.rerank == "none" and not c.gc_train) or not self.gc.needs_training:
            return {"gc_seconds": 0.0}
        if progress and self.gc.needs_training:
            progress("grnn: training the geometric-consistency module's NetVLAD")
        return {"gc_seconds": self.gc.fit(data, sets, progress, work_dir=self.work_dir)}

    # -- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        state = super().state_dict()
        if self.gc.descriptor.published is None:  # published GC weights stay in their file
            state.update({f"gc.{k}": v for k, v in self.gc.state_dict().items()})
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        super().load_state_dict(state)
        gc = {k.removeprefix("gc."): v for k, v in state.items() if k.startswith("gc.")}
        if gc and self.gc.descriptor.published is None:  # gc_weights given: the file's instead
            self.gc.load_state_dict(gc)

    # -- inference --------------------------------------------------------------------------
    def prepare(self, graph) -> None:
        super().prepare(graph)
        if self.config.rerank != "none":
            # the scorer follows the config now, not as constructed: a variant or --param
            # applied to a loaded checkpoint (grnn:sgc from a grnn checkpoint) changes it
            self.gc.rerank = self._rerank_config()
            self.gc.prepare(graph)

    def warm(self, seq) -> None:
        super().warm(seq)
        if self.config.rerank != "none":
            self.gc.warm(seq)

    def step(self, frame) -> Prediction:
        timer = StageTimer()
        ids, p = self.network_step(frame, timer)
        n_micro = self.graph.n_micro
        if self.config.rerank == "none":
            return Prediction.from_candidates(ids, p, n_micro, timer.timings)
        with timer("rerank"):
            n = min(self.config.rerank_top, len(p))
            top = top_order(ids, p, n)
            cand, pc = ids[top], p[top]
            g = self.gc.consistency(frame, cand)
            fused = pc * g  # §III-B5: consistency times probability
            out = p - 2.0
            out[top[np.lexsort((-pc, -fused))]] = 2.0 - np.arange(n) / max(n, 1)
        return Prediction.from_candidates(ids, out, n_micro, timer.timings)
