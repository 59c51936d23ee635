"""``grnn``: the graph recurrent topological localizer of Felicioni et al., "Vision-based
Topological Localization for MAVs" (the MAV paper).

Per frame: multi-level features of the image (PCA to 512) enter a graph network over the
topological map (spatial correlation, Alg. 1–3), a GCN carries a graph state across frames
(temporal correlation, Eq. 2), a linear layer and a softmax over all micro nodes give the node
probabilities (Eq. 3), and the top-5 micro nodes are re-ranked by the probability times their
geometric consistency with the frame (§III-B5: :class:`topocli.methods.rerank.consistency.
GeometricConsistency`, a component GRNN owns — its own NetVLAD descriptor, trained as in
Patch-NetVLAD, and the patch verifier shared with ``patchnetvlad``).

Variants — the rows of Tables I and II:

- ``grnn`` (w/ GC, RANSAC), ``grnn:sgc`` (w/ s-GC, rapid spatial scoring), ``grnn:nogc``;
- ablations ``grnn:nomlf`` (last-block features instead of MLF), ``grnn:notc`` (no temporal
  module), ``grnn:base`` (neither, no GC: Table II's first row), ``grnn:tc`` (TC only),
  ``grnn:mlf`` (MLF only).

Training (§III-C2, the loop of :mod:`topocli.methods.graph_localizer` shared with ``goln`` and
``stgln``): cross-entropy on the ground-truth micro node of each frame, batches of 32 sequences
(graphs of different sizes stacked block-diagonally, no padding) stepped with the state carried
and truncated back-propagation every 8 frames, Adam with weight decay 0.001, learning rate
1e-4 × 0.7 every 20 epochs (the default schedule scales this to 20 epochs, decay every 5), on
cached features; a held-out tenth of the training *scenes* (never trained on) gives a validation
MNA per epoch and the best epoch is kept; the training state is saved every epoch when a work
directory is set, and a rerun resumes from it.
"""

from __future__ import annotations

from topocli.api import BackendCard, lazy_attributes

__all__ = ["CARD", "GRNNConfig", "GRNNLocalizer"]

CARD = BackendCard(
    name="grnn",
    variants={
        "place": {"tc_views": "place"},
        "l2": {"feature_norm": "l2"},
        "xu": {"product_input": True},
        "l2xu": {"feature_norm": "l2", "product_input": True},
        "sgc": {"rerank": "sgc"},
        "nogc": {"rerank": "none"},
        "nomlf": {"mlf": False},
        "notc": {"temporal": False, "rerank": "none", "gc_train": False},
        "mlf": {"temporal": False, "rerank": "none", "gc_train": False},
        "tc": {"mlf": False, "rerank": "none", "gc_train": False},
        "base": {"mlf": False, "temporal": False, "rerank": "none", "gc_train": False},
    },
    modalities=frozenset({"rgb"}),
    trainable=True,
    temporal=True,
)

__getattr__ = lazy_attributes(__name__, ".localizer")
