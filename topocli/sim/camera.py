"""The pinhole camera shared by both simulators: square pixels, principal point at the centre,
horizontal field of view ``fov_deg``; depth images hold metres along the optical axis."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Camera:
    width: int = 128
    height: int | None = None  # None: square images
    fov_deg: float = 90.0  # horizontal field of view
    max_range: float = 30.0  # metres; farther surfaces are clipped

    @property
    def h(self) -> int:
        return self.height or self.width

    @property
    def size(self) -> int:
        """The side of a square image (the pybullet renderer's images are square)."""
        return self.width

    @property
    def focal(self) -> float:
        return 0.5 * self.width / math.tan(math.radians(self.fov_deg) / 2)

    def intrinsics(self) -> dict:
        return {
            "fx": self.focal,
            "fy": self.focal,
            "cx": self.width / 2,
            "cy": self.h / 2,
            "width": self.width,
            "height": self.h,
            "fov_deg": self.fov_deg,
            "depth": "metres along the optical axis",
        }
