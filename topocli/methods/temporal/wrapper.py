"""The frame of every temporal wrapper (docs/architecture.md, 'Temporal wrappers'): a Localizer
around another one that does all the image work, training, weights and checkpoints, and
re-scores its per-frame predictions using only frames up to the current one. Subclasses
implement :meth:`fuse` (and, for state that a new map or sequence must clear, :meth:`clear`)."""

from __future__ import annotations

import abc
from dataclasses import asdict

import numpy as np

from topocli.api import Localizer, Prediction, StageTimer
from topocli.data.model import Frame
from topocli.graph.model import TopoGraph


class ScoreWrapper(Localizer):
    """``inner`` + a streaming re-scoring of its scores; the row name is ``inner+<name>``."""

    name = "wrapper"
    temporal = True

    def __init__(self, inner: Localizer, config=None):
        super().__init__(config, device=inner.device, seed=inner.seed)
        self.inner = inner
        self.name = f"{inner.name}+{type(self).name}"
        self.modalities = inner.modalities
        self.trainable = inner.trainable
        self.variant = inner.variant

    # -- what a subclass does -----------------------------------------------------------------
    def clear(self) -> None:  # noqa: B027 - stateless re-scorers need nothing
        """Forget the frames seen so far (a new sequence or map begins)."""

    @abc.abstractmethod
    def fuse(self, scores: np.ndarray, frame: Frame) -> np.ndarray:
        """The re-scored vector (one value per micro node, higher is better) for this frame."""

    # -- delegated to the inner backend -------------------------------------------------------
    @property
    def needs_training(self) -> bool:
        return self.inner.needs_training

    def feature_providers(self, first_view=None) -> list:
        return self.inner.feature_providers(first_view)

    def config_doc(self) -> dict:
        return {**self.inner.config_doc(), self.name.rsplit("+", 1)[-1]: asdict(self.config)}

    def fit(self, data, sets=("train",), progress=None):
        self.inner.work_dir = self.work_dir
        report = self.inner.fit(data, sets, progress)
        self.train_info = self.inner.train_info
        return report

    def training_key(self) -> tuple:
        return self.inner.training_key()

    def init_untrained(self) -> None:
        self.inner.init_untrained()

    def flops_per_step(self) -> int | None:
        return self.inner.flops_per_step()

    def search_info(self):
        return self.inner.search_info()

    def state_dict(self) -> dict[str, np.ndarray]:
        return self.inner.state_dict()

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.inner.load_state_dict(state)

    def save(self, path, metrics=None, overwrite=True):
        """The inner backend's checkpoint; the wrapper is applied again when a spec is parsed."""
        return self.inner.save(path, metrics=metrics, overwrite=overwrite)

    @classmethod
    def load(cls, path, device="cpu"):
        from topocli.core.errors import BackendError

        raise BackendError(
            f"a +{cls.name} checkpoint is its inner backend's: load that backend, then wrap it"
        )

    def prepare(self, graph: TopoGraph) -> None:
        self.inner.prepare(graph)
        self.clear()

    def warm(self, seq) -> None:
        self.inner.warm(seq)

    def reset(self) -> None:
        self.inner.reset()
        self.clear()

    def step(self, frame: Frame) -> Prediction:
        pred = self.inner.step(frame)
        timer = StageTimer()
        with timer("localize"):
            fused = self.fuse(pred.scores, frame)
        timings = dict(pred.timings)
        timings["localize"] = timings.get("localize", 0.0) + timer.timings["localize"]
        return Prediction.from_scores(fused, timings)
