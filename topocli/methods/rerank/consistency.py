"""GRNN's re-ranking module (Felicioni et al., "Vision-based Topological Localization for MAVs"
§III-B5) as a component the localizer owns.

"We extract patches at multiple scales and compute VLAD descriptors on the images of the top-5
candidate micro nodes and on the current observation ... The consistency scores are then
multiplied by the prediction probabilities." The module is a NetVLAD descriptor of its own
(:class:`~topocli.methods.retrieval.NetVLADDescriptor`: its layer triplet-trained as
Patch-NetVLAD's, or k-means and WPCA fitted per map) and the patch verifier
(:class:`~topocli.methods.rerank.verifier.GeometricVerifier`, GC = RANSAC or s-GC = rapid spatial
scoring). It is not a Localizer: it ranks nothing by itself, it scores the candidates it is
given, and its weights live under ``gc.`` in the owner's checkpoint.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from topocli.graph.model import TopoGraph
from topocli.methods.rerank.verifier import GeometricVerifier, RerankConfig
from topocli.methods.retrieval import NetVLADConfig, NetVLADDescriptor


class GeometricConsistency:
    def __init__(self, netvlad: NetVLADConfig, rerank: RerankConfig, seed: int = 0):
        self.rerank = rerank
        self.descriptor = NetVLADDescriptor(netvlad, seed=seed)
        self.verifier: GeometricVerifier | None = None

    @property
    def needs_training(self) -> bool:
        return self.descriptor.needs_training

    def fit(self, data, sets, progress=None, work_dir: Path | None = None) -> float:
        """Train (or fit) the descriptor on the training sets, its resumable state in
        ``work_dir`` (when given); seconds taken."""
        self.descriptor.work_dir = work_dir
        return self.descriptor.fit(data, sets, progress).seconds

    def prepare(self, graph: TopoGraph) -> None:
        d = self.descriptor
        d.prepare(graph)
        self.verifier = GeometricVerifier(
            d.layer, d.map_shape, d.cell_px, self.rerank, d.pca_mean, d.pca_proj, d.pca_bias
        )
        self.verifier.prepare(d.db_maps.reshape(-1, *d.map_shape))

    def warm(self, seq) -> None:
        self.descriptor.warm(seq)

    def consistency(self, frame, candidates: np.ndarray) -> np.ndarray:
        """s^g in [0, 1] of each candidate micro node for ``frame`` (to multiply with s^p)."""
        d = self.descriptor
        qmap = d.query_map(frame)[0].reshape(d.map_shape)
        return self.verifier.consistency(self.verifier.describe(qmap), candidates)

    def state_dict(self) -> dict[str, np.ndarray]:
        return self.descriptor.state_dict()

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.descriptor.load_state_dict(state)
