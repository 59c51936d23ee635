"""``sad``: training-free matching of patch-normalised grayscale thumbnails by the sum of
absolute differences, the image-difference front end of SeqSLAM (Milford & Wyeth, ICRA 2012).

Every frame is converted to grayscale, downsampled to ``width`` × ``height`` (area
interpolation), and each ``patch`` × ``patch`` block is normalised to zero mean and unit
standard deviation so that the comparison ignores local brightness and contrast. The score of
micro node i is minus the mean absolute difference between the query thumbnail and node i's
thumbnail; the ranking covers every micro node. It is the classical baseline row of every table.
"""

from __future__ import annotations

from topocli.api import BackendCard, lazy_attributes

__all__ = ["CARD", "SadConfig", "thumbnail", "SadLocalizer"]

CARD = BackendCard(
    name="sad",
    variants={"nonorm": {"patch": 0}},
    modalities=frozenset({"rgb"}),
    trainable=False,
    temporal=False,
)

__getattr__ = lazy_attributes(__name__, ".localizer")
