"""The training and inference frame shared by the learned graph localizers (GRNN, GOLN, ST-GLN).

All three read a frame's CNN features and every micro node's, project both with a PCA fitted on
the training graphs' node features, and run a network over the topological graph that gives a
log-probability per micro node (softmax over the graph), optionally carrying a state from frame
to frame. They differ only in the network, which implements :class:`GraphModel`:

- ``precompute(x, batch)`` — everything that does not depend on the frame (once per sequence
  window in training, once per graph in ``prepare``);
- ``forward(x, u, batch, state, pre)`` → ``(log-probabilities N, new state)`` for every graph of
  a block-diagonal :class:`~topocli.methods.layers.graph.GraphBatch`;
- ``prepare(x, batch)`` → an object whose ``step(u, state)`` is the same computation for one
  graph with the precomputed terms, and whose ``flops_per_step()`` counts it.

Training follows the MAV paper's §III-C2 for all of them (the paper trains its baselines on the
same data): cross-entropy on each frame's ground-truth micro node, batches of sequence windows
whose graphs are stacked block-diagonally (no padding), each sequence stepped from its first
frame to its last with the state carried and truncated back-propagation every ``window``
frames, Adam with weight decay, a step learning-
rate decay, a held-out tenth of the training *scenes* giving a validation MNA per epoch, and a resumable
state in ``work_dir`` saved after every epoch (the one training loop, topocli.methods.training).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np
import torch

from topocli.api import FitReport, Localizer, Prediction, StageTimer
from topocli.core.errors import BackendError
from topocli.features.extract import FeatureSpec
from topocli.features.input_size import ImageSize, InputSize
from topocli.features.pca import PCAProjection, unit_rows
from topocli.features.provider import FeatureProvider
from topocli.features.runtime import (
    autocast,
    check_precision,
    check_training_precision,
    enable_determinism,
)
from topocli.graph.model import TopoGraph
from topocli.methods.layers.graph import GraphBatch
from topocli.methods.subgraph import SubgraphStepper
from topocli.methods.training import TrainingLoop


class GraphModel(Protocol):
    def precompute(self, x: torch.Tensor, batch: GraphBatch) -> Any: ...

    def forward(
        self, x: torch.Tensor, u: torch.Tensor, batch: GraphBatch, state: Any, pre: Any
    ) -> tuple[torch.Tensor, Any]: ...

    def prepare(self, x: torch.Tensor, batch: GraphBatch) -> Any: ...


@dataclass
class GraphTrainingConfig:
    """Fields every graph localizer has: features and training (§III-C2 of the MAV paper)."""

    backbone: str = "efficientnet-lite0"
    weights: str | None = None
    image_size: ImageSize = None  # N, "HxW" or None (the images' own size)
    feature_dim: int = 512  # PCA output
    # "none": the paper's features (neither normalised before nor after the PCA); "l2": each
    # feature vector L2-normalised before the PCA and again after it (a hypothesis, not the paper's)
    feature_norm: str = "none"
    # The paper's optimiser (§III-C2: Adam, lr 1e-4, ×0.7 every 20 of 80 epochs) with the
    # epoch count scaled to the budget and the decay steps in proportion (every epochs / 4).
    epochs: int = 20
    lr: float = 1e-4
    lr_decay: float = 0.7
    lr_step: int | None = None  # epochs between decays; None: epochs / 4, the paper's shape
    weight_decay: float = 1e-3
    batch_sequences: int = 32
    window: int = 8  # frames between truncated back-propagation steps (state carried over)
    validation: float = 0.1  # share of training *scenes* held out for the per-epoch MNA
    patience: int | None = None  # stop after this many epochs without a better validation MNA
    keep_best: bool = True  # end with the weights of the best validation epoch
    # Large maps (topocli.methods.subgraph): above subgraph_above macro nodes each step runs on the
    # subgraph_hops-hop window around the recent estimate, re-localised by node-feature search
    # when lost (best probability below lost_below, or a place outside it lost_margin more like
    # the frame than any inside; topocli.methods.subgraph); smaller graphs run whole (the
    # papers' behaviour). Inference only: a checkpoint trained on small graphs runs on large.
    subgraph_above: int = 2000
    subgraph_hops: int = 4
    lost_below: float = 0.05
    lost_margin: float = 0.1
    # mixed precision of the backbone, the network and its training (--precision): fp32, bf16,
    # fp16 (inference only); a checkpoint runs at any precision
    precision: str = "fp32"

    def __post_init__(self) -> None:
        self.feature_input()  # ValueError names a size the graph localizers cannot take
        check_precision(self.precision)
        if self.window < 1 or self.batch_sequences < 1:
            raise ValueError("window and batch_sequences must be >= 1")
        if self.epochs < 1 or (self.lr_step is not None and self.lr_step < 1):
            raise ValueError("epochs and lr_step must be >= 1")
        if not 0.0 <= self.validation < 1.0:
            raise ValueError("validation must be a share in [0, 1)")
        if self.patience is not None and self.patience < 1:
            raise ValueError("patience must be >= 1")
        if self.feature_norm not in ("none", "l2"):
            raise ValueError("feature_norm must be 'none' or 'l2'")
        if self.subgraph_above < 0 or self.subgraph_hops < 1 or not 0 <= self.lost_below < 1:
            raise ValueError("subgraph_above >= 0, subgraph_hops >= 1, 0 <= lost_below < 1")

    def feature_input(self) -> int | tuple[int, int] | None:
        """The backbone's input (``FeatureSpec.image_size``): a fixed size or the images' own."""
        return InputSize.parse(self.image_size).fixed("a graph localizer")

    @property
    def decay_step(self) -> int:
        """Epochs between learning-rate decays (the paper: a quarter of the epochs)."""
        return self.lr_step if self.lr_step is not None else max(1, round(self.epochs / 4))

    def schedule(self) -> dict[str, Any]:
        """The optimiser schedule as recorded in checkpoints, beside the paper's."""
        return {
            "optimizer": "adam",
            "lr": self.lr,
            "weight_decay": self.weight_decay,
            "lr_decay": self.lr_decay,
            "decay_every_epochs": self.decay_step,
            "epochs": self.epochs,
            "batch_sequences": self.batch_sequences,
            "window": self.window,
            "validation": "held-out scenes",
            "validation_share": self.validation,
            "patience": self.patience,
            "keep_best": self.keep_best,
            "paper": {"lr": 1e-4, "lr_decay": 0.7, "decay_every_epochs": 20, "epochs": 80},
        }


