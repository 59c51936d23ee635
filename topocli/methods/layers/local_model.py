"""A user's network from a local file (never downloaded): a ``torch.export`` program (``.pt2``,
written by ``torch.export.save``; export it with a dynamic batch size) or a TorchScript module
(``.pt``, ``torch.jit.save``). Both formats can carry code or pickled objects that run when
loaded: load only files you trust, as you would run a program. Used for the depth network of
``tcgat`` and the segmenter of ``s2g``."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from topocli.core.errors import BackendError, InputError


def _first_line(exc: Exception) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]


class LocalModel:
    """Loads ``path`` once, onto ``device``; :meth:`run` calls it on float N × 3 × H × W RGB in
    [0, 1] and returns its first output. ``what`` names the model in errors ("depth model",
    "segmenter")."""

    def __init__(self, path: str | Path, what: str, device: str = "cpu"):
        self.path = Path(path)
        self.what = what
        self.device = device
        if not self.path.is_file():
            raise InputError(f"{self.path}: {what} file not found")
        kind = "torch.export program" if self.path.suffix == ".pt2" else f"TorchScript {what}"
        try:
            if self.path.suffix == ".pt2":
                self.module = torch.export.load(str(self.path)).module().to(device)
            else:
                with warnings.catch_warnings():  # deprecated in favour of torch.export
                    warnings.simplefilter("ignore", DeprecationWarning)
                    self.module = torch.jit.load(str(self.path), map_location=device).eval()
        except Exception as exc:  # noqa: BLE001 - any unreadable file is the user's input problem
            raise InputError(f"{self.path}: not a {kind} ({_first_line(exc)})") from None

    @torch.no_grad()
    def run(self, rgb: np.ndarray) -> torch.Tensor:
        """N × H × W × 3 uint8 → the model's (first) output tensor."""
        x = torch.from_numpy(np.ascontiguousarray(rgb)).to(self.device)
        x = x.permute(0, 3, 1, 2).float() / 255.0
        try:
            y = self.module(x)
        except Exception as exc:  # noqa: BLE001
            raise BackendError(
                f"{self.path}: the {self.what} failed ({_first_line(exc)})"
            ) from None
        return y[0] if isinstance(y, (tuple, list)) else y

    def fail(self, problem: str) -> BackendError:
        return BackendError(f"{self.path}: the {self.what} {problem}")


class Segmenter(LocalModel):
    """A semantic segmentation network: N × 3 × H × W RGB in [0, 1] → class scores N × C × H × W
    (the class is the argmax) or class ids N × H × W (or N × 1 × H × W), in the label order of
    the category table the backend is configured with (e.g. Cityscapes' 19 train ids)."""

    def __init__(self, path: str | Path, device: str = "cpu"):
        super().__init__(path, "segmenter", device)

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """N × H × W × 3 uint8 → N × H × W int32 class ids."""
        y = self.run(rgb)
        n, h, w = rgb.shape[:3]
        if y.ndim == 4 and y.shape[1] > 1 and y.is_floating_point():
            y = y.argmax(dim=1)
        elif y.ndim == 4 and y.shape[1] == 1:
            y = y[:, 0]
        if tuple(y.shape) != (n, h, w):
            raise self.fail(
                f"returned {tuple(y.shape)} for {n} images of {h} × {w}; expected class scores "
                "N × C × H × W or class ids N × H × W"
            )
        y = y.round().to(torch.int32) if y.is_floating_point() else y.int()
        return y.cpu().numpy()
