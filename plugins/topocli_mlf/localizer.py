"""The Localizer of ``mlf`` (and the modules it needs), loaded on first use: the package
(topocli_mlf/__init__.py) holds the description and the card that ``topocli backends`` reads."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from topocli.api import FitReport, Localizer, Prediction, StageTimer
from topocli.core.errors import BackendError
from topocli.features.extract import FeatureSpec
from topocli.features.input_size import ImageSize, InputSize
from topocli.features.pca import PCAProjection, unit_rows
from topocli.features.provider import FeatureProvider
from topocli.graph.model import TopoGraph
from topocli.search.index import SEARCH_FIELDS, SearchConfig, SearchesMap
from topocli_mlf import CARD


@dataclass
class MLFConfig(SearchConfig):
    backbone: str = "efficientnet-lite0"
    weights: str | None = None
    image_size: ImageSize = None  # N, "HxW" or None: the images' own size (as the graph localizers)
    mlf: bool = True  # every block (MLF); False: the last block only
    feature_dim: int = 512  # PCA output; 0: no PCA
    pca_on: str = "train"  # "train": the training graphs' node images (as GRNN); "map": each map
    normalize: str = "none"  # "none" (the paper's features) or "l2" (the vector before the PCA)

    def __post_init__(self) -> None:
        super().__post_init__()
        InputSize.parse(self.image_size).fixed("mlf")  # ValueError names a size it cannot take
        if self.pca_on not in ("train", "map"):
            raise ValueError("pca_on must be 'train' or 'map'")
        if self.normalize not in ("none", "l2"):
            raise ValueError("normalize must be 'none' or 'l2'")
        if self.feature_dim < 0:
            raise ValueError("feature_dim must be >= 0")


class MLFLocalizer(SearchesMap, Localizer):
    card = CARD
    devices = frozenset({"cpu", "cuda", "mps"})  # the backbone on the device, the rest numpy
    Config = MLFConfig
    inference_fields = SEARCH_FIELDS

    def __init__(self, config=None, *, device="cpu", seed=0):
        super().__init__(config, device=device, seed=seed)
        c = self.config
        self.provider = FeatureProvider(
            FeatureSpec(
                backbone=c.backbone,
                weights=c.weights,
                layers=("mlf",) if c.mlf else ("last",),
                image_size=InputSize.parse(c.image_size).fixed("mlf"),
            ),
            device=self.device,
        )
        self.pca: PCAProjection | None = None
        self._warm: dict = {}

    def feature_providers(self, first_view=None) -> list[FeatureProvider]:
        return [self.provider]

    @property
    def needs_training(self) -> bool:
        return self.config.pca_on == "train" and self.config.feature_dim > 0

    def _raw(self, feats: np.ndarray) -> np.ndarray:
        return unit_rows(feats) if self.config.normalize == "l2" else feats

    def _node_raw(self, graph: TopoGraph) -> np.ndarray:
        return self._raw(
            self.provider.for_paths([graph.view_path(i) for i in range(graph.n_micro)])
        )

    def _fit_pca(self, feats: np.ndarray) -> PCAProjection:
        dim = min(self.config.feature_dim, len(feats))
        return PCAProjection.fit(feats, dim, seed=self.seed)

    def fit(self, data, sets=("train",), progress=None) -> FitReport:
        import time

        if not self.needs_training:
            return super().fit(data, sets, progress)
        t0 = time.perf_counter()
        envs = dict.fromkeys(s.env_id for s in data.sequences(list(sets)))
        if not envs:
            raise BackendError(f"{self.name}: the training sets have no sequences")
        feats = np.concatenate([self._node_raw(data.environments[e].graph) for e in envs])
        if progress:
            progress(f"{self.name}: PCA on {len(feats)} node images of {len(envs)} maps")
        self.pca = self._fit_pca(feats)
        self.train_info = {"environments": len(envs), "node_images": len(feats)}
        return FitReport(epochs=1, seconds=time.perf_counter() - t0)

    def state_dict(self) -> dict[str, np.ndarray]:
        if self.pca is None:
            raise BackendError(f"{self.name}: nothing to save before training")
        return self.pca.state_dict()

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.pca = PCAProjection.from_state_dict(state)

    def _project(self, feats: np.ndarray) -> np.ndarray:
        out = feats if self.config.feature_dim == 0 else self.pca.transform(feats)
        return unit_rows(np.asarray(out, dtype=np.float32))

    def prepare(self, graph: TopoGraph) -> None:
        raw = self._node_raw(graph)
        if self.config.feature_dim and self.config.pca_on == "map":
            self.pca = self._fit_pca(raw)
        elif self.config.feature_dim and self.pca is None:
            raise BackendError(f"{self.name}: not trained: run topocli train or give a checkpoint")
        self.index_map(self._project(raw))

    def warm(self, seq) -> None:
        feats = self._project(self._raw(self.provider.for_paths([r.rgb for r in seq.records])))
        self._warm = {r.rgb.resolve(): feats[k] for k, r in enumerate(seq.records)}

    def step(self, frame) -> Prediction:
        timer = StageTimer()
        with timer("extract"):
            key = frame.path.resolve() if frame.path is not None else None
            q = self._warm.get(key)
            if q is None:
                q = self._project(self._raw(self.provider.for_frame(frame.rgb, frame.path)))[0]
        return self.predict(q, timer)
