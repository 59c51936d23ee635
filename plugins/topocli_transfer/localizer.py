"""The Localizer of ``transfer`` (see the package docstring)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from topocli.features.backbones import create_backbone, fold_batchnorm
from topocli.features.input_size import ImageSize, InputSize
from topocli.methods.place_classifier import (
    PlaceClassifier,
    PlaceClassifierConfig,
    resize_images,
)
from topocli_transfer import CARD


@dataclass
class TransferConfig(PlaceClassifierConfig):
    backbone: str = "efficientnet-lite0"
    weights: str | None = None
    hidden: int = 250  # the thesis's hidden layer
    image_size: ImageSize = None  # resize before the network: N, "HxW", "long:L" (None: as given)
    feature_batch: int = 64


class TransferLocalizer(PlaceClassifier):
    card = CARD
    Config = TransferConfig

    def __init__(self, config=None, *, device="cpu", seed=0):
        super().__init__(config, device=device, seed=seed)
        self._model = None
        self._model_key = None

    def _backbone(self):
        key = (self.config.backbone, self.config.weights)
        if self._model_key != key:
            with torch.device("cpu"):  # loaded on the CPU, then moved
                model = fold_batchnorm(create_backbone(*key).eval())
            self._model = model.to(self.device)
            self._model_key = key
        return self._model

    @torch.inference_mode()
    def encode(self, images: list[np.ndarray]) -> np.ndarray:
        """The frozen network's last convolution, averaged over the image (its pooled
        features, the input of the thesis's trained layers)."""
        model = self._backbone()
        last = model.stage_names[-1]
        images = resize_images(images, InputSize.parse(self.config.image_size))
        out = []
        bs = self.config.feature_batch
        for start in range(0, len(images), bs):
            x = model.preprocess(
                torch.from_numpy(np.stack(images[start : start + bs])).to(self.device)
            )
            fmap = model.forward_stages(x, [last])[last]
            out.append(nn.functional.adaptive_avg_pool2d(fmap, 1).flatten(1).cpu().numpy())
        return np.concatenate(out).astype(np.float32)

    def make_net(self, d_in: int, n_classes: int) -> nn.Module:
        return nn.Sequential(
            nn.Linear(d_in, self.config.hidden), nn.ReLU(), nn.Linear(self.config.hidden, n_classes)
        )
