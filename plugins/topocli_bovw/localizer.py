"""The Localizer of ``bovw`` (see the package docstring)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from torch import nn

from topocli.methods.place_classifier import PlaceClassifier, PlaceClassifierConfig
from topocli_bovw import CARD

ENCODINGS = ("distance", "hist")


@dataclass
class BoVWConfig(PlaceClassifierConfig):
    words: int = 1000  # the vocabulary's size (Table 5.1: 1,000 or 1,200)
    hidden: list[int] = field(default_factory=lambda: [1000, 1000])  # 1 or 2 hidden layers
    step: int = 8  # pixels between key points (§5.2.2)
    cell: int = 16  # the SIFT descriptor's support, pixels (16 × 16)
    encoding: str = "distance"  # distance (the thesis's) or hist (hard assignment)
    kmeans_iterations: int = 20
    max_descriptors: int = 200_000  # k-means sample (all descriptors when fewer)
    slope: float = 0.01  # leaky ReLU

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.encoding not in ENCODINGS:
            raise ValueError(f"encoding must be one of {', '.join(ENCODINGS)}")
        if self.words < 2 or not 1 <= len(self.hidden) <= 2 or min(self.hidden) < 1:
            raise ValueError("words >= 2 and one or two hidden layers of >= 1 unit required")
        if self.step < 1 or self.cell < 4:
            raise ValueError("step >= 1 and cell >= 4 pixels required")


# OpenCV's SIFT descriptor of a key point of size s spans 4 spatial bins of 3σ each, σ = s / 2:
# 6 s pixels. A cell-pixel descriptor (the thesis's 16 × 16: 4 × 4 bins of 4 pixels) is a key
# point of size cell / 6 (a key point of size 16 spans 96 pixels).
SIFT_SPAN_PER_SIZE = 6.0


def dense_sift(grey: np.ndarray, step: int, cell: int) -> np.ndarray:
    """SIFT descriptors (N × 128) of ``cell``-pixel cells centred on a grid ``step`` pixels
    apart, whole cells inside the image (§5.2.2: fixed key points instead of the detector,
    "each point is analyzed by a 16x16 cell grid")."""
    import cv2

    h, w = grey.shape
    half = cell / 2
    ys = np.arange(half, h - half + 1e-6, step)
    xs = np.arange(half, w - half + 1e-6, step)
    if len(ys) == 0 or len(xs) == 0:  # an image smaller than one cell: one centred cell
        ys, xs = np.array([h / 2]), np.array([w / 2])
    size = cell / SIFT_SPAN_PER_SIZE
    kps = [cv2.KeyPoint(float(x), float(y), size) for y in ys for x in xs]
    _, desc = _sift().compute(grey, kps)
    return np.zeros((0, 128), np.float32) if desc is None else desc.astype(np.float32)


_SIFT = None


def _sift():
    global _SIFT
    if _SIFT is None:
        import cv2

        _SIFT = cv2.SIFT_create()
    return _SIFT


class BoVWLocalizer(PlaceClassifier):
    card = CARD
    Config = BoVWConfig

    def _descriptors(self, images: list[np.ndarray]) -> list[np.ndarray]:
        import cv2

        c = self.config
        return [dense_sift(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), c.step, c.cell) for img in images]

    def fit_encode(self, images: list[np.ndarray]) -> np.ndarray:
        """The vocabulary (faiss k-means, seeded) and the encoding's standardisation, fitted on
        the training images; their encoding."""
        import faiss

        c = self.config
        descs = self._descriptors(images)
        allx = np.concatenate(descs)
        rng = np.random.default_rng(self.seed)
        if len(allx) > c.max_descriptors:
            allx = allx[rng.choice(len(allx), c.max_descriptors, replace=False)]
        k = min(c.words, len(allx))
        km = faiss.Kmeans(128, k, niter=c.kmeans_iterations, seed=self.seed, verbose=False)
        km.train(np.ascontiguousarray(allx))
        self.centroids = km.centroids.astype(np.float32)
        self.index = faiss.IndexFlatL2(128)
        self.index.add(self.centroids)
        raw = np.stack([self._raw(d) for d in descs])
        self.mean, self.std = raw.mean(0), raw.std(0) + 1e-6
        return ((raw - self.mean) / self.std).astype(np.float32)

    def _raw(self, desc: np.ndarray) -> np.ndarray:
        k = len(self.centroids)
        if len(desc) == 0:
            return np.zeros(k, np.float32)
        if self.config.encoding == "hist":
            _, nearest = self.index.search(desc, 1)
            return (np.bincount(nearest[:, 0], minlength=k) / len(desc)).astype(np.float32)
        d2 = (
            (desc * desc).sum(1)[:, None]
            + (self.centroids * self.centroids).sum(1)[None, :]
            - 2 * desc @ self.centroids.T
        )
        return np.sqrt(np.maximum(d2, 0)).mean(0).astype(np.float32)

    def encode(self, images: list[np.ndarray]) -> np.ndarray:
        raw = np.stack([self._raw(d) for d in self._descriptors(images)])
        return ((raw - self.mean) / self.std).astype(np.float32)

    def make_net(self, d_in: int, n_classes: int) -> nn.Module:
        layers, width = [], d_in
        for h in self.config.hidden:
            layers += [nn.Linear(width, h), nn.LeakyReLU(self.config.slope)]
            width = h
        return nn.Sequential(*layers, nn.Linear(width, n_classes))