def validation_split(
    seqs: list, other_set_envs: set[str], share: float, rng: np.random.Generator
) -> tuple[list[int], list[int], list[str]]:
    """(validation, training) sequence indices and the held-out environments: a ``share`` of
    the training *scenes* (at least one when there are two or more), all their sequences, so the
    per-epoch MNA measures generalisation to unseen scenes rather than recall of seen ones.
    Scenes that no evaluation set uses are held out first (Tr-T keeps its training scenes)."""
    envs = list(dict.fromkeys(s.env_id for s in seqs))
    n_val = int(round(share * len(envs)))
    n_val = min(max(1, n_val), len(envs) - 1) if share > 0 and len(envs) >= 2 else 0
    perm = [envs[k] for k in rng.permutation(len(envs))]
    ranked = [e for e in perm if e not in other_set_envs] + [e for e in perm if e in other_set_envs]
    held = set(ranked[:n_val])
    val = [k for k, s in enumerate(seqs) if s.env_id in held]
    train = [k for k, s in enumerate(seqs) if s.env_id not in held]
    return val, train, [e for e in envs if e in held]


SUBGRAPH_FIELDS = frozenset({"subgraph_above", "subgraph_hops", "lost_below", "lost_margin"})


class GraphLocalizer(Localizer):
    """Base of the learned graph localizers; subclasses give the features and the network."""

    trainable = True
    # network, features and training on the device (GRNN's consistency module: the CPU)
    devices = frozenset({"cpu", "cuda", "mps"})
    inference_fields = SUBGRAPH_FIELDS | {"precision"}
    graph_ops: ClassVar[tuple[str, ...]] = ("mean", "gcn")  # GraphBatch operators the net uses

    def reconfigured(self) -> None:
        self.provider.set_precision(self.config.precision)

    def __init__(self, config=None, *, device="cpu", seed=0):
        super().__init__(config, device=device, seed=seed)
        enable_determinism()
        self.provider = FeatureProvider(
            self.feature_spec(), device=self.device, precision=self.config.precision
        )
        torch.manual_seed(seed)
        self.model = self.build_model().to(self.device)
        self.pca: PCAProjection | None = None
        self.prepared: Any = None
        self.windows: SubgraphStepper | None = None
        self._state: Any = None
        self._warm: dict[Path, np.ndarray] = {}

    # -- what a subclass provides -----------------------------------------------------------
    def feature_spec(self) -> FeatureSpec:
        """The CNN features the network reads (multi-level, last block, pooling grid)."""
        raise NotImplementedError

    def feature_providers(self, first_view=None) -> list[FeatureProvider]:
        return [self.provider]

    def build_model(self) -> torch.nn.Module:
        raise NotImplementedError

    def fit_extra(self, data, sets, progress) -> dict[str, Any]:
        """Training after the network's (GRNN's geometric-consistency module); train_info."""
        return {}

    # -- features ---------------------------------------------------------------------------
    def _project(self, feats: np.ndarray) -> np.ndarray:
        if self.config.feature_norm == "none":
            return self.pca.transform(feats)
        return unit_rows(self.pca.transform(unit_rows(feats)))

    def node_features(self, graph: TopoGraph) -> np.ndarray:
        return self._project(
            self.provider.for_paths([graph.view_path(i) for i in range(graph.n_micro)])
        )

    def _batch(self, graphs: list[TopoGraph], cache: dict | None = None) -> GraphBatch:
        return GraphBatch.of(graphs, cache, self.graph_ops).to(self.device)

    # -- training ---------------------------------------------------------------------------
    def fit(self, data, sets=("train",), progress=None) -> FitReport:
        c = self.config
        check_training_precision(self.name, c.precision)
        t0 = time.perf_counter()
        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        seqs = [s for s in data.sequences(list(sets)) if any(r.gt_micro >= 0 for r in s.records)]
        if not seqs:
            raise BackendError(f"{self.name}: the training sets have no frames with ground truth")
        envs = list(dict.fromkeys(s.env_id for s in seqs))
        graphs = {e: data.environments[e].graph for e in envs}
        say = progress or (lambda msg: None)
        say(f"{self.name}: features of {sum(g.n_micro for g in graphs.values())} node images")
        raw_nodes = {
            e: self.provider.for_paths([g.view_path(i) for i in range(g.n_micro)])
            for e, g in graphs.items()
        }
        # PCA fitted only on node features of the training graphs (§III-C2). A map too small
        # for feature_dim components gets as many as it has node images, said out loud and
        # recorded in the saved config.
        node_stack = np.concatenate(list(raw_nodes.values()))
        if len(node_stack) < c.feature_dim:
            say(
                f"{self.name}: only {len(node_stack)} training node images: PCA to "
                f"{len(node_stack)} dimensions instead of {c.feature_dim}"
            )
            self.config = c = replace(c, feature_dim=len(node_stack))
            torch.manual_seed(self.seed)
            self.model = self.build_model().to(self.device)
        if c.feature_norm == "l2":
            node_stack = unit_rows(node_stack)
        self.pca = PCAProjection.fit(node_stack, c.feature_dim, seed=self.seed)
        del node_stack
        dev = self.device
        nodes = {e: torch.from_numpy(self._project(f)).to(dev) for e, f in raw_nodes.items()}
        del raw_nodes
        say(f"{self.name}: features of {sum(len(s) for s in seqs)} training frames")
        frames = [
            torch.from_numpy(self._project(self.provider.for_paths([r.rgb for r in s.records]))).to(
                dev
            )
            for s in seqs
        ]
        # on the host: which frames count in the loss is known without asking the device
        targets = [np.array([r.gt_micro for r in s.records], dtype=np.int64) for s in seqs]
        # Hold out whole training scenes for validation.
        evaluated = {s.env_id for name, ss in data.sets.items() if name not in sets for s in ss}
        val, train, held = validation_split(seqs, evaluated, c.validation, rng)
        val, train = np.array(val, dtype=int), np.array(train, dtype=int)
        if held:
            say(
                f"{self.name}: validation on {len(held)} held-out training scenes ({len(val)} seq.)"
            )
        opt = torch.optim.Adam(self.model.parameters(), lr=c.lr, weight_decay=c.weight_decay)
        sched = torch.optim.lr_scheduler.StepLR(opt, step_size=c.decay_step, gamma=c.lr_decay)
        data_key = {"dataset": str(Path(data.root).resolve()), "sequences": len(seqs)}
        loop = TrainingLoop.for_backend(
            self,
            self.model,
            opt,
            data_key,
            scheduler=sched,
            patience=c.patience,
            keep_best=c.keep_best,
            say=say,
        )
        op_cache: dict = {}

        def train_epoch(epoch: int) -> dict:
            self.model.train()
            perm = np.random.default_rng(self.seed + epoch).permutation(train)
            total, count = 0.0, 0
            for b in range(0, len(perm), c.batch_sequences):
                total_b, count_b = self._train_batch(
                    [int(k) for k in perm[b : b + c.batch_sequences]],
                    seqs,
                    graphs,
                    nodes,
                    frames,
                    targets,
                    opt,
                    op_cache,
                )
                total += total_b
                count += count_b
            return {"loss": total / max(count, 1), "samples": count}

        def validate() -> float:
            return self._validate(
                [seqs[k] for k in val], [frames[k] for k in val], graphs, nodes, op_cache
            )

        run = loop.run(train_epoch, validate if len(val) else None)
        history, best_epoch = run.history, run.final_epoch
        self.train_info = {
            "sequences": len(train),
            "validation_sequences": len(val),
            "validation_environments": held,
            "environments": len(envs),
            "epochs_run": len(history),
            "best_epoch": best_epoch,
            "schedule": c.schedule(),
            # every epoch's loss, validation MNA, rate and seconds, across resumed runs (the
            # resumable state beside --out is deleted once the checkpoint is written)
            "history": history,
            "epoch_seconds_total": float(sum(h["seconds"] for h in history)),
            **self.fit_extra(data, sets, progress),
        }
        return FitReport(
            epochs=len(history),
            seconds=time.perf_counter() - t0,
            history=history,
            metrics=run.metrics,
        )

    def _train_batch(self, chunk, seqs, graphs, nodes, frames, targets, opt, op_cache):
        """One batch of whole sequences, stepped frame by frame with the state carried along;
        every ``window`` frames the loss is back-propagated and the state detached (truncated
        back-propagation through time), so training sees states as long as inference does."""
        c = self.config
        batch = self._batch([graphs[seqs[k].env_id] for k in chunk], op_cache)
        x = torch.cat([nodes[seqs[k].env_id] for k in chunk])
        lengths = np.array([len(seqs[k]) for k in chunk])
        # the batch's frames and targets as time × sequence, gathered once: a sequence that has
        # ended repeats its last frame without a target (its graph stays in the batch, it no
        # longer contributes to the loss)
        steps = int(lengths.max())
        u_all = torch.stack(
            [frames[k][torch.arange(steps, device=self.device).clamp(max=int(n_k) - 1)]
             for k, n_k in zip(chunk, lengths, strict=True)],
            dim=1,
        )  # fmt: skip
        tgt = np.full((steps, len(chunk)), -1, dtype=np.int64)
        for j, k in enumerate(chunk):
            tgt[: lengths[j], j] = targets[k]
        state, total, count = None, 0.0, 0
        for t0 in range(0, steps, c.window):
            pre = self.model.precompute(x, batch)  # frame-independent, once per window
            loss, n = 0.0, 0
            for t in range(t0, min(t0 + c.window, steps)):
                with autocast(self.device, c.precision):
                    logp, state = self.model(x, u_all[t], batch, state, pre)
                logp = logp.float()
                ok = np.flatnonzero(tgt[t] >= 0)
                if len(ok):
                    pick = torch.from_numpy(batch.offsets[ok] + tgt[t, ok]).to(self.device)
                    loss = loss - logp[pick].sum()
                    n += len(ok)
            if n:
                opt.zero_grad()
                (loss / n).backward()
                opt.step()
                total += float(loss.detach())
                count += n
            state = _detach(state)
        return total, count

    def _validate(self, seqs, frames, graphs, nodes, op_cache) -> float:
        hits, n = 0, 0
        for s, f in zip(seqs, frames, strict=True):
            g = graphs[s.env_id]
            prep = self.model.prepare(nodes[s.env_id], self._batch([g], op_cache))
            state = None
            for k, r in enumerate(s.records):
                logp, state = prep.step(f[k : k + 1], state)
                if r.gt_macro >= 0:
                    hits += int(g.macro_of[int(torch.argmax(logp))] == r.gt_macro)
                    n += 1
        self.model.train()
        return hits / max(n, 1)

    # -- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        if self.pca is None:
            raise BackendError(
                f"{self.name}: not trained (no PCA, no weights): run topocli train first"
            )
        state = {
            f"{self.name}.{k}": v.detach().cpu().numpy() for k, v in self.model.state_dict().items()
        }
        state.update(self.pca.state_dict("pca."))
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        dim = int(state["pca.components"].shape[0]) if "pca.components" in state else None
        if dim is not None and dim != self.config.feature_dim:  # fit() shrank the PCA
            self.config = replace(self.config, feature_dim=dim)
            self.model = self.build_model().to(self.device)
        prefix = f"{self.name}."
        self.model.load_state_dict(
            {
                # a copy: a checkpoint's arrays are read-only, which torch warns about
                k.removeprefix(prefix): torch.tensor(v)
                for k, v in state.items()
                if k.startswith(prefix)
            }
        )
        self.pca = PCAProjection.from_state_dict(state, "pca.")

    def init_untrained(self) -> None:
        """Random orthonormal projection in place of the PCA (benchmarks only)."""
        if self.pca is not None:
            return
        dim = self.provider.extractor.forward(np.zeros((1, 64, 64, 3), np.uint8)).shape[1]
        rng = np.random.default_rng(self.seed)
        q, _ = np.linalg.qr(rng.normal(size=(dim, self.config.feature_dim)))
        self.pca = PCAProjection(
            np.zeros(dim, np.float32),
            q.T.astype(np.float32),
            np.full(self.config.feature_dim, 1.0 / self.config.feature_dim, np.float32),
        )

    def flops_per_step(self) -> int | None:
        return self.prepared.flops_per_step() if self.prepared is not None else None

    # -- inference --------------------------------------------------------------------------
    def prepare(self, graph: TopoGraph) -> None:
        if self.pca is None:
            raise BackendError(f"{self.name}: not trained: run topocli train or give a checkpoint")
        x = self.node_features(graph)
        self.graph = graph
        self.windows = None
        if graph.n_macro > self.config.subgraph_above:
            self.prepared = None
            self.windows = SubgraphStepper(
                graph,
                x,
                lambda sub, rows: self.model.prepare(rows, self._batch([sub])),
                self.config,
                self.seed,
                self.device,
            )
        else:
            x_t = torch.from_numpy(x).to(self.device)
            self.prepared = self.model.prepare(x_t, self._batch([graph]))
        self.reset()

    def reset(self) -> None:
        self._state = None
        if self.windows is not None:
            self.windows.reset()

    def warm(self, seq) -> None:
        feats = self._project(self.provider.for_paths([r.rgb for r in seq.records]))
        self._warm = {r.rgb.resolve(): feats[k : k + 1] for k, r in enumerate(seq.records)}

    def frame_features(self, frame) -> np.ndarray:
        key = frame.path.resolve() if frame.path is not None else None
        if key in self._warm:
            return self._warm[key]
        return self._project(self.provider.for_frame(frame.rgb, frame.path))

    def network_step(self, frame, timer: StageTimer) -> tuple[np.ndarray, np.ndarray]:
        """Features and one step of the network: (the micro ids it ran on — every node, or a
        large map's window — and their probabilities)."""
        with timer("extract"):
            u = torch.from_numpy(self.frame_features(frame)).to(self.device)
        with timer("localize"):
            if self.windows is not None:
                return self.windows.step(u)
            logp, self._state = self.prepared.step(u, self._state)
            return np.arange(self.graph.n_micro), logp.exp().cpu().numpy().astype(np.float64)

    def step(self, frame) -> Prediction:
        timer = StageTimer()
        ids, p = self.network_step(frame, timer)
        return Prediction.from_candidates(ids, p, self.graph.n_micro, timer.timings)

    def search_info(self) -> dict[str, Any] | None:
        if self.windows is None:
            return None
        return {
            "subgraph_hops": self.config.subgraph_hops,
            "macro_nodes": self.graph.n_macro,
            "relocalisations": self.windows.relocalisations,
            "steps": self.windows.steps,
        }


