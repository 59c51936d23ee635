"""The pictures people look at first: prediction grids and per-frame timelines, for any backend.

- **Prediction grid** (in the manner of VPR-methods-evaluation): each row a query beside its top-k
  map images, each map image framed green when it is a correct answer (a true match where the
  dataset gives match sets, else a view of the ground-truth place) and red when not.
- **Timeline**: per sequence, the predicted place (macro node of the top-1) and the true place
  against the frame index — where temporal methods and sequence matching show their worth
  (steady runs of correct frames) and single-image methods their jumps.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from topocli.core.images import read_rgb
from topocli.core.storage import write_bytes_atomic
from topocli.data.model import Dataset
from topocli.eval.runner import BackendRun, SequenceRun

GREEN = (40, 170, 60)
RED = (210, 40, 40)


def is_correct(run: SequenceRun, k: int, micro: int, macro_of: np.ndarray) -> bool:
    """Whether micro node ``micro`` answers frame ``k`` correctly (match set, else place)."""
    matches = run.matches[k] if run.matches else None
    if matches is not None:
        return int(micro) in matches
    return int(macro_of[int(micro)]) == int(run.gt_macro[k])


def _thumb(img: np.ndarray, height: int, colour: tuple[int, int, int] | None) -> np.ndarray:
    scale = height / img.shape[0]
    t = cv2.resize(img, (max(1, round(img.shape[1] * scale)), height), interpolation=cv2.INTER_AREA)
    if colour is not None:
        b = max(3, height // 24)
        t = cv2.copyMakeBorder(t[b:-b, b:-b], b, b, b, b, cv2.BORDER_CONSTANT, value=colour)
    return t


def _captioned(tile: np.ndarray, lines: list[str], colour=(0, 0, 0)) -> np.ndarray:
    """``tile`` above a white strip holding ``lines`` of small text (OpenCV's Hershey font),
    each shrunk to fit the tile's width."""
    font, line_h = cv2.FONT_HERSHEY_SIMPLEX, 14
    strip = np.full((line_h * len(lines) + 4, tile.shape[1], 3), 255, np.uint8)
    for j, text in enumerate(lines):
        scale = 0.36
        (w, _), _ = cv2.getTextSize(text, font, scale, 1)
        if w > tile.shape[1] - 4:
            scale *= (tile.shape[1] - 4) / w
        cv2.putText(strip, text, (2, line_h * (j + 1) - 2), font, scale, colour, 1, cv2.LINE_AA)
    return np.concatenate([tile, strip], axis=0)


def _records(dataset: Dataset, run: SequenceRun):
    (seq,) = [s for s in dataset.sequences() if s.env_id == run.env_id and s.id == run.seq_id] or [
        None
    ]
    if seq is None:
        raise KeyError(f"{run.env_id}/{run.seq_id}")
    return {r.index: r for r in seq.records}


def spread_queries(run: BackendRun, n: int) -> list[tuple[SequenceRun, int]]:
    """``n`` frames (sequence run, index) spread evenly over the run's frames with ground truth."""
    picks = [(s, i) for s in run.sequences for i in range(len(s.frame)) if s.gt_macro[i] >= 0]
    if not picks:
        return []
    return [picks[j] for j in np.linspace(0, len(picks) - 1, min(n, len(picks))).astype(int)]


def prediction_grid(
    dataset: Dataset, run: BackendRun, out: Path, n_queries: int = 8, k: int = 5, height: int = 120
) -> Path | None:
    """A PNG of ``n_queries`` queries (evenly spread over the frames with ground truth) and their
    top-``k`` map images; each query is captioned with its environment, sequence, frame and set,
    each map image with its rank, micro node, score and whether it is a hit (green) or a miss
    (red); None when no frame has ground truth."""
    sel = spread_queries(run, n_queries)
    if not sel:
        return None
    rows, records = [], {}
    for s, i in sel:
        key = (s.env_id, s.seq_id)
        if key not in records:
            records[key] = _records(dataset, s)
        g = dataset.environments[s.env_id].graph
        query = _thumb(read_rgb(records[key][int(s.frame[i])].rgb), height, (255, 255, 255))
        query = _captioned(
            query,
            [f"query {s.env_id}/{s.seq_id}", f"frame {int(s.frame[i])} · set {s.split}"],
        )
        gap = np.full((query.shape[0], height // 6, 3), 255, np.uint8)
        cells = [query, gap]
        for rank, m in enumerate(s.ranking[i][:k], start=1):
            if m < 0:
                break
            ok = is_correct(s, i, int(m), g.macro_of)
            tile = _thumb(read_rgb(g.view_path(int(m))), height, GREEN if ok else RED)
            score = float(s.scores[i][rank - 1])
            tile = _captioned(
                tile,
                [f"rank {rank} · node {int(m)}", f"score {score:.3g} · {'hit' if ok else 'miss'}"],
                GREEN if ok else RED,
            )
            cells.append(tile)
            cells.append(np.full((tile.shape[0], 4, 3), 255, np.uint8))
        rows.append(np.concatenate(cells, axis=1))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 6), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    grid = np.concatenate(rows, axis=0)
    ok, png = cv2.imencode(".png", np.ascontiguousarray(grid[:, :, ::-1]))
    write_bytes_atomic(out, png.tobytes())
    return out


def timeline_plot(run: BackendRun, dataset: Dataset, out: Path, max_sequences: int = 4) -> Path:
    """Predicted vs true place per frame, one panel per sequence (the first ``max_sequences``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seqs = run.sequences[:max_sequences]
    fig, axes = plt.subplots(len(seqs), 1, figsize=(9, 2.2 * len(seqs)), squeeze=False)
    for ax, s in zip(axes[:, 0], seqs, strict=True):
        g = dataset.environments[s.env_id].graph
        pred = g.macro_of[s.ranking[:, 0]]
        known = s.gt_macro >= 0
        hit = np.array([is_correct(s, i, s.ranking[i, 0], g.macro_of) for i in range(len(s.frame))])
        ax.plot(s.frame[known], s.gt_macro[known], color="0.6", lw=2, label="true place")
        ax.scatter(s.frame[hit], pred[hit], s=10, color=np.array(GREEN) / 255, label="correct")
        ax.scatter(s.frame[~hit], pred[~hit], s=10, color=np.array(RED) / 255, label="wrong")
        ax.set_ylabel("macro node")
        ax.set_title(
            f"{run.spec} · {s.env_id}/{s.seq_id} · "
            # a hit is a true match where the data gives match sets, else the true place
            f"{'VPR R@1' if any(m is not None for m in s.matches or []) else 'MNA'} "
            f"{hit[known].mean():.2f}",
            fontsize=9,
        )
    axes[-1, 0].set_xlabel("frame")
    axes[0, 0].legend(loc="upper left", fontsize=7, ncol=3)
    fig.tight_layout()
    tmp = out.with_name(out.name + ".tmp.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(out)
    return out


def write_pictures(
    dataset: Dataset, runs: dict[str, BackendRun], out_dir: Path, n_queries: int, safe_name
) -> dict[str, dict[str, str]]:
    """Grid and timeline of every run under ``out_dir/grids`` and ``out_dir/timelines``;
    returns spec → {"grid", "timeline"} paths relative to ``out_dir``."""
    links: dict[str, dict[str, str]] = {}
    for spec, run in runs.items():
        name = safe_name(spec)
        entry = {}
        if prediction_grid(dataset, run, out_dir / "grids" / f"{name}.png", n_queries):
            entry["grid"] = f"grids/{name}.png"
        timeline_plot(run, dataset, out_dir / "timelines" / f"{name}.png")
        entry["timeline"] = f"timelines/{name}.png"
        links[spec] = entry
    return links


def write_explanations(
    dataset: Dataset, run: BackendRun, backend, out_dir: Path, n: int, safe_name
) -> list[Path]:
    """``backend.explain`` (the frame beside its top-1 map view) for ``n`` frames spread over
    the run, as ``out_dir/ENV-SEQ-FRAME.png``."""
    from topocli.core.images import write_rgb

    written, records = [], {}
    for s, i in spread_queries(run, n):
        key = (s.env_id, s.seq_id)
        if key not in records:
            records[key] = _records(dataset, s)
        graph = dataset.environments[s.env_id].graph
        img = backend.explain(graph, records[key][int(s.frame[i])], int(s.ranking[i][0]))
        name = f"{safe_name(s.env_id)}-{safe_name(s.seq_id)}-{int(s.frame[i]):05d}.png"
        written.append(write_rgb(out_dir / name, img))  # atomic
    return written
