"""The one training loop of every trainable backend: epochs, an optional validation metric
after each (the best epoch's weights kept, early stopping after ``patience`` epochs without a
better one), a learning-rate schedule, and a resumable state in one file, seeded.

A backend hands it the module it trains, the optimiser (and scheduler), and a function that
trains one epoch; the loop times the epochs, records each one's loss, rate and seconds, keeps
the best weights, logs, and after every epoch writes the state a killed run resumes from:
model, optimiser, scheduler, best weights, the backend's numpy generator and torch's global
generator (and, training on a GPU, that device's generator), with the record of how far it got, renamed into place as one file
(``work_dir/NAME-train.safetensors``). A state of another configuration, seed or dataset, or
a file this version did not write, is ignored and training starts afresh.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from contextvars import ContextVar
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from topocli.core.storage import write_with_atomic

STATE_KEY = "topocli_train_state"

# what every epoch of the loops run inside :func:`around_each_epoch` runs in, and which loops
_AROUND_EPOCH: ContextVar[tuple[Callable[[int], AbstractContextManager], str | None] | None] = (
    ContextVar("topocli_around_epoch", default=None)
)


@contextmanager
def around_each_epoch(
    wrap: Callable[[int], AbstractContextManager], loop: str | None = None
) -> Iterator[None]:
    """Run each epoch (0-based ``epoch``) of the training loops started inside this block in
    the context manager ``wrap(epoch)`` returns: how ``topocli bench --train`` counts the
    FLOPs of one epoch without touching a backend's code. ``loop`` names the one loop to wrap
    (a backend's own, named as the backend); the others run bare — GRNN's fit, for one, also
    trains its GC module's NetVLAD in a loop of its own, whose epochs are not GRNN's."""
    token = _AROUND_EPOCH.set((wrap, loop))
    try:
        yield
    finally:
        _AROUND_EPOCH.reset(token)


@dataclass
class TrainingResult:
    """What the loop did: every epoch's record (resumed ones included), the epoch whose
    weights the module ends with, and the best validation record (``None`` without one)."""

    history: list[dict[str, Any]] = field(default_factory=list)
    final_epoch: int = 0
    best: dict[str, Any] | None = None

    @property
    def metrics(self) -> dict[str, float]:
        if self.best is None:
            return {}
        return {k: v for k, v in self.best.items() if k != "epoch"}


class TrainingLoop:
    """Train ``module`` for ``epochs`` epochs (see the module docstring).

    ``key`` is what a resumable state must match (:func:`state_key`: the backend's config
    without ``epochs``, the data it trains on); a config field the state lacks (added since it
    was saved) counts as its default in ``defaults``; ``rng`` is the backend's numpy
    generator, whose state is saved and restored with the weights; ``validate`` returns the
    metric named ``metric`` (higher is better) after an epoch.
    """

    def __init__(
        self,
        name: str,
        module: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        *,
        epochs: int,
        seed: int,
        key: dict[str, Any],
        defaults: dict[str, Any] | None = None,
        scheduler: Any = None,
        state_path: Path | None = None,
        rng: np.random.Generator | None = None,
        metric: str = "val_mna",
        metric_label: str = "validation MNA",
        patience: int | None = None,
        keep_best: bool = True,
        say: Callable[[str], None] | None = None,
    ):
        self.name = name
        self.module = module
        self.opt = optimizer
        self.sched = scheduler
        self.epochs = epochs
        self.seed = seed
        self.key = json.loads(json.dumps(key))  # as a saved record reads back
        self.defaults = json.loads(json.dumps(defaults or {}))
        self.state_path = state_path
        self.rng = rng
        self.metric = metric
        self.metric_label = metric_label
        self.patience = patience
        self.keep_best = keep_best
        self.say = say or (lambda msg: None)
        self.history: list[dict[str, Any]] = []
        self._best: dict[str, Any] | None = None  # epoch, metric value, weights

    @classmethod
    def for_backend(
        cls,
        backend: Any,
        module: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        data: dict[str, Any],
        **kw: Any,
    ) -> TrainingLoop:
        """The loop of a backend's ``fit``: named, seeded and keyed by the backend (its config
        and ``data``, what it trains on), its state in the backend's ``work_dir`` (set by
        ``topocli train``; none otherwise), its epochs the config's unless given."""
        key, defaults = state_key(backend.config, data)
        work_dir = backend.work_dir
        kw.setdefault("epochs", backend.config.epochs)
        return cls(
            backend.name,
            module,
            optimizer,
            seed=backend.seed,
            key=key,
            defaults=defaults,
            state_path=None if work_dir is None else work_dir / f"{backend.name}-train.safetensors",
            **kw,
        )

    # -- the loop ---------------------------------------------------------------------------
    def run(
        self,
        train_epoch: Callable[[int], dict[str, Any]],
        validate: Callable[[], float] | None = None,
    ) -> TrainingResult:
        """``train_epoch(epoch)`` (0-based) trains one epoch and returns its record (at least
        ``loss``); ``validate()`` is called after each epoch when given."""
        start = self.resume()
        around = _AROUND_EPOCH.get()
        mine = around is not None and around[1] in (None, self.name)
        wrap = around[0] if mine else (lambda epoch: nullcontext())
        for epoch in range(start, self.epochs):
            if self.stopped():
                break
            t0 = time.perf_counter()
            with wrap(epoch):
                out = train_epoch(epoch)  # sets the module's train / eval modes itself
            rec = {"epoch": epoch + 1, "loss": float(out.pop("loss"))}
            rec["seconds"] = time.perf_counter() - t0
            rec["lr"] = self.opt.param_groups[0]["lr"]  # the rate this epoch trained with
            rec.update(out)
            if self.sched is not None:
                self.sched.step()
            if validate is not None:
                rec[self.metric] = float(validate())
                if self._best is None or rec[self.metric] > self._best[self.metric]:
                    self._best = {
                        "epoch": rec["epoch"],
                        self.metric: rec[self.metric],
                        "state": {
                            k: v.detach().clone() for k, v in self.module.state_dict().items()
                        },
                    }
            self.history.append(rec)
            self.say(self._line(rec))
            self.save()
        final = len(self.history)
        if self.keep_best and self._best is not None:
            self.module.load_state_dict(self._best["state"])
            final = self._best["epoch"]
            if final != len(self.history):
                self.say(f"{self.name}: keeping epoch {final} (best {self.metric_label})")
        best = None if self._best is None else {k: v for k, v in self._best.items() if k != "state"}
        return TrainingResult(self.history, final, best)

    def stopped(self) -> bool:
        """Early stopping: ``patience`` epochs in a row without a better validation metric."""
        if self.patience is None or self._best is None:
            return False
        return len(self.history) - self._best["epoch"] >= self.patience

    def _line(self, rec: dict[str, Any]) -> str:
        extra = "".join(
            f", {k} {v}"
            for k, v in rec.items()
            if k not in ("epoch", "loss", "seconds", "lr", self.metric)
        )
        if self.metric in rec:
            extra += f", {self.metric_label} {rec[self.metric]:.3f}"
        return (
            f"{self.name} epoch {rec['epoch']}/{self.epochs}: loss {rec['loss']:.4f}{extra} "
            f"({rec['seconds']:.0f} s)"
        )

    # -- the resumable state ----------------------------------------------------------------
    def _record(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "seed": self.seed,
            "epoch": len(self.history),
            "history": self.history,
            "best": None
            if self._best is None
            else {k: v for k, v in self._best.items() if k != "state"},
            "scheduler": None if self.sched is None else self.sched.state_dict(),
            "rng": None if self.rng is None else self.rng.bit_generator.state,
        }

    def save(self) -> None:
        """Write the state after an epoch (nothing without a ``state_path``)."""
        if self.state_path is None:
            return
        from safetensors.torch import save_file

        tensors = {
            f"model.{k}": v.detach().cpu().contiguous() for k, v in self.module.state_dict().items()
        }
        for pid, st in self.opt.state_dict()["state"].items():
            for name, v in st.items():
                if v is not None:
                    tensors[f"opt.{pid}.{name}"] = torch.as_tensor(v, device="cpu").contiguous()
        if self._best is not None:
            tensors.update(
                {f"best.{k}": v.cpu().contiguous() for k, v in self._best["state"].items()}
            )
        tensors["torch_rng"] = torch.get_rng_state()
        cuda = self._cuda_device()
        if cuda is not None:  # dropout on a GPU draws from that device's generator
            tensors["cuda_rng"] = torch.cuda.get_rng_state(cuda)
        meta = {STATE_KEY: json.dumps(self._record())}
        self.state_path.parent.mkdir(parents=True, exist_ok=True)
        write_with_atomic(self.state_path, lambda tmp: save_file(tensors, str(tmp), metadata=meta))

    def _cuda_device(self) -> torch.device | None:
        """The CUDA device the module trains on, or None (CPU, MPS, no parameters)."""
        p = next(iter(self.module.parameters()), None)
        return p.device if p is not None and p.device.type == "cuda" else None

    def _their_key(self, doc: dict[str, Any]) -> dict[str, Any]:
        # a state of the graph localizers' earlier loop kept config and data at the top level
        key = (
            doc["key"]
            if "key" in doc
            else {"config": {**doc["config"], "epochs": None}, "data": doc["data"]}
        )
        theirs = dict(key.get("config", {}))
        for k in self.key.get("config", {}).keys() - theirs.keys():
            theirs[k] = self.defaults.get(k)
        return {**key, "config": theirs}

    def resume(self) -> int:
        """Load a matching state and return the number of epochs it holds (0: start afresh)."""
        path = self.state_path
        if path is None or not path.is_file():
            return 0
        from safetensors import SafetensorError, safe_open
        from safetensors.torch import load_file

        try:
            with safe_open(str(path), framework="pt") as fh:
                doc = json.loads((fh.metadata() or {})[STATE_KEY])
            same = (self._their_key(doc), doc["seed"]) == (self.key, self.seed)
        except (OSError, ValueError, KeyError, TypeError, AttributeError, SafetensorError):
            return 0  # not a state this version wrote (or damaged): start afresh
        if not same:
            return 0  # another configuration's state: start afresh
        tensors = load_file(str(path))
        self.module.load_state_dict(
            {k.removeprefix("model."): v for k, v in tensors.items() if k.startswith("model.")}
        )
        osd = self.opt.state_dict()
        for group in osd["param_groups"]:
            for pid in group["params"]:
                st = {
                    k.split(".", 2)[2]: v for k, v in tensors.items() if k.startswith(f"opt.{pid}.")
                }
                if st:
                    osd["state"][pid] = st
        self.opt.load_state_dict(osd)
        if self.sched is not None and doc.get("scheduler") is not None:
            self.sched.load_state_dict(doc["scheduler"])
            # The scheduler's state does not set the optimiser's rate: do it (the decayed rate).
            for group, lr in zip(self.opt.param_groups, self.sched.get_last_lr(), strict=True):
                group["lr"] = lr
        if self.rng is not None and doc.get("rng") is not None:
            self.rng.bit_generator.state = doc["rng"]
        if "torch_rng" in tensors:
            torch.set_rng_state(tensors["torch_rng"])
        cuda = self._cuda_device()
        if cuda is not None and "cuda_rng" in tensors:
            torch.cuda.set_rng_state(tensors["cuda_rng"], cuda)
        self.history.extend(doc["history"])
        if doc.get("best"):
            self._best = {
                **doc["best"],
                "state": {
                    k.removeprefix("best."): v for k, v in tensors.items() if k.startswith("best.")
                },
            }
        return int(doc["epoch"])


def minibatch_epoch(
    order: np.ndarray, batch_size: int, loss_of: Callable[[np.ndarray], torch.Tensor], opt
) -> dict[str, float]:
    """One epoch of optimiser steps over ``order`` in batches (``loss_of(indices)`` is a batch's
    mean loss): the record with the epoch's mean loss over its samples and their number."""
    total = 0.0
    for start in range(0, len(order), batch_size):
        idx = order[start : start + batch_size]
        loss = loss_of(idx)
        opt.zero_grad()
        loss.backward()
        opt.step()
        total += float(loss.detach()) * len(idx)
    return {"loss": total / max(len(order), 1), "samples": len(order)}


def state_key(config: Any, data: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(key, defaults) for a backend's :class:`TrainingLoop`: a resumable state must match its
    config fields but the epoch count (a longer run may extend a shorter one) and the data it
    trains on; ``defaults`` are the config class's defaults."""
    from dataclasses import asdict

    key = {"config": {**asdict(config), "epochs": None}, "data": data}
    return key, {**asdict(type(config)()), "epochs": None}
