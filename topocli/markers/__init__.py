"""The thesis's visual markers (003_c733fd39a2eeff5e.txt ch. 3): one definition of the marker
(:mod:`.pattern`), shared by the simulator that pastes it and the detector that reads it
(:mod:`.detect`), and the "lazy teacher" that labels a recorded walk by the last marker seen
(:mod:`.label`)."""

from topocli.markers.pattern import MARKER_BITS, MAX_ID, UNITS, marker_image

__all__ = ["MARKER_BITS", "MAX_ID", "UNITS", "marker_image"]
