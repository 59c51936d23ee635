"""Feature extraction: multi-level features (MLF) and stage feature maps, batched and fast.

MLF, exactly as §III-B1 / §III-C2 of Felicioni et al., "Vision-based Topological Localization for
MAVs": every block's output (the stem and each residual / MBConv block — 17 for ResNet-50 and for
EfficientNet-Lite0) is average-pooled to 4 × 4, flattened, and concatenated (242,688 values for
ResNet-50 at any input size); PCA to 512 follows (:mod:`topocli.features.pca`). Stage maps are the
raw outputs of named stages (e.g. ``block15`` or ``conv5_3`` for NetVLAD).

Speed: batch norm folded into the convolutions, batches under ``torch.inference_mode``,
channels-last memory; on two cores two batches run side by side on one thread each, decoding
their own images (see :attr:`FeatureExtractor.pipelines`); on more cores one batch at a time on
every core, with image decoding on a thread pool that runs ahead (OpenCV releases the GIL).
"""

from __future__ import annotations

import copy
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from topocli.core.errors import DatasetError
from topocli.core.images import read_dataset_rgb
from topocli.features.backbones import Backbone, create_backbone, fold_batchnorm
from topocli.features.runtime import autocast, check_precision


@dataclass(frozen=True)
class FeatureSpec:
    """What to extract: ``layers = ("mlf",)`` for multi-level features, ``("last",)`` for the last
    block alone pooled the same way (the MAV paper's ablation without MLF), else stage names
    (raw maps)."""

    backbone: str = "efficientnet-lite0"
    weights: str | None = None
    layers: tuple[str, ...] = ("mlf",)
    pool: int = 4  # MLF pooling grid
    # resize before the network: N (an N × N square), (H, W), or None (the image's own size);
    # backends resolve aspect-keeping policies to (H, W) first (topocli.features.input_size)
    image_size: int | tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if isinstance(self.image_size, list):  # from JSON
            object.__setattr__(self, "image_size", tuple(self.image_size))

    @property
    def input_hw(self) -> tuple[int, int] | None:
        s = self.image_size
        return None if s is None else (s, s) if isinstance(s, int) else (int(s[0]), int(s[1]))

    def as_dict(self) -> dict:
        return asdict(self)


def thread_budget() -> int:
    """Cores topocli may use: ``OMP_NUM_THREADS`` when the user set it (e.g. to run two jobs
    side by side without oversubscribing), else every core."""
    try:
        n = int(os.environ.get("OMP_NUM_THREADS", ""))
    except ValueError:
        n = 0
    return n if n > 0 else (os.cpu_count() or 1)


def set_threads() -> None:
    """Use the whole thread budget for intra-op parallelism (torch defaults may leave some
    cores idle)."""
    n = thread_budget()
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


