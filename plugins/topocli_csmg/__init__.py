"""``csmg``: the scene-graph encoding and matching network of "A Scene Graph Encoding and Matching
Network for UAV Visual Localization" (CSMG: cluster similarity masking graph), a UAV cross-view
retrieval method.

A frozen backbone's stage map (VGG16 conv4 when VGG16 weights are given, the default
backbone's stride-16 stage otherwise; 224² input as Table II) feeds the global-descriptor
encoder (channel-adapting convolution, non-local block, max pooling: Ω) and the CSMG encoder
(K = 4 learned centroids: similarity-masked node descriptors, node positions, nodes sorted by
their share of the image: Φ), both in :mod:`topocli_csmg.model`. Training is the cosine triplet
loss of Eq. (9)-(10) with map views as anchors (the paper's satellite tiles) and flight frames
as positives and negatives (its drone views). Retrieval is Alg. 1: the top-N micro nodes by Ω,
re-scored by the cosine of the sorted, flattened node descriptors.

Variants — the ablation of the paper's Fig. 11: ``csmg:global`` (Ω only), ``csmg:semi``
(the semi-global descriptor only).
"""

from __future__ import annotations

from topocli.api import BackendCard, lazy_attributes

__all__ = ["CARD", "CSMGConfig", "CSMGLocalizer"]

CARD = BackendCard(
    name="csmg",
    variants={
        "global": {"retrieval": "global"},
        "semi": {"retrieval": "semi"},
        "rrf": {"fusion": "rrf"},
    },
    modalities=frozenset({"rgb"}),
    trainable=True,
    temporal=False,
)

__getattr__ = lazy_attributes(__name__, ".localizer")
