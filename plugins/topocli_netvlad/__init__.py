"""``netvlad``: NetVLAD place recognition (Arandjelović et al., CVPR 2016) over the micro-node
images of the graph, as the baseline of 000_e5fb82e85a2544a6.txt §IV-B.

Local descriptors are a backbone stage's feature map (default EfficientNet-Lite0 ``block15``,
320-d, images resized to 256² → an 8 × 8 map), read from the shared feature cache. The NetVLAD
layer (``topocli.nn.netvlad``) is initialised by k-means on local descriptors of the map images;
training follows the seed: graph node images are the database and flight frames the queries,
with the weakly supervised triplet ranking loss and hard-negative mining (positives: the views of
the ground-truth macro node; negatives: views of macro nodes more than ``neg_min_hops`` hops
away, the ``negatives`` closest under the current model). The backbone stays frozen so that
training runs on cached features (the paper also fine-tunes conv5; see docs/backends/netvlad.md).
Retrieval is exact inner-product search with faiss over the micro-node descriptors, optionally
after PCA-whitening.

Variants: ``netvlad:kmeans`` (training-free: k-means-initialised clusters, no training; also what
an untrained ``netvlad`` does), ``netvlad:pca512`` / ``netvlad:pca128`` (PCA-whitening).
"""

from __future__ import annotations

from topocli.nn.netvlad_retrieval import NetVLADBase, NetVLADConfig

__all__ = ["NetVLADConfig", "NetVLADLocalizer"]


class NetVLADLocalizer(NetVLADBase):
    name = "netvlad"
    variants = {"kmeans": {"train": False}, "pca512": {"pca_dim": 512}, "pca128": {"pca_dim": 128}}
