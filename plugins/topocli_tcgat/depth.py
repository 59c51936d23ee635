"""A monocular depth network from a local file, for ``tcgat`` on data without depth (the
paper's Table V: a network trained on measured depth run on estimated depth)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from topocli.methods.layers.local_model import LocalModel


class DepthModel(LocalModel):
    """A user-supplied monocular depth network from a local file (:class:`topocli.methods.layers.local_model.
    LocalModel`: a ``torch.export`` ``.pt2`` or a TorchScript ``.pt``; load only files you
    trust): float N × 3 × H × W RGB in [0, 1] → N × 1 × H × W metres."""

    def __init__(self, path: str | Path, device: str = "cpu"):
        super().__init__(path, "depth model", device)

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """N × H × W × 3 uint8 → N × H × W float32 metres."""
        y = self.run(rgb)
        if y.ndim == 4 and y.shape[1] == 1:
            y = y[:, 0]
        n, h, w = rgb.shape[:3]
        if tuple(y.shape) != (n, h, w):
            raise self.fail(
                f"returned {tuple(y.shape)} for {n} images of {h} × {w}; expected N × 1 × H × W "
                "metres"
            )
        return y.float().cpu().numpy()
