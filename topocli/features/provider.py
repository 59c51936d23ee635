"""Features for backends: cached where an image has a file inside a dataset, computed otherwise.

Backends never read files themselves: they ask a :class:`FeatureProvider` for the features of a
graph's micro-node images or of a frame. Images that live inside a dataset directory (one with a
``dataset.json`` above them) go through that dataset's :class:`FeatureCache`, so every backend
and every ``compare`` run shares one extraction; anything else (live frames, ``topocli bench``) is
computed on the spot.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from topocli.features.backbones import Backbone
from topocli.features.cache import FeatureCache
from topocli.features.extract import FeatureExtractor, FeatureSpec


@functools.lru_cache(maxsize=256)
def dataset_root_of(directory: Path) -> Path | None:
    for d in (directory, *directory.parents):
        if (d / "dataset.json").is_file():
            return d
    return None


class FeatureProvider:
    def __init__(
        self,
        spec: FeatureSpec,
        batch_size: int = 32,
        use_cache: bool = True,
        device: str = "cpu",
        precision: str = "fp32",
        backbone: Backbone | None = None,
    ):
        self.extractor = FeatureExtractor(
            spec, batch_size=batch_size, backbone=backbone, device=device, precision=precision
        )
        self.use_cache = use_cache
        self._caches: dict[Path, FeatureCache] = {}

    def set_precision(self, precision: str) -> None:
        """Extract at ``precision`` from now on (its features cached apart)."""
        from topocli.features.runtime import check_precision

        if precision != self.extractor.precision:
            self.extractor.precision = check_precision(precision)
            self._caches.clear()

    def _cache(self, root: Path) -> FeatureCache:
        if root not in self._caches:
            self._caches[root] = FeatureCache(root, self.extractor)
        return self._caches[root]

    def for_paths(self, paths: Sequence[Path]) -> np.ndarray:
        """Features of image files, grouped by dataset so that each group hits its cache."""
        paths = [Path(p).resolve() for p in paths]
        out: np.ndarray | None = None
        groups: dict[Path | None, list[int]] = {}
        for k, p in enumerate(paths):
            groups.setdefault(dataset_root_of(p.parent) if self.use_cache else None, []).append(k)
        for root, idx in groups.items():
            sub = [paths[k] for k in idx]
            feats = self._cache(root).get(sub) if root is not None else self.extractor.extract(sub)
            if out is None:
                out = np.empty((len(paths), feats.shape[1]), dtype=np.float32)
            out[idx] = feats
        return out if out is not None else np.zeros((0, 0), np.float32)

    def for_frame(self, rgb: np.ndarray, path: Path | None = None) -> np.ndarray:
        """Features of one frame (1 × D): from the cache when it came from a dataset file."""
        if (
            path is not None
            and self.use_cache
            and dataset_root_of(Path(path).resolve().parent) is not None
        ):
            return self.for_paths([path])
        return self.extractor.forward(self.extractor.resize(rgb)[None])

    def stage_shape(self, size: int | tuple[int, int]) -> tuple[int, ...]:
        (shape,) = self.extractor.stage_shapes(size).values()
        return shape
