"""``patchnetvlad``: Patch-NetVLAD (Hausler et al., CVPR 2021) as the MAV paper's strongest
baseline (Felicioni et al., "Vision-based Topological Localization for MAVs" §IV-B): NetVLAD
retrieval, then the candidates re-ranked by geometric consistency of multi-scale patch-level NetVLAD
descriptors (``topocli.methods.rerank``).

Variants as in §IV-B: ``patchnetvlad`` re-ranks every node image, ``patchnetvlad:5`` the NetVLAD
top-5, ``patchnetvlad:s`` re-ranks every node image with rapid spatial scoring (no RANSAC);
``:speed`` is the reference's speed configuration (patch size 5 alone, rapid scoring, every
node); ``:5-rrf`` and ``:s-rrf`` fuse the re-ranked order with NetVLAD's by reciprocal rank fusion
instead of replacing it (``fusion=rrf`` on any variant). The WPCA (512 by default, the
dimension of the paper's speed configuration) is fitted per map on patch-level descriptors
unless the NetVLAD layer was trained (see :class:`~topocli.methods.retrieval.NetVLADConfig`).
"""

from __future__ import annotations

from topocli.api import BackendCard, lazy_attributes

__all__ = ["CARD", "PatchNetVLADConfig", "PatchNetVLADLocalizer"]

CARD = BackendCard(
    name="patchnetvlad",
    variants={
        "5": {"rerank_top": 5},
        "s": {"scorer": "rapid"},
        "5-rrf": {"rerank_top": 5, "fusion": "rrf"},
        "s-rrf": {"scorer": "rapid", "fusion": "rrf"},
        # the reference's speed configuration: one patch size, rapid spatial scoring
        "speed": {"patch_sizes": (5,), "patch_weights": (1.0,), "scorer": "rapid"},
    },
    modalities=frozenset({"rgb"}),
    trainable=True,
    temporal=False,
)

__getattr__ = lazy_attributes(__name__, ".localizer")