class FeatureExtractor:
    """Runs a backbone on uint8 RGB images and returns one float32 array per image."""

    def __init__(
        self,
        spec: FeatureSpec,
        batch_size: int = 32,
        backbone: Backbone | None = None,
        device: str = "cpu",
        precision: str = "fp32",
    ):
        set_threads()
        self.spec = spec
        self.batch_size = batch_size
        self.device = torch.device(device)
        self.precision = check_precision(precision)
        model = copy.deepcopy(backbone) if backbone is not None else None
        model = model or create_backbone(spec.backbone, spec.weights)
        # inference only: batch norm folded into the convolutions (a copy; see fold_batchnorm)
        self.model = fold_batchnorm(model.eval()).to(self.device, memory_format=torch.channels_last)
        if spec.layers == ("mlf",):
            self.stages = self.model.block_stages()
        elif spec.layers == ("last",):
            self.stages = self.model.block_stages()[-1:]
        else:
            self.stages = list(spec.layers)

    @property
    def weights_id(self) -> str:
        return self.model.weights_id

    def resize(self, img: np.ndarray) -> np.ndarray:
        hw = self.spec.input_hw
        if hw is None or img.shape[:2] == hw:
            return img
        return cv2.resize(img, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)

    @torch.inference_mode()
    def forward(self, batch: np.ndarray, dtype: str = "float32") -> np.ndarray:
        """N × H × W × 3 uint8 → N × D ``dtype`` (MLF vector, or the stage maps flattened),
        computed on the extractor's device (the uint8 images go there, the features come back)
        at the extractor's precision (fp32: exactly as without mixed precision)."""
        x = torch.as_tensor(batch, device="cpu").to(self.device)  # decoded on the CPU
        x = self.model.preprocess(x).contiguous(memory_format=torch.channels_last)
        with autocast(self.device, self.precision):
            outs = self.model.forward_stages(x, self.stages)
        if self.spec.layers in (("mlf",), ("last",)):
            parts = [
                torch.nn.functional.adaptive_avg_pool2d(outs[s], self.spec.pool).flatten(1)
                for s in self.stages
            ]
        else:
            parts = [outs[s].contiguous().flatten(1) for s in self.stages]
        return torch.cat(parts, dim=1).to(getattr(torch, dtype)).cpu().numpy()

    def stage_shapes(self, size: int | tuple[int, int]) -> dict[str, tuple[int, ...]]:
        """Output shape (C, H, W) of each requested stage for a ``size``² or (H, W) input."""
        h, w = (size, size) if isinstance(size, int) else size
        with torch.inference_mode():
            outs = self.model.forward_stages(
                self.model.preprocess(
                    torch.zeros((1, h, w, 3), dtype=torch.uint8, device=self.device)
                ),
                self.stages,
            )
        return {s: tuple(v.shape[1:]) for s, v in outs.items()}

    @property
    def pipelines(self) -> int:
        """Batches run side by side, each on ``cores / pipelines`` intra-op threads.

        Measured on 2 cores at 128² (EfficientNet-Lite0 MLF, batch 32): two one-thread
        pipelines run the bare network 12 % faster than one two-thread pipeline (small tensors
        leave intra-op threads waiting at every op), and each pipeline's PNG decoding then
        fills the other's gaps instead of competing with a team of threads. On more cores one
        pipeline uses all of them and a thread pool decodes ahead.
        """
        return 2 if thread_budget() == 2 else 1

    def _load(self, p: Path) -> np.ndarray:
        return self.resize(read_dataset_rgb(p))

    def map_batches(
        self, starts: Sequence[int], work: Callable[[int], np.ndarray]
    ) -> Iterator[tuple[int, np.ndarray]]:
        """(start, work(start)) in order, ``work`` running on :attr:`pipelines` threads, each
        with its share of the thread budget (restored after)."""
        torch.set_num_threads(max(1, thread_budget() // self.pipelines))
        try:
            with ThreadPoolExecutor(max_workers=self.pipelines) as pool:
                yield from zip(starts, pool.map(work, starts), strict=True)
        finally:
            set_threads()

    def batches(self, paths: Sequence[Path], prefetch: int = 2) -> Iterator[tuple[int, np.ndarray]]:
        """(start index, decoded batch) with decoding running ahead on a thread pool."""
        starts = list(range(0, len(paths), self.batch_size))
        with ThreadPoolExecutor(max_workers=max(1, min(4, (os.cpu_count() or 1) // 2))) as pool:
            pending = []
            for k, s in enumerate(starts):
                pending.append(
                    (s, [pool.submit(self._load, p) for p in paths[s : s + self.batch_size]])
                )
                if k >= prefetch or k == len(starts) - 1:
                    while pending and (len(pending) > prefetch or k == len(starts) - 1):
                        s0, futs = pending.pop(0)
                        yield s0, [f.result() for f in futs]

    def forward_images(
        self, paths: Sequence[Path], imgs: list[np.ndarray], dtype: str = "float32"
    ) -> np.ndarray:
        """Features of decoded images (``paths`` name them in errors). Images of different
        sizes go through the network in groups of one size: pooled features (MLF, last) have
        one length whatever the size; stage maps of two sizes do not, which is an error."""
        shapes = list(dict.fromkeys(im.shape for im in imgs))  # in order of first appearance
        if len(shapes) == 1:
            return self.forward(np.stack(imgs), dtype)
        out, first = None, 0
        for shape in shapes:
            idx = [k for k, im in enumerate(imgs) if im.shape == shape]
            feats = self.forward(np.stack([imgs[k] for k in idx]), dtype)
            if out is None:
                out, first = np.empty((len(imgs), feats.shape[1]), dtype=feats.dtype), idx[0]
            elif feats.shape[1] != out.shape[1]:
                a, b = imgs[idx[0]].shape, imgs[first].shape
                raise DatasetError(
                    f"{paths[idx[0]]}: image is {a[1]} × {a[0]}, {Path(paths[first]).name} "
                    f"{b[1]} × {b[0]}: feature maps of {', '.join(self.stages)} differ in size",
                    hint="give the dataset one image size, or the backend a fixed image_size",
                )
            out[idx] = feats
        return out

    def extract(
        self,
        paths: Sequence[Path],
        on_batch: Callable[[int], None] | None = None,
        dtype: str = "float32",
    ) -> np.ndarray:
        """Features of image files (N × D, ``dtype``: casting per batch saves a pass)."""
        bs = self.batch_size
        if self.pipelines == 1:
            results = (
                (s, self.forward_images(paths[s : s + bs], imgs, dtype))
                for s, imgs in self.batches(paths)
            )
        else:
            starts = range(0, len(paths), bs)

            def work(s: int) -> np.ndarray:
                chunk = paths[s : s + bs]
                return self.forward_images(chunk, [self._load(p) for p in chunk], dtype)

            results = self.map_batches(starts, work)
        out = None
        for s, feats in results:
            if out is None:
                out = np.empty((len(paths), feats.shape[1]), dtype=dtype)
            out[s : s + len(feats)] = feats
            if on_batch:
                on_batch(len(feats))
        return out if out is not None else np.zeros((0, 0), np.float32)