class PreparedModel:
    """A network's step on one graph with its :meth:`precompute` terms computed once: the
    generic ``prepare`` of a :class:`GraphModel` (GRNN has its own, fused further)."""

    def __init__(self, model: torch.nn.Module, x: torch.Tensor, batch: GraphBatch):
        model.eval()
        self.model, self.x, self.batch = model, x, batch
        with torch.inference_mode():
            self.pre = model.precompute(x, batch)
        self._flops: int | None = None

    @torch.inference_mode()
    def step(self, u: torch.Tensor, state: Any = None) -> tuple[torch.Tensor, Any]:
        return self.model(self.x, u, self.batch, state, self.pre)

    def flops_per_step(self) -> int:
        """A step from a non-initial state (a recurrent network's state products included)."""
        if self._flops is None:
            u = torch.zeros(1, self.x.shape[1], device=self.x.device)
            _, state = self.step(u, None)
            self._flops = count_flops(self.step, u, state)
        return self._flops


def _detach(state: Any) -> Any:
    """A recurrent state (tensor, tuple of tensors or None) cut from the autograd graph."""
    if isinstance(state, torch.Tensor):
        return state.detach()
    if isinstance(state, tuple):
        return tuple(_detach(s) for s in state)
    return state


def count_flops(fn, *args) -> int:
    """Floating-point operations of ``fn(*args)`` (dense products, as torch's FlopCounterMode
    counts them: 2 per multiply-add; sparse products are not counted)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn(*args)
    return int(counter.get_total_flops())
