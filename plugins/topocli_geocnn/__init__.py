"""``geocnn``: the pooling-free geometric CNN (ch. 6) of the indoor visual-navigation thesis (visual
markers; BoVW, transfer-learned and pooling-free CNNs for scene recognition): a place classifier
trained from scratch on each map, whose strided convolutions keep where things are in the image (no
pooling, no factorised convolutions), so that a flipped view is a different scene (§6.2.2).

Architecture (§6.2.1's table, every size and weight count reproduced): 300 × 300 × 3 input;
convolutions 7×7×48 stride 3, 9×9×32 stride 2, 11×11×24, 22×22×16 (no padding), each with ReLU
and dropout 0.1; the modified inception block — 1×1 then 3×3×8 on the left, 1×1 then 5×5×8 on
the right, no pooling branch — whose two 14×14×8 outputs are stacked along the height
(28×14×8); flatten (3,136), dropout, fully connected 200 with ReLU, softmax over the places.

Fitted in ``prepare`` (topocli.methods.place_classifier): the map's views, random crops and,
with ``geocnn:hsv``, the thesis's lightness copies. Not stated by the thesis: the optimiser
(Adam 1e-3), batch 32; 50 epochs, as its Fig. 6.4.
"""

from __future__ import annotations

from topocli.api import BackendCard, lazy_attributes

__all__ = ["CARD", "GeoCNN", "GeoCNNConfig", "GeoCNNLocalizer"]

CARD = BackendCard(
    name="geocnn",
    variants={"hsv": {"hsv": True}, "micro": {"classes": "micro"}},
    modalities=frozenset({"rgb"}),
    trainable=False,
    temporal=False,
)

__getattr__ = lazy_attributes(__name__, ".localizer")
