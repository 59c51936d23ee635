"""Posed trajectories: a CSV of poses (with image paths) or a TUM RGB-D ``groundtruth.txt``.

CSV columns: ``x, y, z`` and ``yaw`` (radians) or a quaternion ``qx, qy, qz, qw``; optional ``t``
(or ``timestamp``), ``image`` (or ``rgb``), ``depth``, ``semantics``; image paths are relative to
the CSV's folder. TUM: ``timestamp tx ty tz qx qy qz qw`` per line, ``#`` comments; images come
from ``rgb.txt`` / ``depth.txt`` beside it, associated by nearest timestamp within ``max_dt``.

Yaw from a quaternion is the heading of the camera's forward axis projected on the x-y plane
(z up): body x for CSV poses, the optical z axis for TUM recordings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from topocli.core.errors import InputError


@dataclass(frozen=True)
class PoseRecord:
    t: float
    x: float
    y: float
    z: float
    yaw: float
    rgb: Path | None = None
    depth: Path | None = None
    semantics: Path | None = None

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z])


def quaternion_yaw(qx: float, qy: float, qz: float, qw: float, forward: str = "x") -> float:
    """Heading (radians, atan2 in the x-y plane) of the rotated ``forward`` axis."""
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if n == 0:
        raise ValueError("zero quaternion")
    qx, qy, qz, qw = qx / n, qy / n, qz / n, qw / n
    if forward == "x":  # first column of R
        fx, fy = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy + qw * qz)
    else:  # third column of R (optical axis)
        fx, fy = 2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx)
    return math.atan2(fy, fx)


def _num(row: dict, key: str, where: str) -> float:
    try:
        v = float(row[key])
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{where}: column {key!r} missing or not a number") from None
    if not math.isfinite(v):
        raise InputError(f"{where}: column {key!r} is not finite")
    return v


def _image(base: Path, rel: str | None, where: str) -> Path | None:
    if not rel:
        return None
    p = (base / rel).resolve()
    if not p.is_file():
        raise InputError(f"{where}: image {rel!r} does not exist")
    return p


POSE_COLUMNS = (
    "t", "timestamp", "x", "y", "z", "yaw", "qx", "qy", "qz", "qw",
    "image", "rgb", "depth", "semantics", "gt_micro", "gt_macro",
)  # fmt: skip


def read_pose_csv(path: Path) -> list[PoseRecord]:
    from topocli.core.storage import csv_rows

    names, rows = csv_rows(path, ("x", "y", "z"), POSE_COLUMNS, InputError, "pose CSV")
    cols = set(names)
    has_q = {"qx", "qy", "qz", "qw"} <= cols
    if "yaw" not in cols and not has_q:
        raise InputError(f"{path}: pose CSV needs a yaw column or a quaternion qx, qy, qz, qw")
    out = []
    for k, row in enumerate(rows):
        where = f"{path}:{k + 2}"
        if "yaw" in cols and row.get("yaw", "") != "":
            yaw = _num(row, "yaw", where)
        else:
            q = [_num(row, c, where) for c in ("qx", "qy", "qz", "qw")]
            if not any(q):
                raise InputError(f"{where}: zero quaternion (qx = qy = qz = qw = 0)")
            yaw = quaternion_yaw(*q)
        t_key = "t" if "t" in cols else ("timestamp" if "timestamp" in cols else None)
        out.append(
            PoseRecord(
                t=_num(row, t_key, where) if t_key else float(k),
                x=_num(row, "x", where),
                y=_num(row, "y", where),
                z=_num(row, "z", where),
                yaw=yaw,
                rgb=_image(path.parent, row.get("image") or row.get("rgb"), where),
                depth=_image(path.parent, row.get("depth"), where),
                semantics=_image(path.parent, row.get("semantics"), where),
            )
        )
    return out


def tum_lines(path: Path, ncols: int) -> list[tuple[int, list[str]]]:
    """(line number, fields) of each non-comment line with at least ``ncols`` fields."""
    rows = []
    for k, line in enumerate(path.read_text(encoding="utf-8").splitlines()):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < ncols:
            raise InputError(f"{path}:{k + 1}: expected {ncols} columns, got {len(parts)}")
        rows.append((k + 1, parts))
    return rows


def _tum_number(path: Path, line: int, text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"{path}:{line}: {what} {text!r} is not a number") from None
    if not math.isfinite(v):
        raise InputError(f"{path}:{line}: {what} is not finite")
    return v


def tum_stamps(path: Path, rows: list[tuple[int, list[str]]]) -> np.ndarray:
    """The first field of each row as seconds."""
    return np.array([_tum_number(path, k, parts[0], "timestamp") for k, parts in rows])


_TUM_POSE_FIELDS = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")


def read_tum_poses(path: Path) -> np.ndarray:
    """N × 8 ``timestamp tx ty tz qx qy qz qw`` of a TUM trajectory: every field a finite
    number, no zero quaternion (errors name the line)."""
    rows = tum_lines(path, 8)
    vals = np.array(
        [
            [_tum_number(path, k, v, f) for v, f in zip(parts[:8], _TUM_POSE_FIELDS, strict=True)]
            for k, parts in rows
        ]
    ).reshape(-1, 8)
    for (k, _), v in zip(rows, vals, strict=True):
        if not np.any(v[4:8]):
            raise InputError(f"{path}:{k}: zero quaternion (qx = qy = qz = qw = 0)")
    return vals


def nearest_within(stamps: np.ndarray, t: float, max_dt: float) -> int | None:
    """Index of the entry of ascending ``stamps`` nearest to ``t``, or None if farther than
    ``max_dt``."""
    if len(stamps) == 0:
        return None
    i = int(np.searchsorted(stamps, t))
    best = min((j for j in (i - 1, i) if 0 <= j < len(stamps)), key=lambda j: abs(stamps[j] - t))
    return best if abs(stamps[best] - t) <= max_dt else None


def associate_stamps(times: np.ndarray, list_file: Path, max_dt: float) -> list[Path | None]:
    """Nearest-timestamp association of ``times`` with the entries of a TUM rgb.txt / depth.txt."""
    if not list_file.is_file():
        return [None] * len(times)
    rows = tum_lines(list_file, 2)
    stamps = tum_stamps(list_file, rows)
    order = np.argsort(stamps)
    stamps = stamps[order]
    out: list[Path | None] = []
    for t in times:
        best = nearest_within(stamps, t, max_dt)
        out.append(None if best is None else list_file.parent / rows[order[best]][1][1])
    return out


def read_tum(path: Path, max_dt: float = 0.02) -> list[PoseRecord]:
    vals = read_tum_poses(path)
    rgb = associate_stamps(vals[:, 0], path.parent / "rgb.txt", max_dt)
    depth = associate_stamps(vals[:, 0], path.parent / "depth.txt", max_dt)
    return [
        PoseRecord(
            t=v[0],
            x=v[1],
            y=v[2],
            z=v[3],
            yaw=quaternion_yaw(v[4], v[5], v[6], v[7], forward="z"),
            rgb=r,
            depth=d,
        )
        for v, r, d in zip(vals, rgb, depth, strict=True)
    ]


def read_trajectory(path: str | Path) -> list[PoseRecord]:
    """Read a pose CSV (``.csv``) or a TUM trajectory (anything else, e.g. groundtruth.txt)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: trajectory file not found")
    poses = read_pose_csv(path) if path.suffix.lower() == ".csv" else read_tum(path)
    if len(poses) < 2:
        raise InputError(f"{path}: a trajectory needs at least two poses")
    return poses
