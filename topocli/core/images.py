"""Image io: RGB PNG/JPEG, 16-bit depth PNG in millimetres, semantics PNG of class ids.

Every failure names the file: a missing, unreadable or truncated image is a DatasetError.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from topocli.core.errors import DatasetError
from topocli.core.storage import write_bytes_atomic

DEPTH_SCALE_MM = 1000.0  # depth PNGs store millimetres


def _decode(path: Path, flags: int) -> np.ndarray:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DatasetError(f"{path}: image file not found") from None
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read image ({exc.strerror})") from None
    if _truncated(data):  # OpenCV decodes a cut PNG or JPEG with a warning, as if whole
        raise DatasetError(f"{path}: truncated image (its end marker is missing)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
    if img is None:
        raise DatasetError(f"{path}: unreadable or truncated image")
    return img


def _truncated(data: bytes) -> bool:
    """A PNG without its IEND chunk or a JPEG without its end-of-image marker."""
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return b"IEND" not in data[-32:]
    if data.startswith(b"\xff\xd8"):
        return not data.rstrip(b"\x00\r\n ").endswith(b"\xff\xd9")
    return False


def read_rgb(path: str | Path) -> np.ndarray:
    """H × W × 3 uint8, RGB order (8-bit colour or grey; an alpha channel is dropped)."""
    path = Path(path)
    img = _decode(path, cv2.IMREAD_UNCHANGED)
    if img.dtype != np.uint8:
        raise DatasetError(f"{path}: expected an 8-bit colour image, got {img.dtype} samples")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        img = img[:, :, :3]
    elif img.shape[2] != 3:
        raise DatasetError(f"{path}: expected 1, 3 or 4 channels, got {img.shape[2]}")
    return np.ascontiguousarray(img[:, :, ::-1])


MIN_IMAGE_SIDE = 8  # pixels: a dataset's colour images are at least this wide and high


def read_dataset_rgb(path: str | Path) -> np.ndarray:
    """:func:`read_rgb` for a dataset's frame or view: also refuses images too small to
    describe (under ``MIN_IMAGE_SIDE`` pixels a side)."""
    img = read_rgb(path)
    h, w = img.shape[:2]
    if min(h, w) < MIN_IMAGE_SIDE:
        raise DatasetError(
            f"{path}: image is {w} × {h} pixels, too small to localize "
            f"(at least {MIN_IMAGE_SIDE} × {MIN_IMAGE_SIDE})"
        )
    return img


def read_depth(path: str | Path) -> np.ndarray:
    """H × W float32 metres from a 16-bit PNG of millimetres (0 = no measurement)."""
    path = Path(path)
    img = _decode(path, cv2.IMREAD_UNCHANGED)
    if img.ndim != 2 or img.dtype != np.uint16:
        raise DatasetError(f"{path}: depth must be a single-channel 16-bit PNG of millimetres")
    return img.astype(np.float32) / DEPTH_SCALE_MM


def read_semantics(path: str | Path) -> np.ndarray:
    """H × W int32 class ids from a single-channel 8- or 16-bit PNG."""
    path = Path(path)
    img = _decode(path, cv2.IMREAD_UNCHANGED)
    if img.ndim != 2:
        raise DatasetError(f"{path}: semantics must be a single-channel PNG of class ids")
    return img.astype(np.int32)


def image_sizes(paths: list[Path]) -> dict[tuple[int, int], int]:
    """Every image decodes whole as 8-bit colour (the first that does not is the error); how
    many images have each size (H, W). Backends resize through their input-size policy, so
    a set of several sizes is fine."""
    sizes: dict[tuple[int, int], int] = {}
    for path in paths:
        hw = tuple(int(v) for v in read_dataset_rgb(path).shape[:2])
        sizes[hw] = sizes.get(hw, 0) + 1
    return sizes


def check_image_sizes(paths: list[Path], whose: str) -> tuple[int, int] | None:
    """Every image decodes whole as 8-bit colour and all have one size (H, W), returned; an
    error names the first that does not (``whose``: e.g. "the walk's" → "the walk's others")."""
    size = first = None
    for path in paths:
        hw = read_dataset_rgb(path).shape[:2]
        if size is None:
            size, first = hw, Path(path)
        elif hw != size:
            raise DatasetError(
                f"{path}: image is {hw[1]} × {hw[0]}, {whose} others (from {first.name}) "
                f"{size[1]} × {size[0]}",
                hint="resize them to one size before importing",
            )
    return size


_READERS = {"rgb": read_dataset_rgb, "depth": read_depth, "semantics": read_semantics}


def read_modality(path: str | Path, modality: str) -> np.ndarray:
    return _READERS[modality](path)


def encode_png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover - cv2 fails only on unsupported dtypes
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def write_rgb(path: str | Path, rgb: np.ndarray) -> Path:
    assert rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3
    return write_bytes_atomic(path, encode_png(np.ascontiguousarray(rgb[:, :, ::-1])))


def write_depth(path: str | Path, depth_m: np.ndarray) -> Path:
    mm = np.clip(np.round(np.nan_to_num(depth_m, nan=0.0) * DEPTH_SCALE_MM), 0, 65535)
    return write_bytes_atomic(path, encode_png(mm.astype(np.uint16)))


def write_semantics(path: str | Path, classes: np.ndarray) -> Path:
    assert classes.min(initial=0) >= 0 and classes.max(initial=0) < 65536
    dtype = np.uint8 if classes.max(initial=0) < 256 else np.uint16
    return write_bytes_atomic(path, encode_png(classes.astype(dtype)))


def write_frame_images(
    directory: Path, stem: str, rgb: np.ndarray, depth: np.ndarray, semantics: np.ndarray
) -> dict[str, str]:
    """Write ``stem.png``, ``stem_depth.png`` and ``stem_sem.png``; return paths relative to the
    directory's parent (``images/stem.png`` for a directory named images)."""
    directory = Path(directory)
    write_rgb(directory / f"{stem}.png", rgb)
    write_depth(directory / f"{stem}_depth.png", depth)
    write_semantics(directory / f"{stem}_sem.png", semantics)
    rel = directory.name
    return {
        "rgb": f"{rel}/{stem}.png",
        "depth": f"{rel}/{stem}_depth.png",
        "semantics": f"{rel}/{stem}_sem.png",
    }
