"""The visual markers (ch. 3) of the indoor visual-navigation thesis (visual markers; BoVW,
transfer-learned and pooling-free CNNs for scene recognition): one definition of the marker
(:mod:`.pattern`), shared by the simulator that pastes it and the detector that reads it
(:mod:`.detect`), and the "lazy teacher" that labels a recorded walk by the last marker seen
(:mod:`.label`)."""

from topocli.markers.pattern import MARKER_BITS, MAX_ID, UNITS, marker_image

__all__ = ["MARKER_BITS", "MAX_ID", "UNITS", "marker_image"]
