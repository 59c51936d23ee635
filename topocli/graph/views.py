"""Choosing the micro-node views of a place from the frames of a walk.

Frames near a place are binned by heading into ``views`` bins centred on yaw 2πk/views; each
non-empty bin contributes the frame nearest the place (earliest on ties). The view keeps the
frame's own yaw, and its images are copied into the graph directory.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np

from topocli.graph.model import MicroNode
from topocli.graph.poses import PoseRecord


def heading_bin(yaw: float, views: int) -> int:
    return (
        int(math.floor(((yaw % (2 * math.pi)) + math.pi / views) / (2 * math.pi / views))) % views
    )


def select_views(
    place: np.ndarray, candidates: list[int], poses: list[PoseRecord], views: int
) -> list[int]:
    """Frame indices, one per occupied heading bin, ordered by bin."""
    best: dict[int, tuple[float, int]] = {}
    for k in candidates:
        d = float(np.linalg.norm(poses[k].position - place))
        b = heading_bin(poses[k].yaw, views)
        if b not in best or (d, k) < best[b]:
            best[b] = (d, k)
    return [best[b][1] for b in sorted(best)]


def copy_view_files(pose: PoseRecord, graph_dir: Path | None, stem: str) -> dict[str, str | None]:
    """Copy a frame's images into ``graph_dir/images`` as ``stem[_depth|_sem].ext``."""
    out: dict[str, str | None] = {"image": None, "depth": None, "semantics": None}
    if graph_dir is None:
        return out
    for key, src, suffix in (
        ("image", pose.rgb, ""),
        ("depth", pose.depth, "_depth"),
        ("semantics", pose.semantics, "_sem"),
    ):
        if src is None:
            continue
        rel = f"images/{stem}{suffix}{src.suffix.lower()}"
        (graph_dir / "images").mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, graph_dir / rel)
        out[key] = rel
    return out


def make_views(
    macro: int,
    frame_ids: list[int],
    poses: list[PoseRecord],
    graph_dir: Path | None,
    first_micro: int,
) -> list[MicroNode]:
    views = []
    for j, k in enumerate(frame_ids):
        files = copy_view_files(poses[k], graph_dir, f"{macro:03d}_{j}")
        views.append(
            MicroNode(
                id=first_micro + j,
                macro=macro,
                yaw=float(poses[k].yaw),
                image=files["image"],
                depth=files["depth"],
                semantics=files["semantics"],
            )
        )
    return views
