"""``transfer``: the transfer-learning place classifier (§5.3.3) of the indoor visual-navigation
thesis (visual markers; BoVW, transfer-learned and pooling-free CNNs for scene recognition): a
pretrained CNN frozen up to its last convolution, then one fully connected hidden layer of 250 ReLU
units and a softmax over the places, trained on each map in ``prepare``
(topocli.methods.place_classifier: views, random crops, and with ``transfer:hsv`` the thesis's
lightness copies).

The thesis uses Inception V3 (2,048 pooled features); topocli ships EfficientNet-Lite0's
ImageNet weights (1,280 pooled features of its last convolution, the ``head`` stage), and
``--param transfer.backbone=resnet50 --param transfer.weights=FILE`` takes a local torchvision
checkpoint. Not stated by the thesis: the optimiser (Adam 1e-3), batch 32, 30 epochs.
"""

from __future__ import annotations

from topocli.api import BackendCard, lazy_attributes

__all__ = ["CARD", "TransferConfig", "TransferLocalizer"]

CARD = BackendCard(
    name="transfer",
    variants={"hsv": {"hsv": True}, "micro": {"classes": "micro"}},
    modalities=frozenset({"rgb"}),
    trainable=False,
    temporal=False,
)

__getattr__ = lazy_attributes(__name__, ".localizer")
