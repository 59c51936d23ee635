"""Occupancy voxel maps (``occupancy.npz``): a boolean array in (z, y, x) order, the voxel edge
``voxel_size`` in metres and the world position ``origin`` [x, y, z] of voxel (0, 0, 0)'s corner.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from topocli.core.errors import InputError


@dataclass
class Occupancy:
    occupied: np.ndarray  # bool, (z, y, x)
    voxel_size: float
    origin: np.ndarray  # (3,) x, y, z

    @property
    def extent_xy(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) in metres."""
        nz, ny, nx = self.occupied.shape
        x0, y0 = float(self.origin[0]), float(self.origin[1])
        return x0, x0 + nx * self.voxel_size, y0, y0 + ny * self.voxel_size

    def union(self, other: Occupancy) -> Occupancy:
        """Voxels occupied in either grid (same grid geometry required)."""
        if (
            other.occupied.shape != self.occupied.shape
            or other.voxel_size != self.voxel_size
            or not np.allclose(other.origin, self.origin)
        ):
            raise ValueError("occupancy grids differ in shape, voxel size or origin")
        return Occupancy(self.occupied | other.occupied, self.voxel_size, self.origin)

    def save(self, path: str | Path) -> Path:
        import io

        from topocli.core.storage import write_bytes_atomic

        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            occupancy=self.occupied.astype(bool),
            voxel_size=np.float64(self.voxel_size),
            origin=np.asarray(self.origin, dtype=np.float64),
        )
        return write_bytes_atomic(path, buf.getvalue())


def load_occupancy(path: str | Path) -> Occupancy:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: occupancy file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = {"occupancy", "voxel_size", "origin"} - set(z.files)
            if missing:
                raise InputError(f"{path}: occupancy file lacks {sorted(missing)}")
            occ = z["occupancy"]
            vs = float(z["voxel_size"])
            origin = np.asarray(z["origin"], dtype=np.float64)
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, TypeError) as exc:
        why = str(exc) or type(exc).__name__
        if path.stat().st_size == 0:
            why = "the file is empty"
        elif not zipfile.is_zipfile(path):
            why = "not a zip archive"
        raise InputError(f"{path}: not a readable .npz occupancy file ({why})") from None
    if occ.dtype != bool and not (
        np.issubdtype(occ.dtype, np.integer) and occ.size and np.isin(occ, (0, 1)).all()
    ):
        raise InputError(
            f"{path}: occupancy must be booleans (or 0/1 integers), got {occ.dtype} values"
        )
    if occ.ndim != 3:
        raise InputError(f"{path}: occupancy must be a 3D (z, y, x) array, got shape {occ.shape}")
    if not (np.isfinite(vs) and vs > 0):
        raise InputError(f"{path}: voxel_size must be a positive number")
    if origin.shape != (3,):
        raise InputError(f"{path}: origin must be [x, y, z]")
    return Occupancy(occ.astype(bool), vs, origin)
