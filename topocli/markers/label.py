"""The "lazy teacher" of the thesis (ch. 5, §7.1): a recorded walk labelled frame by frame with
the id of the last marker seen, so that a video of the environment becomes a labelled data
set for the place classifiers.

A walk is a folder of images (natural name order: ``2.jpg`` before ``10.jpg``), a topocli
sequence folder (its ``frames.csv`` gives the order and the RGB images), or a video file
(OpenCV). Of several markers in one frame the nearest labels it. Frames before the first
marker have no label. The output folder holds ``labels.csv`` (frame, source, label, markers
seen, distance of the nearest) and one sub-folder per label with its frames (the layout image
classifiers read), written to a temporary folder and renamed when complete.
"""

from __future__ import annotations

import csv
import io
import re
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from topocli.core.errors import InputError
from topocli.markers.detect import DetectorConfig, MarkerTracker

IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"})
VIDEO_SUFFIXES = frozenset({".mp4", ".avi", ".mov", ".mkv", ".webm", ".mpg", ".mpeg"})
LABELS_SCHEMA = "topocli.marker_labels/1"


@dataclass
class LabelledFrame:
    index: int
    source: str  # image path, or "video:<frame number>"
    label: int | None  # id of the last marker seen; None before the first
    seen: tuple[int, ...]  # ids found in this frame
    distance: float | None  # metres to the nearest marker in this frame
    nearest: int | None = None  # id of the nearest marker in this frame


def _natural_key(path: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def walk_frames(source: Path) -> Iterator[tuple[str, np.ndarray, Path | None]]:
    """(name, RGB image, file or None) of each frame of a walk, in order."""
    from topocli.core.images import read_rgb

    source = Path(source)
    if source.is_dir():
        if (source / "frames.csv").exists():
            from topocli.data.native import read_frames_csv

            paths = [r.rgb for r in read_frames_csv(source / "frames.csv", source)]
        else:
            paths = sorted(
                (p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
                key=_natural_key,
            )
        if not paths:
            raise InputError(f"{source}: no images (png, jpg, bmp, tif) in this folder")
        for p in paths:
            yield str(p), read_rgb(p), p
        return
    if not source.exists():
        raise InputError(f"{source}: not found")
    if source.suffix.lower() not in VIDEO_SUFFIXES:
        raise InputError(
            f"{source}: neither a folder of images nor a video "
            f"({', '.join(sorted(VIDEO_SUFFIXES))})"
        )
    import cv2

    cap = cv2.VideoCapture(str(source))
    if not cap.isOpened():
        raise InputError(f"{source}: OpenCV cannot open this video")
    k = 0
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            yield f"video:{k}", np.ascontiguousarray(bgr[:, :, ::-1]), None
            k += 1
    finally:
        cap.release()
    if k == 0:
        raise InputError(f"{source}: no frames could be decoded")


def label_walk(frames, config: DetectorConfig | None = None, keep=None) -> list[LabelledFrame]:
    """Label each frame of ``frames`` ((name, rgb, path) as :func:`walk_frames` yields) with the
    last marker seen; ``keep(k, name, rgb, path, label)`` is called on each frame (to copy it)."""
    tracker = MarkerTracker(config or DetectorConfig())
    rows, last = [], None
    for k, (name, rgb, path) in enumerate(frames):
        found = tracker(rgb)
        nearest = min(found, key=lambda d: d.distance) if found else None
        if nearest is not None:
            last = nearest.id
        rows.append(
            LabelledFrame(
                k,
                name,
                last,
                tuple(d.id for d in found),
                nearest.distance if nearest else None,
                nearest.id if nearest else None,
            )
        )
        if keep is not None:
            keep(k, name, rgb, path, last)
    return rows


def labels_csv(rows: list[LabelledFrame]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", "source", "label", "seen", "distance_m"])
    for r in rows:
        w.writerow(
            [
                r.index,
                r.source,
                "" if r.label is None else r.label,
                " ".join(str(i) for i in r.seen),
                "" if r.distance is None else f"{r.distance:.3f}",
            ]
        )
    return buf.getvalue()


def write_labelled_walk(
    source: Path, out: Path, config: DetectorConfig | None = None, overwrite: bool = False
) -> list[LabelledFrame]:
    """Label the walk at ``source`` and write ``out`` (labels.csv + one folder per label)."""
    from topocli.core.images import write_rgb
    from topocli.core.storage import atomic_directory, write_json_atomic

    with atomic_directory(
        out, overwrite=overwrite, reading=(Path(source),), command="markers label"
    ) as tmp:

        def keep(k, name, rgb, path, label):
            if label is None:
                return
            folder = tmp / str(label)
            folder.mkdir(exist_ok=True)
            if path is not None and path.suffix.lower() in (".png", ".jpg", ".jpeg"):
                shutil.copyfile(path, folder / f"{k:06d}{path.suffix.lower()}")
            else:
                write_rgb(folder / f"{k:06d}.png", rgb)

        rows = label_walk(walk_frames(source), config, keep)
        (tmp / "labels.csv").write_text(labels_csv(rows), encoding="utf-8")
        labelled = [r for r in rows if r.label is not None]
        write_json_atomic(
            tmp / "labels.json",
            {
                "schema": LABELS_SCHEMA,
                "source": str(Path(source).resolve()),
                "frames": len(rows),
                "labelled": len(labelled),
                "frames_with_markers": sum(1 for r in rows if r.seen),
                "labels": sorted({r.label for r in labelled}),
            },
        )
    return rows
