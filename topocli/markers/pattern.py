"""The marker of the thesis (§3.1, Fig. 3.2, Eq. 3.1): three concentric black square outlines
with equal differences in side, around a 3 × 3 grid of cells, each filled (bit 1) or empty
(bit 0): a 9-bit id.

Geometry, in units of 1/16 of the marker's side (its printed square, white margin included):
a 1-unit white margin; rings of 1 unit with 1-unit gaps, whose outer sides are 14, 10 and 6
units (holes 12, 8 and 4); the 4-unit centre holds the 3 × 3 cells, each filled over its
middle 60 %. The id is ``Σ_k x_k 2^(8−k)`` with cells k = 0…8 row by row from the top left
(the thesis's Eq. 3.1 sums 2^i x_i without fixing the order of the cells: this fixes one).
"""

from __future__ import annotations

import numpy as np

UNITS = 16  # the marker's side in units
MARKER_BITS = 9
MAX_ID = 2**MARKER_BITS - 1
# Outer side of each black ring and of its hole, in units (outermost first).
RING_SIDES = ((14, 12), (10, 8), (6, 4))
CENTRE = (6.0, 10.0)  # the cell grid's extent in units
CELL_FILL = 0.6  # the filled share of a cell's side


def check_id(marker_id: int) -> int:
    if not 0 <= int(marker_id) <= MAX_ID:
        raise ValueError(f"marker ids are {MARKER_BITS}-bit (0..{MAX_ID}), got {marker_id}")
    return int(marker_id)


def id_bits(marker_id: int) -> np.ndarray:
    """The 3 × 3 cells (1 = filled) of ``marker_id``, row by row from the top left."""
    m = check_id(marker_id)
    return np.array([(m >> (8 - k)) & 1 for k in range(9)], dtype=np.uint8).reshape(3, 3)


def bits_id(bits: np.ndarray) -> int:
    """Inverse of :func:`id_bits`."""
    flat = np.asarray(bits, dtype=np.int64).reshape(9)
    return int(sum(int(b) << (8 - k) for k, b in enumerate(flat)))


def cell_centres() -> np.ndarray:
    """3 × 3 × 2 (x, y) centres of the cells, in units from the marker's top left corner."""
    lo, hi = CENTRE
    step = (hi - lo) / 3
    c = lo + step * (np.arange(3) + 0.5)
    return np.stack(np.meshgrid(c, c), axis=-1)


def marker_image(marker_id: int, px: int = 96) -> np.ndarray:
    """The marker as a ``px`` × ``px`` × 3 uint8 image (black on white)."""
    bits = id_bits(marker_id)
    u = px / UNITS
    img = np.full((px, px), 255, dtype=np.uint8)
    for outer, hole in RING_SIDES:
        o = int(round((UNITS - outer) / 2 * u))
        img[o : px - o, o : px - o] = 0
        i = int(round((UNITS - hole) / 2 * u))
        img[i : px - i, i : px - i] = 255
    lo, hi = CENTRE
    cell = (hi - lo) / 3
    pad = (1 - CELL_FILL) / 2 * cell
    for r in range(3):
        for c in range(3):
            if bits[r, c]:
                y0, y1 = lo + r * cell + pad, lo + (r + 1) * cell - pad
                x0, x1 = lo + c * cell + pad, lo + (c + 1) * cell - pad
                img[round(y0 * u) : round(y1 * u), round(x0 * u) : round(x1 * u)] = 0
    return np.repeat(img[:, :, None], 3, axis=2)
