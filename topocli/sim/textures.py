"""Procedural texture families for walls, floors, ceilings and pictures.

Each family draws a seamless tile (RGB uint8) from a generator and a palette; a tile covers
``TILE_M`` metres of surface, and meshes repeat it by world-scaled UVs. Families are grouped per
appearance style so that the test styles use textures the training style never saw.

The ``photo-*`` families are real photographs shipped with scikit-image (``skimage.data``:
brick, grass, gravel, and for pictures a few photographs): a random crop, tinted by the palette
and made seamless by blending it with its half-period shift (the classic offset-and-blend tile),
so walls and floors carry real texture statistics beside the procedural families.
"""

from __future__ import annotations

import colorsys
import functools

import numpy as np

TILE_PX = 64
TILE_M = 1.0


def _rgb(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, np.clip(s, 0, 1), np.clip(v, 0, 1))) * 255.0


def _palette(
    rng: np.random.Generator, hue_range, sat_range, val_range, n: int = 2
) -> list[np.ndarray]:
    h = rng.uniform(*hue_range)
    out = []
    for _ in range(n):
        out.append(
            _rgb(h + rng.uniform(-0.06, 0.06), rng.uniform(*sat_range), rng.uniform(*val_range))
        )
    return out


def _smooth_noise(rng: np.random.Generator, cells: int, px: int = TILE_PX) -> np.ndarray:
    """Seamless value noise in [0, 1]: a periodic random grid upsampled by cosine interpolation."""
    g = rng.random((cells, cells))
    t = np.arange(px) * cells / px
    i0 = np.floor(t).astype(int) % cells
    i1 = (i0 + 1) % cells
    f = (1 - np.cos(np.pi * (t - np.floor(t)))) / 2
    rows = (
        g[i0][:, None] * (1 - f)[:, None, None] + g[i1][:, None] * f[:, None, None]
    )  # (px, 1, cells)
    rows = rows[:, 0, :]
    return rows[:, i0] * (1 - f)[None, :] + rows[:, i1] * f[None, :]


PHOTO_SOURCES = {
    "photo-brick": "brick",
    "photo-grass": "grass",
    "photo-gravel": "gravel",
    "photo-picture": ("astronaut", "coffee", "chelsea", "rocket", "camera", "moon", "page"),
}
PHOTO_TILE_PX = 128


@functools.cache
def _photo(name: str) -> np.ndarray:
    """A scikit-image sample photograph as float RGB in [0, 1] (shipped with the package)."""
    import skimage.data

    img = np.asarray(getattr(skimage.data, name)(), dtype=np.float64) / 255.0
    return img[:, :, :3] if img.ndim == 3 else np.repeat(img[:, :, None], 3, axis=2)


