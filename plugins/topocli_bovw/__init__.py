"""``bovw``: the bag-of-visual-words place classifier (§5.2) of the indoor visual-navigation thesis
(visual markers; BoVW, transfer-learned and pooling-free CNNs for scene recognition): dense SIFT —
descriptors of 16 × 16-pixel cells on a fixed grid of key points 8 pixels apart, no detector
(§5.2.2) — a k-means vocabulary of N words fitted on the map's training images (faiss), each image
encoded by its linear distances to the N words (§5.2.2: "an histogram of linear distances to those N
cluster points": per word, the mean distance of the image's descriptors to it, standardised over the
training images), and a fully connected network with one or two hidden layers and leaky ReLU
(§5.2.3), softmax over the places. Fitted in ``prepare`` (topocli.methods.place_classifier).

Variants: Table 5.1's configurations — ``bovw`` (1,000 words, hidden 1,000 and 1,000),
``bovw:b`` (1,000; 1,000 and 500), ``bovw:c`` (1,200; 1,500 and 1,000) — ``bovw:h1`` (one
hidden layer of 1,000), ``bovw:hist`` (the usual hard-assignment word histogram instead of
distances), ``bovw:hsv`` (the thesis's lightness copies). Not stated by the thesis: the leaky
slope (0.01, PyTorch's), the optimiser (Adam 1e-3), batch 32, 30 epochs.
"""

from __future__ import annotations

from topocli.api import BackendCard, lazy_attributes

__all__ = ["CARD", "BoVWConfig", "BoVWLocalizer"]

CARD = BackendCard(
    name="bovw",
    variants={
        "b": {"words": 1000, "hidden": [1000, 500]},
        "c": {"words": 1200, "hidden": [1500, 1000]},
        "h1": {"hidden": [1000]},
        "hist": {"encoding": "hist"},
        "hsv": {"hsv": True},
        "micro": {"classes": "micro"},
    },
    modalities=frozenset({"rgb"}),
    trainable=False,
    temporal=False,
)

__getattr__ = lazy_attributes(__name__, ".localizer")
