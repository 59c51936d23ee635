"""The native dataset format (docs/dataset-format.md).

::

    dataset.json                       schema topocli.dataset/1
    envs/<env>/graph/graph.json        the environment's TopoGraph and its view images
    envs/<env>/occupancy.npz           optional voxel map
    envs/<env>/sequences/<seq>/frames.csv

frames.csv columns: ``frame,t,x,y,z,yaw,rgb,depth,semantics,gt_micro,gt_macro``; image paths
are relative to the sequence directory and must stay inside the dataset root; empty cells mean
"absent" (no pose, no depth, no ground truth). An optional last column ``gt_matches`` lists every
true match of a frame (space-separated micro ids, as place-recognition benchmarks give a set per
query), ``none`` for a frame known to have no true match, empty where not given.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
from pathlib import Path
from typing import Any

from topocli.core.errors import DatasetError
from topocli.core.storage import csv_rows, read_json, write_json_atomic, write_text_atomic
from topocli.data.model import NO_GT, Dataset, Environment, FrameRecord, FrameTable, Sequence

DATASET_SCHEMA = "topocli.dataset/1"
FRAME_COLUMNS = [
    "frame",
    "t",
    "x",
    "y",
    "z",
    "yaw",
    "rgb",
    "depth",
    "semantics",
    "gt_micro",
    "gt_macro",
]
MATCHES_COLUMN = "gt_matches"
NO_MATCH = "none"
DEFAULT_SET_ORDER = [
    "train",
    "tr-t",
    "tr-a",
    "test",
    "test-ph",
    "test-night",
    "test-season",
    "test-shift",
]


def _inside(
    root: Path, base: Path, rel: str, where: str, dirs: dict[str, Path] | None = None
) -> Path:
    """``base / rel`` resolved (symbolic links followed), refused when it leaves ``root``.

    ``dirs`` (one dict for the paths of one ``base``) keeps each resolved folder: the paths of
    a sequence's frames share a few folders, and a file that is not a link then costs one
    ``lstat`` instead of resolving every component of its path again (a third of the
    simulator's end-of-run check of the demo world's 49,000 paths)."""
    if not isinstance(rel, str) or not rel:
        raise DatasetError(f"{where}: path must be a non-empty string, got {rel!r}")
    if "\x00" in rel:  # the OS refuses it with a ValueError, not an OSError
        raise DatasetError(f"{where}: path {rel!r} contains a NUL character")
    p = Path(rel)
    if p.is_absolute():
        raise DatasetError(f"{where}: path {rel!r} is absolute; paths must be relative")
    folder, _, name = rel.rpartition("/")
    if dirs is not None and name not in ("", ".", ".."):
        real = dirs.get(folder)
        if real is None:
            real = dirs[folder] = _inside(root, base, folder or ".", where)
        full = real / name
        if not full.is_symlink():
            return full
    full = (base / p).resolve()
    try:
        full.relative_to(root.resolve())
    except ValueError:
        raise DatasetError(f"{where}: path {rel!r} escapes the dataset root {root}") from None
    return full


def _float(cell: str, where: str, column: str) -> float | None:
    if cell == "":
        return None
    try:
        val = float(cell)
    except ValueError:
        raise DatasetError(f"{where}: column {column!r} is not a number: {cell!r}") from None
    if not math.isfinite(val):
        raise DatasetError(f"{where}: column {column!r} is not finite: {cell!r}")
    return val


def _int(cell: str, where: str, column: str) -> int:
    if cell == "":
        return NO_GT
    try:
        return int(cell)
    except ValueError:
        raise DatasetError(f"{where}: column {column!r} is not an integer: {cell!r}") from None


def _matches(cell: str, where: str) -> tuple[int, ...] | None:
    cell = cell.strip()
    if cell == "":
        return None
    if cell == NO_MATCH:
        return ()
    try:
        ids = tuple(sorted({int(v) for v in cell.split()}))
    except ValueError:
        raise DatasetError(
            f"{where}: column {MATCHES_COLUMN!r} must be micro ids separated by spaces or "
            f"{NO_MATCH!r}: {cell!r}"
        ) from None
    if any(i < 0 for i in ids):
        raise DatasetError(f"{where}: column {MATCHES_COLUMN!r} has a negative id: {cell!r}")
    return ids


def matches_cell(matches) -> str:
    """The ``gt_matches`` cell of a frame (None: not given; empty: no true match)."""
    if matches is None:
        return ""
    return " ".join(str(int(i)) for i in sorted(set(matches))) or NO_MATCH


def read_frames_csv(path: Path, root: Path, check_files: bool = True) -> FrameTable:
    if not path.is_file():
        raise DatasetError(f"{path}: frames.csv not found")
    _, rows = csv_rows(
        path, ("frame", "t", "rgb"), [*FRAME_COLUMNS, MATCHES_COLUMN], DatasetError, "frames.csv"
    )
    records = []
    dirs: dict[str, Path] = {}  # resolved folders of this sequence's paths (_inside)
    for lineno, row in enumerate(rows, start=2):
        where = f"{path}:{lineno}"
        xyz = [_float(row.get(c, ""), where, c) for c in ("x", "y", "z", "yaw")]
        pose = None if any(v is None for v in xyz) else tuple(xyz)
        paths: dict[str, Path | None] = {}
        for mod in ("rgb", "depth", "semantics"):
            rel = row.get(mod) or ""
            if not rel:
                if mod == "rgb":
                    raise DatasetError(f"{where}: frame has no rgb image")
                paths[mod] = None
                continue
            full = _inside(root, path.parent, rel, where, dirs)
            if check_files and not full.is_file():
                raise DatasetError(f"{where}: {mod} file {rel!r} does not exist")
            paths[mod] = full
        t = _float(row.get("t", ""), where, "t")
        records.append(
            FrameRecord(
                index=_int(row.get("frame", ""), where, "frame"),
                t=0.0 if t is None else t,
                pose=pose,  # type: ignore[arg-type]
                rgb=paths["rgb"],  # type: ignore[arg-type]
                depth=paths["depth"],
                semantics=paths["semantics"],
                gt_micro=_int(row.get("gt_micro", ""), where, "gt_micro"),
                gt_macro=_int(row.get("gt_macro", ""), where, "gt_macro"),
                matches=_matches(row.get(MATCHES_COLUMN) or "", where),
            )
        )
    if not records:
        raise DatasetError(f"{path}: sequence is empty (no frames)")
    for a, b in zip(records, records[1:], strict=False):
        if b.index <= a.index:
            raise DatasetError(
                f"{path}: frame numbers must increase (frame {b.index} follows {a.index})"
            )
    return FrameTable(records)


def load_dataset(path: str | Path, check_files: bool = True) -> Dataset:
    """Load and validate a native dataset directory (or its ``dataset.json``)."""
    path = Path(path)
    dfile = path if path.suffix == ".json" else path / "dataset.json"
    if not dfile.is_file():
        raise DatasetError(
            f"{dfile}: dataset.json not found",
            hint="generate one with `topocli simulate` or convert yours with `topocli import`",
        )
    root = dfile.parent
    doc = read_json(dfile, DatasetError, "dataset.json")
    if not isinstance(doc, dict) or doc.get("schema") != DATASET_SCHEMA:
        got = doc.get("schema") if isinstance(doc, dict) else None
        raise DatasetError(f"{dfile}: unsupported schema {got!r} (expected {DATASET_SCHEMA!r})")
    envs_doc = doc.get("environments")
    if not isinstance(envs_doc, list) or not envs_doc:
        raise DatasetError(f"{dfile}: 'environments' must be a non-empty list")
    envs: dict[str, Environment] = {}
    seq_dirs: dict[Path, str] = {}
    used_sets: dict[str, str] = {}
    declared_sets = doc.get("sets")
    if declared_sets is not None:
        if not isinstance(declared_sets, list) or not all(
            isinstance(x, str) and x for x in declared_sets
        ):
            raise DatasetError(f"{dfile}: sets must be a list of set names, got {declared_sets!r}")
        twice = sorted({x for x in declared_sets if declared_sets.count(x) > 1})
        if twice:
            raise DatasetError(f"{dfile}: set {twice[0]!r} is listed twice in sets")
    for k, e in enumerate(envs_doc):
        where = f"{dfile}: environments[{k}]"
        if not isinstance(e, dict) or not isinstance(e.get("id"), str):
            raise DatasetError(f"{where} must be an object with a string 'id'")
        env_id = e["id"]
        if env_id in envs:
            raise DatasetError(f"{dfile}: duplicate environment id {env_id!r}")
        graph_dir = _inside(root, root, e.get("graph", f"envs/{env_id}/graph"), where)
        occ = e.get("occupancy")
        env = Environment(
            id=env_id,
            graph_dir=graph_dir,
            occupancy_path=_inside(root, root, occ, where) if occ else None,
        )
        seq_ids = set()
        seqs_doc = e.get("sequences", [])
        if not isinstance(seqs_doc, list):
            raise DatasetError(f"{where}.sequences must be a list, got {type(seqs_doc).__name__}")
        for j, s in enumerate(seqs_doc):
            swhere = f"{where}.sequences[{j}]"
            if not isinstance(s, dict) or not isinstance(s.get("id"), str):
                raise DatasetError(f"{swhere} must be an object with a string 'id'")
            if s["id"] in seq_ids:
                raise DatasetError(f"{swhere}: duplicate sequence id {s['id']!r} in {env_id}")
            seq_ids.add(s["id"])
            split = s.get("set", "test")
            if not isinstance(split, str) or not split:
                raise DatasetError(f"{swhere}: set must be a set name (string), got {split!r}")
            sdir = _inside(root, root, s.get("path", f"envs/{env_id}/sequences/{s['id']}"), swhere)
            if sdir in seq_dirs:
                raise DatasetError(
                    f"{swhere}: path {s.get('path')!r} is also sequence {seq_dirs[sdir]}'s"
                )
            seq_dirs[sdir] = f"{env_id}/{s['id']}"
            records = read_frames_csv(sdir / "frames.csv", root, check_files=check_files)
            declared = s.get("frames")
            if declared is not None and (
                not isinstance(declared, int) or isinstance(declared, bool) or declared < 0
            ):
                raise DatasetError(f"{swhere}: frames must be a frame count, got {declared!r}")
            if declared is not None and declared != len(records):
                raise DatasetError(
                    f"{swhere}: declares {declared} frames, but {sdir / 'frames.csv'} has "
                    f"{len(records)}"
                )
            other = used_sets.setdefault(split.lower(), split)
            if other != split:  # sets are typed back case-insensitively: these would clash
                raise DatasetError(
                    f"{swhere}: set {split!r} differs from set {other!r} only in case"
                )
            env.sequences.append(
                Sequence(
                    id=s["id"],
                    env_id=env_id,
                    split=split,
                    records=records,
                    root=sdir,
                )
            )
        envs[env_id] = env
    radius = doc.get("recall_radius_m", 1.0)
    if radius is not None and (
        not isinstance(radius, int | float) or isinstance(radius, bool) or not radius > 0
    ):
        raise DatasetError(
            f"{dfile}: recall_radius_m must be a positive number (or null: no positions)"
        )
    order = doc.get("sets") or DEFAULT_SET_ORDER
    if not isinstance(order, list) or not all(isinstance(x, str) for x in order):
        raise DatasetError(f"{dfile}: sets must be a list of set names, got {order!r}")

    for field_name in ("ground_truth", "meta"):
        if not isinstance(doc.get(field_name, {}), dict):
            raise DatasetError(f"{dfile}: {field_name} must be an object")

    ds = Dataset(
        root=root,
        name=str(doc.get("name", root.name)),
        environments=envs,
        recall_radius_m=None if radius is None else float(radius),
        ground_truth=dict(doc.get("ground_truth", {})),
        meta=dict(doc.get("meta", {})),
        set_order=[str(s) for s in order],
    )
    if check_files:
        for env in envs.values():
            _check_matches(env, env.graph.n_micro)  # also validates every graph at load time
    return ds


def _check_matches(env: Environment, n_micro: int) -> None:
    """Ground truth against the graph: ids in range, gt_micro inside gt_macro, match sets."""
    macro_of = env.graph.macro_of
    n_macro = env.graph.n_macro
    for seq in env.sequences:
        where = seq.root / "frames.csv" if seq.root else seq.id
        for k, r in enumerate(seq.records):
            if r.gt_micro != NO_GT and not 0 <= r.gt_micro < n_micro:
                raise DatasetError(
                    f"{where}:{k + 2}: gt_micro {r.gt_micro} is past the graph's {n_micro} micro nodes"
                )
            if r.gt_macro != NO_GT and not 0 <= r.gt_macro < n_macro:
                raise DatasetError(
                    f"{where}:{k + 2}: gt_macro {r.gt_macro} is past the graph's {n_macro} macro nodes"
                )
            if r.gt_micro != NO_GT and r.gt_macro != NO_GT and macro_of[r.gt_micro] != r.gt_macro:
                raise DatasetError(
                    f"{where}:{k + 2}: gt_micro {r.gt_micro} belongs to macro node "
                    f"{int(macro_of[r.gt_micro])}, not to gt_macro {r.gt_macro}"
                )
            if r.matches is None:
                continue
            if r.matches and r.matches[-1] >= n_micro:
                raise DatasetError(
                    f"{where}:{k + 2}: {MATCHES_COLUMN} names micro node {r.matches[-1]}, past "
                    f"the end of the graph ({n_micro} micro nodes)"
                )
            if not r.matches and r.gt_macro != NO_GT:
                raise DatasetError(
                    f"{where}:{k + 2}: {MATCHES_COLUMN} says no true match, but gt_macro is set"
                )
            if r.matches and r.gt_micro != NO_GT and r.gt_micro not in r.matches:
                raise DatasetError(
                    f"{where}:{k + 2}: gt_micro {r.gt_micro} is not among its {MATCHES_COLUMN}"
                )


def dataset_fingerprint(path: str | Path) -> str:
    """SHA-256 over dataset.json, every graph.json and every frames.csv (not the images)."""
    root = Path(path)
    h = hashlib.sha256()
    for f in sorted(
        [
            root / "dataset.json",
            *root.glob("envs/*/graph/graph.json"),
            *root.glob("envs/*/sequences/*/frames.csv"),
        ]
    ):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


class DatasetWriter:
    """Builds a native dataset directory: call the ``add_*`` methods, then :meth:`finish`.

    Writers put image files where :meth:`env_dir` / :meth:`sequence_dir` say, then register the
    graph and sequences here; ``finish`` writes dataset.json last so a dataset without it is
    recognisably incomplete. Use inside :func:`topocli.core.storage.atomic_directory`.
    """

    def __init__(
        self, root: str | Path, name: str, recall_radius_m: float | None = 1.0, **meta: Any
    ):
        self.root = Path(root)
        self.doc: dict[str, Any] = {
            "schema": DATASET_SCHEMA,
            "name": name,
            # null for data without positions: no metric recall to give a radius to
            "recall_radius_m": None if recall_radius_m is None else float(recall_radius_m),
            "ground_truth": {"policy": "nearest-node", "unmatched": "excluded"},
            "sets": list(DEFAULT_SET_ORDER),
            "meta": dict(meta),
            "environments": [],
        }
        self._envs: dict[str, dict] = {}

    def env_dir(self, env_id: str) -> Path:
        return self.root / "envs" / env_id

    def sequence_dir(self, env_id: str, seq_id: str) -> Path:
        return self.env_dir(env_id) / "sequences" / seq_id

    def add_environment(self, env_id: str, has_occupancy: bool = False, **extra: Any) -> None:
        entry: dict[str, Any] = {"id": env_id, "graph": f"envs/{env_id}/graph", "sequences": []}
        if has_occupancy:
            entry["occupancy"] = f"envs/{env_id}/occupancy.npz"
        entry.update(extra)
        self._envs[env_id] = entry
        self.doc["environments"].append(entry)

    def add_sequence(
        self, env_id: str, seq_id: str, split: str, rows: list[dict[str, Any]]
    ) -> None:
        """``rows``: dicts with FRAME_COLUMNS keys (paths relative to the sequence dir)."""
        sdir = self.sequence_dir(env_id, seq_id)
        sdir.mkdir(parents=True, exist_ok=True)
        buf = io.StringIO()
        with_matches = any(r.get(MATCHES_COLUMN) is not None for r in rows)
        cols = FRAME_COLUMNS + ([MATCHES_COLUMN] if with_matches else [])
        w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
        w.writeheader()
        for row in rows:
            cells = {k: _cell(row.get(k)) for k in FRAME_COLUMNS}
            if with_matches:
                cells[MATCHES_COLUMN] = matches_cell(row.get(MATCHES_COLUMN))
            w.writerow(cells)
        write_text_atomic(sdir / "frames.csv", buf.getvalue())
        self._envs[env_id]["sequences"].append(
            {
                "id": seq_id,
                "set": split,
                "path": f"envs/{env_id}/sequences/{seq_id}",
                "frames": len(rows),
            }
        )

    def finish(self, **counts: Any) -> Path:
        per_set: dict[str, dict[str, int]] = {}
        for e in self.doc["environments"]:
            for s in e["sequences"]:
                c = per_set.setdefault(s["set"], {"environments": 0, "sequences": 0, "frames": 0})
                c["sequences"] += 1
                c["frames"] += s["frames"]
        for name, c in per_set.items():
            c["environments"] = sum(
                any(s["set"] == name for s in e["sequences"]) for e in self.doc["environments"]
            )
        self.doc["counts"] = {"per_set": per_set, **counts}
        return write_json_atomic(self.root / "dataset.json", self.doc)


def frame_row(
    k: int, pose, files: dict[str, str], gt_micro: int, gt_macro: int, dt: float = 0.1
) -> dict[str, Any]:
    """One frames.csv row of a simulated frame ``k`` taken every ``dt`` seconds at ``pose``."""
    x, y, z, yaw = pose
    return {
        "frame": k,
        "t": k * dt,
        "x": x,
        "y": y,
        "z": z,
        "yaw": yaw,
        **files,
        "gt_micro": gt_micro,
        "gt_macro": gt_macro,
    }


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6f}"
    return str(v)
