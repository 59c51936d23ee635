"""One backbone stage's feature maps for a backend that learns on top of a frozen backbone
(NetVLAD, Patch-NetVLAD, CSMG): the input size resolved per map, the cached provider of that
size, the map shape and output stride, and the warm-up of a recorded sequence."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from topocli.core.errors import BackendError
from topocli.features.extract import FeatureSpec
from topocli.features.input_size import ImageSize, InputSize
from topocli.features.provider import FeatureProvider


class StageMaps:
    """Mixin: call :meth:`setup_stage_maps` once; then ``provider``, ``map_shape`` (C, H, W),
    ``input_hw`` and ``cell_px`` describe the current input size."""

    def setup_stage_maps(
        self,
        backbone: str,
        weights: str | None,
        stage: str,
        image_size: ImageSize,
        device: str = "cpu",
        precision: str = "fp32",
    ) -> None:
        self.input_size = InputSize.parse(image_size)
        self._spec = FeatureSpec(backbone=backbone, weights=weights, layers=(stage,))
        self._providers: dict[tuple[int, int], FeatureProvider] = {}
        self._device = device
        self._precision = precision
        self.input_hw: tuple[int, int] | None = None
        self.use_input_size((64, 64))  # the stage's channels; every map resolves its own size

    def set_precision(self, precision: str) -> None:
        """Extract stage maps at ``precision`` from now on (a checkpoint run at another one)."""
        self._precision = precision
        for provider in self._providers.values():
            provider.set_precision(precision)

    def use_input_size(self, hw: tuple[int, int]) -> None:
        """Switch the provider and map shape to network input ``hw`` (providers kept per size)."""
        hw = (int(hw[0]), int(hw[1]))
        if hw == self.input_hw:
            return
        if hw not in self._providers:
            spec = dataclasses.replace(self._spec, image_size=hw)
            # the first size builds the backbone from its file; every later one copies that
            # built model (batch norm already folded), so the weights file is read once
            first = next(iter(self._providers.values()), None)
            self._providers[hw] = FeatureProvider(
                spec,
                device=self._device,
                precision=self._precision,
                backbone=None if first is None else first.extractor.model,
            )
        self.provider = self._providers[hw]
        self.input_hw = hw
        self.map_shape = self.provider.stage_shape(hw)

    def use_map(self, graph) -> None:
        """Resolve the input size against ``graph``'s first view: a map's views are taken to
        share one size (an imported map whose views differ follows its first)."""
        self.use_images_of(graph.view_path(0))

    def use_images_of(self, image: Path) -> None:
        """Resolve the input size against ``image`` (a map's first view) and switch to it."""
        from PIL import Image

        try:
            with Image.open(image) as im:
                w, h = im.size
        except OSError as exc:
            raise BackendError(f"{image}: cannot read the image size ({exc})") from None
        self.use_input_size(self.input_size.resolve((h, w)))

    def feature_providers(self, first_view: Path | None = None) -> list[FeatureProvider]:
        """The provider of the stage maps, at the input size ``first_view`` resolves to."""
        if first_view is not None:
            self.use_images_of(first_view)
        return [self.provider]

    @property
    def cell_px(self) -> float:
        """Feature-map cell size in input pixels (the stage's output stride)."""
        return self.input_hw[1] / self.map_shape[2]

    def _maps(self, feats: np.ndarray) -> torch.Tensor:
        """Flattened stage maps as N × C × H × W on the backend's device."""
        return torch.as_tensor(feats, device="cpu").reshape(-1, *self.map_shape).to(self._device)

    def warm(self, seq) -> None:
        """Extract (or read from the cache) the stage maps of a recorded sequence in batches."""
        feats = self.provider.for_paths([r.rgb for r in seq.records])
        self._warm = {r.rgb.resolve(): feats[k : k + 1] for k, r in enumerate(seq.records)}

    def query_map(self, frame) -> np.ndarray:
        """The frame's flattened stage map (1 × D): from :meth:`warm`, the cache, or live."""
        key = frame.path.resolve() if frame.path is not None else None
        warm = getattr(self, "_warm", {})
        return warm[key] if key in warm else self.provider.for_frame(frame.rgb, frame.path)
