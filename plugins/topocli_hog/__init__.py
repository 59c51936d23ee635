"""``hog``: training-free whole-image HOG descriptors matched by cosine similarity, the HOG
baseline of VPR-Bench (Zaffar et al., "VPR-Bench: An Open-Source Visual Place Recognition
Evaluation Framework with Quantifiable Viewpoint and Appearance Change", IJCV 2021), with
Dalal & Triggs's histograms of oriented gradients (CVPR 2005) as the descriptor.

Every image is converted to grayscale, resized to ``width`` × ``height`` (bilinear, as
VPR-Bench's ``cv2.resize``), and described by one HOG vector over the whole image
(``skimage.feature.hog``: ``orientations`` unsigned bins per ``pixels_per_cell`` cell, blocks of
``cells_per_block`` cells stepping one cell, ``block_norm`` per block), then L2-normalised. The
defaults, 512 × 512 with 16-pixel cells, 2 × 2-cell (32-pixel) blocks at a 16-pixel stride and
9 bins under L2-Hys, have the geometry of ``cv2.HOGDescriptor((512, 512), (32, 32), (16, 16),
(16, 16), 9)``. VPR-Bench's released ``HOG_VPR.py`` uses single-cell blocks (16 × 16) at an
8-pixel stride on the colour image, which skimage cannot express (its blocks step whole cells);
``cells_per_block=1`` is the nearest. The score of micro node i is the cosine similarity between
the query's descriptor and node i's, as VPR-Bench's ``perform_VPR``; every micro node is ranked.
"""

from __future__ import annotations

from topocli.api import BackendCard, lazy_attributes

__all__ = ["CARD", "HogConfig", "hog_descriptor", "HogLocalizer"]

CARD = BackendCard(
    name="hog",
    modalities=frozenset({"rgb"}),
    trainable=False,
    temporal=False,
)

__getattr__ = lazy_attributes(__name__, ".localizer")
