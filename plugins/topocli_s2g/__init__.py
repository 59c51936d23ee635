"""``s2g``: semantic scene graphs classified into places, after Yoshida et al., "Classification
and Embedding of Semantic Scene Graphs for Active Cross-Domain Self-Localization".

Each image becomes a semantic scene graph (:mod:`topocli.features.scene_graph`: the S2G paper's seven
categories, connected regions as nodes, adjacency as edges, region merging, the 189-valued
bearing-range-semantic code per node). The places are the map's macro nodes (the S2G paper's grid
cells; a map from ``build-graph --grid`` gives exactly those). In ``prepare`` the classifier fits
on the map it is given — its node views and random crops of them (the viewpoint variety of the
S2G paper's training traversal) — so map and queries can come from different domains, the S2G paper's
cross-season setting (our test-night and test-season sets).

- ``s2g`` — the S2G paper's GCN (§3.2): sum message passing over each node and its neighbours, one
  fully connected layer + ReLU per layer, mean readout, a fully connected layer and softmax over
  the places;
- ``s2g:knn`` — kNN on the image's 189-d histogram of node codes (§4.2);
- ``s2g:nbnn`` — naive-Bayes nearest neighbour on the node feature sets (§4.2);
- ablations ``s2g:s`` (semantic-only nodes, Table 1's S), ``s2g:b-r-s`` (3-hot concatenated
  nodes, Table 2), ``s2g:image`` (one node for the whole image, Table 2's "BRS image"),
  ``s2g:norm`` (without region merging, Table 1's w/o RM).

The S2G paper's multi-view Bayes filter with reciprocal rank fusion is the ``+rrf`` wrapper
(``--fusion rrf``), which applies to every backend.
"""

from __future__ import annotations

from topocli.api import BackendCard, lazy_attributes

__all__ = ["CARD", "S2GConfig", "S2GLocalizer"]

CARD = BackendCard(
    name="s2g",
    variants={
        "knn": {"method": "knn"},
        "nbnn": {"method": "nbnn"},
        "s": {"descriptor": "s"},
        "b-r-s": {"descriptor": "b-r-s"},
        "image": {"topology": "image"},
        "norm": {"merge": False},
    },
    modalities=frozenset({"semantics"}),
    trainable=False,
    temporal=False,
)

__getattr__ = lazy_attributes(__name__, ".localizer")
