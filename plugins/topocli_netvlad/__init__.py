"""``netvlad``: NetVLAD place recognition (Arandjelović et al., CVPR 2016) over the micro-node
images of the graph, as the baseline of Felicioni et al., "Vision-based Topological Localization for
MAVs" §IV-B.

Local descriptors are a backbone stage's feature map (default EfficientNet-Lite0 ``block10``,
112-d at output stride 16, images scaled to a 640-pixel long side with their aspect ratio kept:
a 30 × 40 map for 4:3 photographs), read from the shared feature cache. The NetVLAD
layer (``topocli.methods.layers.netvlad``) is initialised by k-means on local descriptors of the map images;
training follows the seed: graph node images are the database and flight frames the queries,
with the weakly supervised triplet ranking loss and hard-negative mining (positives: the views of
the ground-truth macro node; negatives: views of macro nodes more than ``neg_min_hops`` hops
away, the ``negatives`` closest under the current model). The backbone stays frozen so that
training runs on cached features (the paper also fine-tunes conv5; see docs/backends/netvlad.md).
Retrieval is exact inner-product search with faiss over the micro-node descriptors, optionally
after PCA-whitening.

Variants: ``netvlad:kmeans`` (training-free: k-means-initialised clusters, no training; also what
an untrained ``netvlad`` does), ``netvlad:pca512`` / ``netvlad:pca128`` (PCA-whitening),
``netvlad:kmeans-pca512`` (training-free with the per-map WPCA of training-free Patch-NetVLAD).
"""

from __future__ import annotations

from topocli.api import BackendCard, lazy_attributes

__all__ = ["CARD", "NetVLADConfig", "NetVLADLocalizer"]

CARD = BackendCard(
    name="netvlad",
    variants={
        "kmeans": {"train": False},
        "pca512": {"pca_dim": 512},
        "pca128": {"pca_dim": 128},
        # the retrieval stage of training-free Patch-NetVLAD: the same per-map WPCA, so that
        # re-ranking's effect is one difference between two rows
        "kmeans-pca512": {"train": False, "pca_dim": 512},
    },
    modalities=frozenset({"rgb"}),
    trainable=True,
    temporal=False,
)

__getattr__ = lazy_attributes(__name__, ".localizer")
