"""The input size of a backbone that produces local feature maps, parsed once from a config value.

Methods that work on a feature map (NetVLAD, Patch-NetVLAD, GRNN's geometric consistency) were
designed for a map of tens of cells a side: Patch-NetVLAD runs VGG16 conv5 (output stride 16) on
480 × 640 images, a 30 × 40 map. Squashing every image to a small square throws that away, so
the size is a policy resolved against the images it is applied to:

- ``"long:L"`` — keep the image's aspect ratio, scale its long side to ``L`` pixels, but never
  upsample more than ``max_upscale`` × (2: beyond that interpolation adds no detail, only cost);
  both sides rounded to a multiple of 32 so that stride-16 and stride-32 stages tile exactly.
  A 384 × 512 photograph at ``long:640`` becomes 480 × 640 (a 30 × 40 map at stride 16); a 128²
  render becomes 256² (16 × 16).
- ``"HxW"`` — exactly H × W pixels (``"480x640"``: the reference's resize).
- ``N`` (an int, or ``"N"``) — an N × N square (older checkpoints and configs).
- ``None`` — the images' own size.

:data:`ImageSize` is the type of every backend config's ``image_size`` field (and GRNN's
``gc_image_size``); :meth:`InputSize.parse` is the one parse of it (cached: a value is parsed
once). A backend whose network input is set when it is built (the graph localizers, MLF,
TC-GAT) takes a fixed size, :meth:`InputSize.fixed`; the others resolve the policy against the
images: every image of one prepared map and its queries goes through the one size resolved
from the map's first image (:meth:`InputSize.resolve`), so all feature maps of a comparison
share a shape.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass

_MULTIPLE = 32

ImageSize = int | str | None


def _round(v: float) -> int:
    return max(_MULTIPLE, int(round(v / _MULTIPLE)) * _MULTIPLE)


@dataclass(frozen=True)
class InputSize:
    mode: str  # "long", "exact", "native"
    long_side: int = 0
    hw: tuple[int, int] = (0, 0)
    max_upscale: float = 2.0

    @classmethod
    @functools.lru_cache(maxsize=256, typed=True)  # noqa: B019 - a few values, kept for good
    def parse(cls, value: ImageSize) -> InputSize:
        """``"long:640"``, ``"480x640"``, ``256``, ``"256"`` or ``None``; ValueError on anything
        else."""
        if value is None:
            return cls("native")
        if isinstance(value, bool):
            raise ValueError(f"image_size {value!r}: expected 'long:L', 'HxW' or an integer")
        if isinstance(value, int):
            if value < 16:
                raise ValueError(f"image_size {value}: at least 16 pixels")
            return cls("exact", hw=(value, value))
        text = str(value).strip().lower()
        if m := re.fullmatch(r"long:(\d+)", text):
            side = int(m.group(1))
            if side < 32:
                raise ValueError(f"image_size {value!r}: the long side needs at least 32 pixels")
            return cls("long", long_side=side)
        if m := re.fullmatch(r"(\d+)x(\d+)", text):
            h, w = int(m.group(1)), int(m.group(2))
            if min(h, w) < 16:
                raise ValueError(f"image_size {value!r}: at least 16 pixels a side")
            return cls("exact", hw=(h, w))
        if text.isdigit():
            return cls.parse(int(text))
        raise ValueError(f"image_size {value!r}: expected 'long:L', 'HxW' or an integer")

    def fixed(self, who: str, native: bool = True) -> int | tuple[int, int] | None:
        """The input of a backend whose network input is set when it is built: N for an N × N
        square, (H, W), or None for the images' own size (where ``native`` allows it); an
        aspect-keeping policy is a ValueError naming ``who``."""
        if self.mode == "exact":
            h, w = self.hw
            return h if h == w else (h, w)
        if self.mode == "native" and native:
            return None
        allowed = "N or 'HxW'" + (", or none" if native else "")
        raise ValueError(f"image_size: {who} takes a fixed input size ({allowed})")

    def resolve(self, image_hw: tuple[int, int]) -> tuple[int, int]:
        """The network input (H, W) for images of size ``image_hw``."""
        if self.mode == "exact":
            return self.hw
        if self.mode == "native":
            return (int(image_hw[0]), int(image_hw[1]))
        h, w = image_hw
        scale = min(self.long_side / max(h, w), self.max_upscale)
        return _round(h * scale), _round(w * scale)
