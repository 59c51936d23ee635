"""The base of the place classifiers (docs/architecture.md, 'Place classifiers'): a classifier
that learns the places of one environment, fitted in ``prepare`` on the map it is given — each
node view, random crops of it (a step forward or a small turn) and, with ``hsv``, the
indoor-navigation thesis's lightness copies (§5.1.1: the HSV value channel × 0.2, 0.4, 1.4 and
1.6, clipped) — and then one classification per frame. The map's places (macro nodes;
``classes="micro"``: each view its own class) are the classes; a micro node scores its class's
log-probability.

A subclass says how images become the classifier's input (:meth:`fit_encode`, :meth:`encode`,
:meth:`batch`) and what the network is (:meth:`make_net`); the training loop (Adam,
cross-entropy, seeded shuffles) is here.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from topocli.api import Localizer, Prediction, StageTimer
from topocli.data.model import Frame
from topocli.features.input_size import InputSize
from topocli.features.runtime import enable_determinism
from topocli.graph.model import TopoGraph
from topocli.methods.training import TrainingLoop, minibatch_epoch

HSV_FACTORS = (0.2, 0.4, 1.4, 1.6)  # the thesis's lightness copies (§5.1.1)
CLASSES = ("macro", "micro")


@dataclass
class PlaceClassifierConfig:
    classes: str = "macro"  # macro: the map's places; micro: every view its own class
    augment: int = 15  # random crops per node view
    crop_scale: float = 0.7  # a crop's side share in [crop_scale, 1]
    hsv: bool = False  # add the thesis's four lightness copies of every training image
    epochs: int = 30
    lr: float = 1e-3
    batch: int = 32

    def __post_init__(self) -> None:
        if self.classes not in CLASSES:
            raise ValueError(f"classes must be one of {', '.join(CLASSES)}")
        if self.augment < 0 or not 0 < self.crop_scale <= 1:
            raise ValueError("augment >= 0 and crop_scale in (0, 1] required")
        if min(self.epochs, self.batch) < 1 or self.lr <= 0:
            raise ValueError("epochs and batch >= 1 and lr > 0 required")


def random_crops(
    img: np.ndarray, n: int, min_scale: float, rng: np.random.Generator, nearest: bool = False
) -> list[np.ndarray]:
    """``n`` random crops of ``img`` (side share in [min_scale, 1], anywhere inside it), each
    resized back to the image's size — by nearest neighbour for label images (ids stay ids)."""
    import cv2

    h, w = img.shape[:2]
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    src = img.astype(np.int32) if nearest else img
    out = []
    for _ in range(n):
        s = rng.uniform(min_scale, 1.0)
        ch, cw = max(1, round(h * s)), max(1, round(w * s))
        y0 = int(rng.integers(0, h - ch + 1))
        x0 = int(rng.integers(0, w - cw + 1))
        out.append(cv2.resize(src[y0 : y0 + ch, x0 : x0 + cw], (w, h), interpolation=interp))
    return out


def resize_images(images: list[np.ndarray], size: InputSize | int) -> list[np.ndarray]:
    """The images resized to the input ``size`` resolves to for each (an int N: N × N;
    bilinear; those already that size as they are)."""
    import cv2

    size = InputSize.parse(size) if not isinstance(size, InputSize) else size
    out = []
    for img in images:
        h, w = size.resolve(img.shape[:2])
        same = img.shape[:2] == (h, w)
        out.append(img if same else cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR))
    return out


def lightness_copies(img: np.ndarray, factors=HSV_FACTORS) -> list[np.ndarray]:
    """The image with its HSV value channel scaled by each factor, clipped at the maximum."""
    import cv2

    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV).astype(np.float32)
    out = []
    for f in factors:
        h = hsv.copy()
        h[:, :, 2] = np.clip(h[:, :, 2] * f, 0, 255)
        out.append(cv2.cvtColor(h.astype(np.uint8), cv2.COLOR_HSV2RGB))
    return out


