"""The on-disk feature cache (docs/architecture.md, 'The feature cache'): backbone outputs
computed once per (dataset, backbone, weights, layers, image size) and reused by every backend
and every ``compare`` run.

Layout under the dataset: ``.topocli-cache/features/<key>/`` with ``spec.json`` and shards
``part-NNNNN.safetensors`` + ``part-NNNNN.json`` (the image paths, relative to the dataset, and
their fingerprints: size and modification time). A shard's index is written, atomically, only
after its array file, so an interrupted run leaves nothing that a reader would trust; re-running
computes only what is missing. Entries whose image changed (new fingerprint) are recomputed.
Storage is float16 unless ``dtype="float32"`` (the loss is measured in docs/features.md).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from topocli.core.storage import write_json_atomic, write_with_atomic
from topocli.features.extract import FeatureExtractor

CACHE_DIR = ".topocli-cache/features"
SHARD = 2048  # images per shard; TOPOCLI_CACHE_SHARD sets another (an interruption loses one)


def shard_size() -> int:
    try:
        return max(int(os.environ.get("TOPOCLI_CACHE_SHARD", SHARD)), 1)
    except ValueError:
        return SHARD


def image_fingerprint(path: Path) -> str:
    st = path.stat()
    return f"{st.st_size}:{st.st_mtime_ns}"


def _ascending(x: np.ndarray) -> bool:
    return bool(np.all(np.diff(x) == 1))


class FeatureCache:
    """Features of a dataset's images for one :class:`FeatureSpec`."""

    def __init__(
        self, dataset_root: str | Path, extractor: FeatureExtractor, dtype: str = "float16"
    ):
        self.root = Path(dataset_root)
        self.extractor = extractor
        self.dtype = dtype
        key_doc = {**extractor.spec.as_dict(), "weights_id": extractor.weights_id, "dtype": dtype}
        precision = getattr(extractor, "precision", "fp32")
        if precision != "fp32":  # fp32 keys as before mixed precision existed
            key_doc["precision"] = precision
        self.key = hashlib.sha256(json.dumps(key_doc, sort_keys=True).encode()).hexdigest()[:16]
        self.dir = self.root / CACHE_DIR / f"{extractor.spec.backbone}-{self.key}"
        self.key_doc = key_doc
        self._index: dict[str, tuple[int, int, str]] | None = None
        self._arrays: dict[int, np.ndarray] = {}
        self.computed = 0
        self.reused = 0

    def _shards(self) -> list[int]:
        return sorted(int(p.stem.split("-")[1]) for p in self.dir.glob("part-*.json"))

    @property
    def index(self) -> dict[str, tuple[int, int, str]]:
        """relative path → (shard, row, fingerprint), newest shard wins."""
        if self._index is None:
            self._index = {}
            for s in self._shards():
                if not (self.dir / f"part-{s:05d}.safetensors").is_file():
                    continue
                entries = json.loads((self.dir / f"part-{s:05d}.json").read_text())
                for row, (rel, fp) in enumerate(entries):
                    self._index[rel] = (s, row, fp)
        return self._index

    def _shard(self, s: int) -> np.ndarray | None:
        """A shard's array, or None when its file is damaged (its entries are then recomputed)."""
        if s not in self._arrays:
            from safetensors import SafetensorError
            from safetensors.numpy import load_file

            try:
                self._arrays[s] = load_file(str(self.dir / f"part-{s:05d}.safetensors"))["features"]
            except (SafetensorError, OSError, KeyError):
                self._arrays[s] = None
        return self._arrays[s]

    def _reserve_shard(self) -> int:
        """A shard number no other writer uses: one past every shard and reservation on disk,
        claimed by creating ``part-NNNNN.reserved`` exclusively. Two caches of one dataset (two
        backends sharing a feature spec in one run, or two topocli processes) used to number
        their shards each from its own first look at the directory and overwrote each other's
        shards, so a later reader got another image's features."""
        taken = [
            int(m.group(1))
            for p in self.dir.glob("part-*")
            if (m := re.match(r"part-(\d+)\.", p.name))
        ]
        s = max(taken, default=-1) + 1
        while True:
            try:
                fd = os.open(self.dir / f"part-{s:05d}.reserved", os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                s += 1
                continue
            os.close(fd)
            if (self.dir / f"part-{s:05d}.json").exists():  # written between glob and claim
                (self.dir / f"part-{s:05d}.reserved").unlink(missing_ok=True)
                s += 1
                continue
            return s

    def _write_shard(self, rels: list[str], fps: list[str], feats: np.ndarray) -> None:
        from safetensors.numpy import save_file

        self.dir.mkdir(parents=True, exist_ok=True)
        if not (self.dir / "spec.json").is_file():
            write_json_atomic(self.dir / "spec.json", self.key_doc)
        s = self._reserve_shard()
        stored = np.ascontiguousarray(feats, dtype=self.dtype)
        write_with_atomic(
            self.dir / f"part-{s:05d}.safetensors",
            lambda tmp: save_file({"features": stored}, str(tmp)),
            fsync=False,
        )
        write_json_atomic(
            self.dir / f"part-{s:05d}.json", [[r, f] for r, f in zip(rels, fps, strict=True)]
        )
        (self.dir / f"part-{s:05d}.reserved").unlink(missing_ok=True)
        self._arrays[s] = stored
        for row, (r, f) in enumerate(zip(rels, fps, strict=True)):
            self.index[r] = (s, row, f)

    def get(
        self, paths: Sequence[Path], on_image: Callable[[int], None] | None = None
    ) -> np.ndarray:
        """Features (N × D float32) of ``paths``, computing and storing whatever is missing."""
        return self._gather(self.ensure(paths, on_image))

    def ensure(
        self, paths: Sequence[Path], on_image: Callable[[int], None] | None = None
    ) -> list[str]:
        """Compute and store the features of ``paths`` that are missing or stale, without reading
        them back (``topocli features extract``); returns the cache keys of ``paths``."""
        paths = [Path(p) for p in paths]
        root = self.root.resolve()
        rels = [str(p.resolve().relative_to(root)) for p in paths]
        fps = [image_fingerprint(p) for p in paths]
        index = self.index
        for r in rels:  # entries of a damaged shard count as missing
            if r in index and self._shard(index[r][0]) is None:
                del index[r]
        first: dict[str, int] = {}  # one computation per distinct image, in request order
        for k, r in enumerate(rels):
            first.setdefault(r, k)
        missing = [k for r, k in first.items() if index.get(r, (0, 0, ""))[2] != fps[k]]
        if on_image:
            on_image(len(paths) - len(missing))
        size = shard_size()
        for start in range(0, len(missing), size):
            chunk = missing[start : start + size]
            feats = self.extractor.extract(
                [paths[k] for k in chunk], on_batch=on_image, dtype=self.dtype
            )
            self._write_shard([rels[k] for k in chunk], [fps[k] for k in chunk], feats)
        self.computed += len(missing)
        self.reused += len(paths) - len(missing)
        return rels

    def dim(self, rels: list[str]) -> int:
        return self._shard(self.index[rels[0]][0]).shape[1] if rels else 0

    def _gather(self, rels: list[str]) -> np.ndarray:
        rows = np.array([self.index[r][:2] for r in rels], dtype=np.int64).reshape(-1, 2)
        out = np.empty((len(rels), self.dim(rels)), dtype=np.float32)
        out_t = torch.from_numpy(out)
        for s in np.unique(rows[:, 0]):  # one gather per shard; torch converts fp16 4× faster
            at = np.flatnonzero(rows[:, 0] == s)
            src = torch.from_numpy(self._shard(int(s)))
            i0, a0, n = int(rows[at[0], 1]), int(at[0]), len(at)
            if at[-1] - a0 == n - 1 and rows[at[-1], 1] - i0 == n - 1 and _ascending(rows[at, 1]):
                out_t[a0 : a0 + n].copy_(src[i0 : i0 + n])  # a contiguous run: one pass
            else:
                out_t[torch.from_numpy(at)] = src[torch.from_numpy(rows[at, 1])].float()
        return out
