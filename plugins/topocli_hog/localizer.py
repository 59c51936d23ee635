"""The Localizer of ``hog`` (and the modules it needs), loaded on first use: the package
(topocli_hog/__init__.py) holds the description and the card that ``topocli backends`` reads."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from topocli.api import Localizer, Prediction, StageTimer
from topocli.data.model import Frame
from topocli.graph.model import TopoGraph
from topocli.search.index import SEARCH_FIELDS, SearchConfig, SearchesMap
from topocli_hog import CARD

BLOCK_NORMS = ("L1", "L1-sqrt", "L2", "L2-Hys")


@dataclass
class HogConfig(SearchConfig):
    width: int = 512  # resized image width in pixels (VPR-Bench's winSize)
    height: int = 512  # resized image height in pixels
    orientations: int = 9  # unsigned orientation bins per cell
    pixels_per_cell: int = 16  # square cell side in pixels
    cells_per_block: int = 2  # square block side in cells; blocks step one cell
    block_norm: str = "L2-Hys"  # per-block normalisation (skimage's names)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.orientations < 1:
            raise ValueError("orientations must be positive")
        if self.pixels_per_cell < 1 or self.cells_per_block < 1:
            raise ValueError("pixels_per_cell and cells_per_block must be positive")
        block = self.pixels_per_cell * self.cells_per_block
        if self.width < block or self.height < block:
            raise ValueError(
                f"width and height must hold at least one block ({block} pixels: "
                "pixels_per_cell × cells_per_block)"
            )
        if self.block_norm not in BLOCK_NORMS:
            raise ValueError(f"block_norm must be one of {', '.join(BLOCK_NORMS)}")


def hog_descriptor(rgb: np.ndarray, cfg: HogConfig) -> np.ndarray:
    """The L2-normalised HOG vector (float32) of an RGB (or already gray) image."""
    from skimage.feature import hog

    gray = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    small = cv2.resize(
        gray.astype(np.float32), (cfg.width, cfg.height), interpolation=cv2.INTER_LINEAR
    )
    h = hog(
        small,
        orientations=cfg.orientations,
        pixels_per_cell=(cfg.pixels_per_cell, cfg.pixels_per_cell),
        cells_per_block=(cfg.cells_per_block, cfg.cells_per_block),
        block_norm=cfg.block_norm,
        feature_vector=True,
    ).astype(np.float32)
    norm = float(np.linalg.norm(h))
    # A flat image has no gradients: its zero vector scores 0 against everything.
    return h / norm if norm > 0 else h


class HogLocalizer(SearchesMap, Localizer):
    card = CARD
    devices = frozenset({"cpu", "cuda", "mps"})  # numpy only: the CPU whatever the device
    Config = HogConfig
    inference_fields = SEARCH_FIELDS

    def prepare(self, graph: TopoGraph) -> None:
        self.index_map(
            np.stack(
                [
                    hog_descriptor(graph.load_view(i, "rgb"), self.config)
                    for i in range(graph.n_micro)
                ]
            )
        )

    def step(self, frame: Frame) -> Prediction:
        timer = StageTimer()
        with timer("extract"):
            q = hog_descriptor(frame.rgb, self.config)
        return self.predict(q, timer)  # cosine: both sides are unit vectors
