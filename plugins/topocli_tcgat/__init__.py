"""``tcgat``: the RGB-D place-recognition method of "Enhancing Visual Place Recognition with
Multi-modal Features and Time-constrained Graph Attention Aggregation" — dual-branch feature
extraction, the noise filter (NFM) and shared fusion (SFFM) modules, NetVLAD, and time-constrained
graph attention (TC-GAT) over the recent query descriptors.

The RGB branch is a frozen pretrained backbone cut at four levels (VGG16 conv2-conv5_3 when
VGG16 weights are given; EfficientNet-Lite0's stages of the same output strides otherwise); the
depth branch a truncated ResNet-18 trained with the fusion modules and NetVLAD (K = 64) by the
triplet loss with hard negatives; descriptors are PCA-reduced, and each query descriptor is
refined by the TC-GAT over the frames before it (streaming) before retrieval over the map's
micro-node views (:mod:`topocli_tcgat.model`).

Variants — the rows of the paper's Table IV (and one more, NFM without SFFM):
``tcgat:rgb`` (RGB only), ``tcgat:add`` (RGB + depth, late addition), ``tcgat:nfm`` (late
addition of NFM-filtered depth), ``tcgat:sffm`` (NFM + SFFM, no graph attention),
``tcgat:gat`` (+ GAT without the time term); ``tcgat`` itself is + TC-GAT.
"""

from __future__ import annotations

from topocli.api import BackendCard, lazy_attributes

__all__ = ["CARD", "TCGATConfig", "TCGATLocalizer"]

CARD = BackendCard(
    name="tcgat",
    variants={
        "rgb": {"fusion": "none", "aggregation": "none"},
        "add": {"fusion": "add", "aggregation": "none"},
        "nfm": {"fusion": "nfm", "aggregation": "none"},
        "sffm": {"aggregation": "none"},
        "gat": {"aggregation": "gat"},
    },
    modalities=frozenset({"rgb", "depth"}),
    trainable=True,
    temporal=True,
)

__getattr__ = lazy_attributes(__name__, ".localizer")
