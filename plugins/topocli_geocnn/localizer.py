"""The Localizer of ``geocnn`` and its network (see the package docstring)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from topocli.methods.place_classifier import (
    PlaceClassifier,
    PlaceClassifierConfig,
    resize_images,
)
from topocli_geocnn import CARD

INPUT = 300  # the thesis's input side


@dataclass
class GeoCNNConfig(PlaceClassifierConfig):
    epochs: int = 50  # the thesis's Fig. 6.4 (fewer leave it under-trained: thesis_split.py)
    dropout: float = 0.1
    hidden: int = 200


class GeoCNN(nn.Module):
    """§6.2.1's network; ``forward`` takes N × 3 × 300 × 300 in [0, 1]."""

    def __init__(self, n_classes: int, hidden: int = 200, dropout: float = 0.1):
        super().__init__()
        self.convs = nn.ModuleList(
            [
                nn.Conv2d(3, 48, 7, stride=3),
                nn.Conv2d(48, 32, 9, stride=2),
                nn.Conv2d(32, 24, 11),
                nn.Conv2d(24, 16, 22),
            ]
        )
        self.left = nn.Sequential(nn.Conv2d(16, 16, 1), nn.ReLU(), nn.Conv2d(16, 8, 3, padding=1))
        self.right = nn.Sequential(nn.Conv2d(16, 16, 1), nn.ReLU(), nn.Conv2d(16, 8, 5, padding=2))
        self.drop = nn.Dropout(dropout)
        self.fc = nn.Linear(28 * 14 * 8, hidden)
        self.out = nn.Linear(hidden, n_classes)
        # Keras's initialisation (the thesis's graph is a Keras model: conv2d_1, dense_1, …):
        # Glorot-uniform weights, zero biases. PyTorch's default draws a third of the variance
        # and, through four wide convolutions, the signal fades until the output is the class
        # prior (measured: on a demo map with no crops, every frame got the same scores).
        for m in self.modules():
            if isinstance(m, nn.Conv2d | nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for conv in self.convs:
            x = self.drop(torch.relu(conv(x)))
        x = torch.cat([torch.relu(self.left(x)), torch.relu(self.right(x))], dim=2)
        x = self.drop(x.flatten(1))
        return self.out(torch.relu(self.fc(x)))


class GeoCNNLocalizer(PlaceClassifier):
    card = CARD
    Config = GeoCNNConfig

    def encode(self, images: list[np.ndarray]) -> np.ndarray:
        """The images at the thesis's 300 × 300, uint8 (converted per batch)."""
        return np.stack(resize_images(images, INPUT))

    def batch(self, x: np.ndarray) -> torch.Tensor:
        # uint8 crosses to the device, the conversion happens there
        x = torch.from_numpy(np.ascontiguousarray(x)).to(self.device)
        return x.permute(0, 3, 1, 2).float() / 255.0

    def make_net(self, d_in: int, n_classes: int) -> nn.Module:
        return GeoCNN(n_classes, self.config.hidden, self.config.dropout)