def _seamless(img: np.ndarray) -> np.ndarray:
    """Offset-and-blend, one axis at a time: weight the image by a window that vanishes at its
    two borders and fill in with the image rolled by half its size, whose borders meet where the
    tile repeats; the roll's own jump falls where the window is one. Blending along y keeps the
    x-periodicity (its weights depend on y only), so the tile repeats without seams both ways."""
    out = img
    for axis in (1, 0):
        n = out.shape[axis]
        w = np.sin(np.pi * (np.arange(n) + 0.5) / n) ** 2
        w = w[None, :, None] if axis == 1 else w[:, None, None]
        out = w * out + (1 - w) * np.roll(out, n // 2, axis=axis)
    return out


def photo_tile(family: str, rng: np.random.Generator, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A PHOTO_TILE_PX² tile cut from a real photograph: its (stretched) luminance modulates
    palette colour ``a`` with a little of ``b`` in the shadows for the grey textures; pictures
    keep their colour, gently tinted."""
    src = PHOTO_SOURCES[family]
    name = str(rng.choice(src)) if isinstance(src, tuple) else src
    img = _photo(name)
    side = int(rng.integers(PHOTO_TILE_PX, min(img.shape[:2]) + 1))
    y0 = int(rng.integers(0, img.shape[0] - side + 1))
    x0 = int(rng.integers(0, img.shape[1] - side + 1))
    crop = img[y0 : y0 + side, x0 : x0 + side]
    import cv2

    crop = cv2.resize(crop, (PHOTO_TILE_PX, PHOTO_TILE_PX), interpolation=cv2.INTER_AREA)
    if family == "photo-picture":
        out = crop * (0.8 * 255.0) + 0.2 * a[None, None]
    else:
        g = _seamless(crop).mean(axis=2, keepdims=True)
        g = (g - g.min()) / max(1e-6, g.max() - g.min())
        out = a[None, None] * (0.3 + 0.7 * g) + b[None, None] * 0.2 * (1 - g)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def tile(
    family: str,
    rng: np.random.Generator,
    hue_range=(0.0, 1.0),
    sat_range=(0.2, 0.6),
    val_range=(0.5, 0.9),
) -> np.ndarray:
    """One seamless RGB tile of ``family`` (TILE_PX², PHOTO_TILE_PX² for ``photo-*``)."""
    a, b = _palette(rng, hue_range, sat_range, val_range)
    if family.startswith("photo-"):
        return photo_tile(family, rng, a, b)
    y, x = np.mgrid[0:TILE_PX, 0:TILE_PX] / TILE_PX
    if family == "plain":
        img = a[None, None] * (0.94 + 0.06 * _smooth_noise(rng, 8))[:, :, None]
    elif family == "stripes":
        n = int(rng.integers(2, 7))
        img = np.where(((x * n) % 1.0 < rng.uniform(0.3, 0.7))[:, :, None], a, b)
    elif family == "diagonal":
        n = int(rng.integers(2, 6))
        img = np.where((((x + y) * n) % 1.0 < 0.5)[:, :, None], a, b)
    elif family == "checker":
        n = int(rng.choice([2, 4]))
        img = np.where((((np.floor(x * n) + np.floor(y * n)) % 2) == 0)[:, :, None], a, b)
    elif family == "brick":
        rows = 4
        r = np.floor(y * rows)
        shifted = (x * 2 + 0.5 * (r % 2)) % 1.0
        mortar = ((y * rows) % 1.0 < 0.1) | (shifted < 0.05)
        img = np.where(
            mortar[:, :, None],
            np.array([205.0, 200, 190]),
            a * (0.85 + 0.15 * _smooth_noise(rng, 16))[:, :, None],
        )
    elif family == "tiles":
        n = int(rng.choice([2, 4]))
        grout = ((x * n) % 1.0 < 0.06) | ((y * n) % 1.0 < 0.06)
        img = np.where(
            grout[:, :, None], b * 0.6, a * (0.92 + 0.08 * _smooth_noise(rng, 8))[:, :, None]
        )
    elif family == "wood":
        planks = 4
        p = np.floor(y * planks)
        grain = (
            np.sin(2 * np.pi * (x * rng.uniform(2, 5) + 3 * _smooth_noise(rng, 4) + p * 0.37)) * 0.5
            + 0.5
        )
        seam = (y * planks) % 1.0 < 0.04
        img = np.where(seam[:, :, None], a * 0.5, (a * (0.75 + 0.25 * grain)[:, :, None]))
    elif family == "marble":
        v = np.sin(2 * np.pi * (x + 2.5 * _smooth_noise(rng, 4) + 1.5 * _smooth_noise(rng, 8)))
        img = a[None, None] * (0.8 + 0.2 * v)[:, :, None] + b[None, None] * 0.0
    elif family == "wallpaper":
        n = 4
        cx, cy = (x * n) % 1.0 - 0.5, (y * n) % 1.0 - 0.5
        motif = (np.abs(cx) + np.abs(cy)) < 0.22
        img = np.where(motif[:, :, None], b, a)
    elif family == "dots":
        n = 5
        cx, cy = (x * n) % 1.0 - 0.5, (y * n) % 1.0 - 0.5
        img = np.where((cx**2 + cy**2 < 0.07)[:, :, None], b, a)
    elif family == "noise":
        img = a[None, None] * (0.55 + 0.45 * _smooth_noise(rng, 16))[:, :, None]
    else:
        raise ValueError(f"unknown texture family {family!r}")
    return np.clip(np.round(img), 0, 255).astype(np.uint8)