def augmented(
    images: list[np.ndarray], labels, config: PlaceClassifierConfig, rng: np.random.Generator
) -> tuple[list[np.ndarray], np.ndarray]:
    """Each image, ``config.augment`` random crops of it and, with ``hsv``, the lightness
    copies of all of those, every one with its image's label."""
    out, out_labels = [], []
    for img, label in zip(images, labels, strict=True):
        batch = [img, *random_crops(img, config.augment, config.crop_scale, rng)]
        if config.hsv:
            batch += [c for im in batch for c in lightness_copies(im)]
        out += batch
        out_labels += [int(label)] * len(batch)
    return out, np.array(out_labels, dtype=np.int64)


def training_views(
    graph: TopoGraph, config: PlaceClassifierConfig, rng: np.random.Generator
) -> tuple[list[np.ndarray], np.ndarray]:
    """The training images of one map and their classes (see the module's docstring)."""
    views = [graph.load_view(i, "rgb") for i in range(graph.n_micro)]
    labels = np.asarray(graph.macro_of) if config.classes == "macro" else range(graph.n_micro)
    return augmented(views, labels, config, rng)


class PlaceClassifier(Localizer):
    """A Localizer that fits a place classifier on each map in ``prepare``."""

    # Nothing is learned across maps: no fit, no checkpoint, so no setting is ever checked
    # against one (``inference_fields`` stays the base's empty set).
    # the network, its training and its input batches on the device; the encodings (dense SIFT
    # histograms, pooled features, small images) are made on the CPU or by the backbone there
    devices = frozenset({"cpu", "cuda", "mps"})

    def __init__(self, config=None, *, device="cpu", seed=0):
        super().__init__(config, device=device, seed=seed)
        enable_determinism()
        self.net: nn.Module | None = None
        self.fit_seconds = 0.0
        self.samples = 0

    # -- what a subclass says --------------------------------------------------------------
    def fit_encode(self, images: list[np.ndarray]) -> np.ndarray:
        """Fit what turns images into inputs (a vocabulary) on the map's training images, and
        return their encoding; by default nothing to fit."""
        return self.encode(images)

    def encode(self, images: list[np.ndarray]) -> np.ndarray:
        """N inputs, stacked (features, or the images themselves)."""
        raise NotImplementedError

    def batch(self, x: np.ndarray) -> torch.Tensor:
        """A batch of encoded inputs as the network's input tensor (on the backend's device)."""
        return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).to(self.device)

    def make_net(self, d_in: int, n_classes: int) -> nn.Module:
        raise NotImplementedError

    # -- fitting on the map ----------------------------------------------------------------
    def prepare(self, graph: TopoGraph) -> None:
        t0 = time.perf_counter()
        c = self.config
        rng = np.random.default_rng(self.seed)
        images, labels = training_views(graph, c, rng)
        self._fit(graph, self.fit_encode(images), labels, self.places(graph))
        self.fit_seconds = time.perf_counter() - t0

    def places(self, graph: TopoGraph) -> int:
        """The number of classes of a map: its places, or its views with ``classes=micro``."""
        return graph.n_macro if self.config.classes == "macro" else graph.n_micro

    def _fit(self, graph: TopoGraph, x: np.ndarray, y: np.ndarray, n_classes: int) -> None:
        """A new network for ``n_classes`` (seeded weights, the global stream untouched),
        trained on the encoded inputs ``x`` and classes ``y``."""
        self.macro_of = np.asarray(graph.macro_of)
        self._fit_classes(x, y, n_classes)

    def _fit_classes(self, x: np.ndarray, y: np.ndarray, n_classes: int) -> None:
        self.n_classes, self.samples = n_classes, len(y)
        # made on the CPU from its seeded generator, then moved: the same weights on any device
        with torch.random.fork_rng(devices=[]), torch.device("cpu"):
            torch.manual_seed(self.seed)
            self.net = self.make_net(int(np.prod(x.shape[1:])), n_classes)
        self.net.to(self.device)
        self._train(x, torch.from_numpy(y).to(self.device))

    def fit_images(self, images: list[np.ndarray], labels, n_classes: int) -> None:
        """Fit on any labelled images (classes 0 … ``n_classes`` − 1), augmented as a map's
        views are — the thesis's own protocol, frames of a walk labelled by place
        (``benchmarks/thesis_split.py``); then :meth:`class_scores` classifies images."""
        t0 = time.perf_counter()
        rng = np.random.default_rng(self.seed)
        imgs, y = augmented(images, labels, self.config, rng)
        if y.size and not 0 <= y.min() <= y.max() < n_classes:
            raise ValueError(f"labels must lie in 0 … {n_classes - 1}")
        self._fit_classes(self.fit_encode(imgs), y, n_classes)
        self.fit_seconds = time.perf_counter() - t0

    def _train(self, x: np.ndarray, y: torch.Tensor) -> None:
        c = self.config
        gen = torch.Generator().manual_seed(self.seed)
        opt = torch.optim.Adam([p for p in self.net.parameters() if p.requires_grad], lr=c.lr)

        def train_epoch(epoch: int) -> dict:
            order = torch.randperm(len(y), generator=gen, device="cpu").numpy()
            return minibatch_epoch(
                order,
                c.batch,
                lambda idx: nn.functional.cross_entropy(self.net(self.batch(x[idx])), y[idx]),
                opt,
            )

        self.net.train()
        with torch.random.fork_rng(devices=[]):  # dropout's draws seeded too
            torch.manual_seed(self.seed + 1)
            # fitted per map in prepare: nothing to resume
            TrainingLoop(self.name, self.net, opt, epochs=c.epochs, seed=self.seed, key={}).run(
                train_epoch
            )
        self.net.eval()

    # -- the flip experiment (§5.5.2, §6.2.2) ----------------------------------------------
    def flip_experiment(self, graph: TopoGraph, chunk: int = 64) -> dict:
        """The thesis's geometric-variance test on one map: every training image also
        mirrored left-right, a random half of the mirrored copies added to training as one
        more class, "flipped", the other half classified after training: Correct (flipped),
        Tricked (the class of the image it was mirrored from) or Missed (any other).

        Leaves the classifier fitted with the extra class (re-``prepare`` to localize)."""
        t0 = time.perf_counter()
        c = self.config
        rng = np.random.default_rng(self.seed)
        images, labels = training_views(graph, c, rng)
        flipped = [np.ascontiguousarray(img[:, ::-1]) for img in images]
        order = rng.permutation(len(images))
        train, test = order[: len(order) // 2], order[len(order) // 2 :]
        n = self.places(graph)
        x = self.fit_encode(images + [flipped[i] for i in train])
        y = np.concatenate([labels, np.full(len(train), n, dtype=np.int64)])
        self._fit(graph, x, y, n + 1)
        pred = np.concatenate(
            [
                self.class_scores([flipped[i] for i in test[k : k + chunk]]).argmax(1)
                for k in range(0, len(test), chunk)
            ]
        )
        correct = pred == n
        tricked = pred == labels[test]
        return {
            "test_images": int(len(test)),
            "train_images": int(len(y)),
            "classes": int(n + 1),
            "correct": float(correct.mean()),
            "tricked": float(tricked.mean()),
            "missed": float((~correct & ~tricked).mean()),
            "seconds": round(time.perf_counter() - t0, 1),
        }

    # -- one frame -------------------------------------------------------------------------
    def log_probs(self, x: np.ndarray) -> np.ndarray:
        """N × classes log-probabilities of encoded inputs."""
        with torch.no_grad():
            return torch.log_softmax(self.net(self.batch(x)), dim=1).cpu().numpy()

    def class_scores(self, images: list[np.ndarray]) -> np.ndarray:
        """N × classes log-probabilities of images."""
        return self.log_probs(self.encode(images))

    def step(self, frame: Frame) -> Prediction:
        timer = StageTimer()
        with timer("extract"):
            x = self.encode([frame.rgb])
        with timer("localize"):
            logp = self.log_probs(x)[0]
            scores = logp[self.macro_of] if self.config.classes == "macro" else logp
        return Prediction.from_scores(scores.astype(np.float32), timer.timings)
