"""How well the lazy teacher (``topocli markers label``) reproduces the true places of a walk.

On a dataset simulated with ``--markers`` (one marker per room, its room in scene.json), every
flight of the chosen sets is labelled by the last marker seen, the label's room compared with
the room the camera is in (its pose inside scene.json's room rectangles), and the markers read
in each frame checked against the scene's marker ids (a wrong id is a false read).

    python benchmarks/marker_labels.py data/markers --sets test,tr-a [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from topocli.data.native import load_dataset
from topocli.markers.detect import DetectorConfig
from topocli.markers.label import label_walk


def room_of(x: float, y: float, rooms) -> int | None:
    for k, (x0, y0, x1, y1) in enumerate(rooms):
        if x0 <= x <= x1 and y0 <= y <= y1:
            return k
    return None  # in a doorway


def measure(dataset: Path, sets: list[str], fov_deg: float = 90.0, rescan_every: int = 20) -> dict:
    ds = load_dataset(dataset)
    cfg = DetectorConfig(fov_deg=fov_deg, rescan_every=rescan_every)
    totals = dict(
        frames=0,
        labelled=0,
        agree=0,
        in_view=0,
        in_view_rooms=0,
        in_view_agree=0,
        reads=0,
        false_reads=0,
    )
    per_seq = []
    t0 = time.perf_counter()
    for seq in ds.sequences(sets):
        scene = json.loads((ds.env_of(seq).graph_dir.parent / "scene.json").read_text())
        if not scene.get("markers"):
            raise SystemExit(f"{dataset}: environment {seq.env_id} has no markers (--markers)")
        room_of_id = {m["id"]: m["room"] for m in scene["markers"]}
        frames = (
            (str(r.rgb), seq.frame(k, frozenset({"rgb"})).rgb, r.rgb)
            for k, r in enumerate(seq.records)
        )
        rows = label_walk(frames, cfg)
        agree = labelled = 0
        for rec, row in zip(seq.records, rows, strict=True):
            totals["reads"] += len(row.seen)
            totals["false_reads"] += sum(1 for i in row.seen if i not in room_of_id)
            totals["in_view"] += bool(row.seen)
            if row.label is None or rec.pose is None:
                continue
            truth = room_of(rec.pose[0], rec.pose[1], scene["rooms"])
            if truth is None:
                continue
            if row.seen:  # a marker in view: is the nearest one in the camera's room?
                totals["in_view_rooms"] += 1
                totals["in_view_agree"] += room_of_id.get(row.nearest) == truth
            labelled += 1
            agree += room_of_id.get(row.label) == truth
        totals["frames"] += len(rows)
        totals["labelled"] += labelled
        totals["agree"] += agree
        per_seq.append(
            {
                "sequence": seq.id,
                "frames": len(rows),
                "labelled": labelled,
                "agreement": agree / labelled if labelled else None,
            }
        )
    t = totals
    return {
        "dataset": str(dataset),
        "rescan_every": rescan_every,
        "sets": sets,
        **t,
        "agreement": t["agree"] / t["labelled"] if t["labelled"] else None,
        "coverage": t["labelled"] / t["frames"] if t["frames"] else None,
        "in_view_agreement": t["in_view_agree"] / t["in_view_rooms"]
        if t["in_view_rooms"]
        else None,
        "false_read_rate": t["false_reads"] / t["reads"] if t["reads"] else 0.0,
        "seconds": round(time.perf_counter() - t0, 1),
        "sequences": per_seq,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--sets", default="test")
    ap.add_argument("--fov", type=float, default=90.0)
    ap.add_argument("--rescan-every", type=int, default=20)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    res = measure(a.dataset, a.sets.split(","), a.fov, a.rescan_every)
    print(
        f"{res['frames']} frames, {res['labelled']} labelled in a room "
        f"(coverage {res['coverage']:.2f}), agreement with the true room {res['agreement']:.3f}; "
        f"{res['in_view']} frames with a marker read (its room the camera's in "
        f"{res['in_view_agreement'] or 0:.3f}), {res['false_reads']} false reads of "
        f"{res['reads']} ({res['seconds']} s)"
    )
    if a.json:
        a.json.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
