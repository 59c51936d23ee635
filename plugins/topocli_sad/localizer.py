"""The Localizer of ``sad`` (and the modules it needs), loaded on first use: the package
(topocli_sad/__init__.py) holds the description and the card that ``topocli backends`` reads."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from topocli.api import Localizer, Prediction, StageTimer
from topocli.data.model import Frame
from topocli.graph.model import TopoGraph
from topocli_sad import CARD


@dataclass
class SadConfig:
    width: int = 32  # thumbnail width in pixels
    height: int = 32  # thumbnail height in pixels
    patch: int = 8  # patch-normalisation block size in pixels; 0 disables it
    eps: float = 1e-6  # floor of a patch's standard deviation (flat patches)

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise ValueError("width and height must be positive")
        if self.patch < 0:
            raise ValueError("patch must be >= 0")


def thumbnail(rgb: np.ndarray, cfg: SadConfig) -> np.ndarray:
    """Grayscale, area-downsampled, patch-normalised thumbnail, flattened to float32."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    small = cv2.resize(gray, (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)
    if cfg.patch:
        p = cfg.patch
        h, w = small.shape
        # Blocks at the right/bottom border may be smaller than p: pad by edge replication.
        ph, pw = -h % p, -w % p
        padded = np.pad(small, ((0, ph), (0, pw)), mode="edge")
        blocks = padded.reshape(padded.shape[0] // p, p, padded.shape[1] // p, p)
        mean = blocks.mean(axis=(1, 3), keepdims=True)
        std = blocks.std(axis=(1, 3), keepdims=True)
        blocks = (blocks - mean) / np.maximum(std, cfg.eps)
        small = blocks.reshape(padded.shape)[:h, :w]
    return np.ascontiguousarray(small.reshape(-1), dtype=np.float32)


class SadLocalizer(Localizer):
    card = CARD
    devices = frozenset({"cpu", "cuda", "mps"})  # numpy only: the CPU whatever the device
    Config = SadConfig

    def prepare(self, graph: TopoGraph) -> None:
        self._db = np.stack(
            [thumbnail(graph.load_view(i, "rgb"), self.config) for i in range(graph.n_micro)]
        )

    def step(self, frame: Frame) -> Prediction:
        timer = StageTimer()
        with timer("extract"):
            q = thumbnail(frame.rgb, self.config)
        with timer("localize"):
            sad = np.abs(self._db - q[None, :]).mean(axis=1)
        return Prediction.from_scores(-sad, timer.timings)
