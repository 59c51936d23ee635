"""``grnn``: the graph recurrent topological localizer of 000_e5fb82e85a2544a6.txt (the MAV paper).

Per frame: multi-level features of the image (PCA to 512) enter a graph network over the
topological map (spatial correlation, Alg. 1–3), a GCN carries a graph state across frames
(temporal correlation, Eq. 2), a linear layer and a softmax over all micro nodes give the node
probabilities (Eq. 3), and the top-5 micro nodes are re-ranked by the probability times their
geometric consistency with the frame (§III-B5; the shared module of ``topocli.rerank``, on its
own NetVLAD trained as in Patch-NetVLAD).

Variants — the rows of Tables I and II:

- ``grnn`` (w/ GC, RANSAC), ``grnn:sgc`` (w/ s-GC, rapid spatial scoring), ``grnn:nogc``;
- ablations ``grnn:nomlf`` (last-block features instead of MLF), ``grnn:notc`` (no temporal
  module), ``grnn:base`` (neither, no GC: Table II's first row), ``grnn:tc`` (TC only),
  ``grnn:mlf`` (MLF only).

Training (§III-C2): cross-entropy on the ground-truth micro node of each frame, batches of 32
sequence windows (graphs of different sizes stacked block-diagonally, no padding), Adam with
weight decay 0.001, learning rate 1e-4 × 0.7 every 20 epochs, on cached features; a held-out tenth
of the training sequences gives a validation MNA per epoch; the training state is saved every
epoch when a work directory is set, and a rerun resumes from it.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from topocli.backend import FitReport, Localizer, Prediction, StageTimer
from topocli.errors import BackendError
from topocli.features.extract import FeatureSpec
from topocli.features.pca import PCAProjection
from topocli.features.provider import FeatureProvider
from topocli.graph.model import TopoGraph
from topocli.nn.graph import GraphBatch
from topocli.nn.netvlad_retrieval import NetVLADBase, NetVLADConfig
from topocli.rerank.verifier import GeometricVerifier, RerankConfig
from topocli.storage import write_json_atomic, write_with_atomic
from topocli_grnn.model import GRNN, PreparedGraph


@dataclass
class GRNNConfig:
    # features (§III-B1)
    backbone: str = "efficientnet-lite0"
    weights: str | None = None
    mlf: bool = True  # multi-level features; False: the last block only (Table II ablation)
    image_size: int | None = None  # None: the images' own size
    feature_dim: int = 512  # PCA output
    # network (§III-B2 – B4, sizes of §III-C2)
    hidden: int = 512
    phi_v_out: int = 256  # §III-B2 says 256, §III-C2 128; 256 makes Φ^{v,u}'s 1280 inputs add up
    dropout: float = 0.2
    temporal: bool = True  # TC: the temporal-correlation module
    # re-ranking (§III-B5)
    rerank: str = "gc"  # "gc" (RANSAC), "sgc" (rapid spatial scoring) or "none"
    rerank_top: int = 5
    gc_backbone: str = "efficientnet-lite0"
    gc_stage: str = "block15"
    gc_image_size: int = 256
    gc_pca_dim: int = 512
    gc_train: bool = True  # train the GC module's NetVLAD (as Patch-NetVLAD does) or k-means only
    gc_epochs: int = 8
    # training (§III-C2)
    epochs: int = 20
    lr: float = 1e-4
    lr_decay: float = 0.7
    lr_step: int = 20  # epochs between decays
    weight_decay: float = 1e-3
    batch_sequences: int = 32
    window: int = 8  # frames per training sequence window (truncated back-propagation)
    validation: float = 0.1  # share of training sequences held out for the per-epoch MNA

    def __post_init__(self) -> None:
        if self.rerank not in ("gc", "sgc", "none"):
            raise ValueError("rerank must be 'gc', 'sgc' or 'none'")
        if self.window < 1 or self.batch_sequences < 1:
            raise ValueError("window and batch_sequences must be >= 1")


class GRNNLocalizer(Localizer):
    name = "grnn"
    modalities = frozenset({"rgb"})
    temporal = True
    trainable = True
    Config = GRNNConfig
    variants = {
        "sgc": {"rerank": "sgc"},
        "nogc": {"rerank": "none"},
        "nomlf": {"mlf": False},
        "notc": {"temporal": False, "rerank": "none", "gc_train": False},
        "mlf": {"temporal": False, "rerank": "none", "gc_train": False},
        "tc": {"mlf": False, "rerank": "none", "gc_train": False},
        "base": {"mlf": False, "temporal": False, "rerank": "none", "gc_train": False},
    }
    inference_fields = frozenset({"rerank", "rerank_top"})

    def __init__(self, config=None, *, device="cpu", seed=0):
        super().__init__(config, device=device, seed=seed)
        c = self.config
        self.provider = FeatureProvider(
            FeatureSpec(
                backbone=c.backbone,
                weights=c.weights,
                layers=("mlf",) if c.mlf else ("last",),
                image_size=c.image_size,
            )
        )
        torch.manual_seed(seed)
        self.model = GRNN(c.feature_dim, c.hidden, c.phi_v_out, c.dropout, c.temporal)
        self.pca: PCAProjection | None = None
        self.gc = NetVLADBase(
            NetVLADConfig(
                stage=c.gc_stage,
                image_size=c.gc_image_size,
                pca_dim=c.gc_pca_dim,
                train=c.gc_train,
                epochs=c.gc_epochs,
                backbone=c.gc_backbone,
            ),
            seed=seed,
        )
        self._z: torch.Tensor | None = None
        self._warm: dict[Path, np.ndarray] = {}

    # -- features ---------------------------------------------------------------------------
    def _project(self, feats: np.ndarray) -> np.ndarray:
        return self.pca.transform(feats)

    def node_features(self, graph: TopoGraph) -> np.ndarray:
        return self._project(
            self.provider.for_paths([graph.view_path(i) for i in range(graph.n_micro)])
        )

    # -- training ---------------------------------------------------------------------------
    def fit(self, data, sets=("train",), progress=None) -> FitReport:
        c = self.config
        t0 = time.perf_counter()
        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        seqs = [s for s in data.sequences(list(sets)) if any(r.gt_micro >= 0 for r in s.records)]
        if not seqs:
            raise BackendError("grnn: the training sets have no frames with ground truth")
        envs = list(dict.fromkeys(s.env_id for s in seqs))
        graphs = {e: data.environments[e].graph for e in envs}
        say = progress or (lambda msg: None)
        say(f"grnn: features of {sum(g.n_micro for g in graphs.values())} node images")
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
                f"grnn: only {len(node_stack)} training node images: PCA to {len(node_stack)} "
                f"dimensions instead of {c.feature_dim}"
            )
            self.config = c = replace(c, feature_dim=len(node_stack))
            torch.manual_seed(self.seed)
            self.model = GRNN(c.feature_dim, c.hidden, c.phi_v_out, c.dropout, c.temporal)
        self.pca = PCAProjection.fit(node_stack, c.feature_dim, seed=self.seed)
        del node_stack
        nodes = {e: torch.from_numpy(self._project(f)) for e, f in raw_nodes.items()}
        del raw_nodes
        say(f"grnn: features of {sum(len(s) for s in seqs)} training frames")
        frames = [
            torch.from_numpy(self._project(self.provider.for_paths([r.rgb for r in s.records])))
            for s in seqs
        ]
        targets = [torch.tensor([r.gt_micro for r in s.records]) for s in seqs]
        # Hold out whole sequences for validation.
        order = rng.permutation(len(seqs))
        n_val = int(round(c.validation * len(seqs))) if len(seqs) > 1 else 0
        val, train = order[:n_val], order[n_val:]
        windows = [
            (k, s) for k in train for s in range(0, len(seqs[k]), c.window)
        ]  # (sequence, first frame)
        opt = torch.optim.Adam(self.model.parameters(), lr=c.lr, weight_decay=c.weight_decay)
        sched = torch.optim.lr_scheduler.StepLR(opt, step_size=c.lr_step, gamma=c.lr_decay)
        history: list[dict] = []
        self._data_key = {"dataset": str(Path(data.root).resolve()), "sequences": len(seqs)}
        start_epoch = self._resume(opt, sched, history)
        op_cache: dict = {}
        for epoch in range(start_epoch, c.epochs):
            te = time.perf_counter()
            self.model.train()
            perm = np.random.default_rng(self.seed + epoch).permutation(len(windows))
            total, count = 0.0, 0
            for b in range(0, len(perm), c.batch_sequences):
                chunk = [windows[i] for i in perm[b : b + c.batch_sequences]]
                gs = [graphs[seqs[k].env_id] for k, _ in chunk]
                batch = GraphBatch.of(gs, op_cache)
                x = torch.cat([nodes[seqs[k].env_id] for k, _ in chunk])
                offsets = torch.from_numpy(batch.offsets[:-1])
                z, loss, n = None, 0.0, 0
                pre = self.model.precompute(x, batch)  # frame-independent, once per window
                for t in range(c.window):
                    alive = [
                        j for j, (k, s) in enumerate(chunk) if s + t < len(seqs[k])
                    ]  # windows at a sequence end stop contributing, their graphs stay
                    if not alive:
                        break
                    u = torch.stack([frames[k][min(s + t, len(seqs[k]) - 1)] for k, s in chunk])
                    logp, z = self.model(x, u, batch, z, pre)
                    tgt = torch.tensor(
                        [int(targets[k][s + t]) if s + t < len(seqs[k]) else -1 for k, s in chunk]
                    )
                    ok = tgt >= 0
                    if ok.any():
                        loss = loss - logp[(offsets + tgt.clamp(min=0))[ok]].sum()
                        n += int(ok.sum())
                if n:
                    opt.zero_grad()
                    (loss / n).backward()
                    opt.step()
                    total += float(loss.detach())
                    count += n
            sched.step()
            rec = {
                "epoch": epoch + 1,
                "loss": total / max(count, 1),
                "seconds": time.perf_counter() - te,
            }
            if len(val):
                rec["val_mna"] = self._validate(
                    [seqs[k] for k in val], [frames[k] for k in val], graphs, nodes, op_cache
                )
            history.append(rec)
            extra = f", validation MNA {rec['val_mna']:.3f}" if "val_mna" in rec else ""
            say(
                f"grnn epoch {epoch + 1}/{c.epochs}: loss {rec['loss']:.4f}{extra} ({rec['seconds']:.0f} s)"
            )
            self._save_state(opt, sched, history)
        gc_report = None
        if c.rerank != "none" or c.gc_train:
            say("grnn: training the geometric-consistency module's NetVLAD")
            gc_report = self.gc.fit(data, sets, progress)
        self.train_info = {
            "sequences": len(train),
            "validation_sequences": len(val),
            "environments": len(envs),
            "gc_seconds": gc_report.seconds if gc_report else 0.0,
        }
        metrics = (
            {"val_mna": history[-1]["val_mna"]} if history and "val_mna" in history[-1] else {}
        )
        return FitReport(
            epochs=len(history), seconds=time.perf_counter() - t0, history=history, metrics=metrics
        )

    def _validate(self, seqs, frames, graphs, nodes, op_cache) -> float:
        hits, n = 0, 0
        for s, f in zip(seqs, frames, strict=True):
            g = graphs[s.env_id]
            prep = PreparedGraph(self.model, nodes[s.env_id], GraphBatch.of([g], op_cache))
            z = None
            for k, r in enumerate(s.records):
                logp, z = prep.step(f[k : k + 1], z)
                if r.gt_macro >= 0:
                    hits += int(g.macro_of[int(torch.argmax(logp))] == r.gt_macro)
                    n += 1
        self.model.train()
        return hits / max(n, 1)

    # Resumable training state (model, optimiser, scheduler, history) in ``self.work_dir``,
    # which ``topocli train`` sets; a state of another configuration or dataset is ignored.
    def _state_paths(self) -> tuple[Path, Path] | None:
        if self.work_dir is None:
            return None
        return self.work_dir / "grnn-train.safetensors", self.work_dir / "grnn-train.json"

    def _save_state(self, opt, sched, history) -> None:
        paths = self._state_paths()
        if paths is None:
            return
        from safetensors.torch import save_file

        self.work_dir.mkdir(parents=True, exist_ok=True)
        tensors = {
            f"model.{k}": v.detach().contiguous() for k, v in self.model.state_dict().items()
        }
        osd = opt.state_dict()
        for pid, st in osd["state"].items():
            for name, v in st.items():
                tensors[f"opt.{pid}.{name}"] = torch.as_tensor(v).contiguous()
        write_with_atomic(paths[0], lambda tmp: save_file(tensors, str(tmp)))
        doc = {
            "config": asdict(self.config),
            "seed": self.seed,
            "data": self._data_key,
            "epoch": len(history),
            "history": history,
            "scheduler": sched.state_dict(),
        }  # the PCA is not stored: fit() refits it deterministically before resuming
        write_json_atomic(paths[1], doc)

    def _resume(self, opt, sched, history) -> int:
        paths = self._state_paths()
        if paths is None or not all(p.is_file() for p in paths):
            return 0
        from safetensors.torch import load_file

        doc = json.loads(paths[1].read_text())
        # Any configuration but the epoch count must match (a longer run may extend a shorter).
        mine = {**asdict(self.config), "epochs": None}
        same = ({**doc.get("config", {}), "epochs": None}, doc.get("seed"), doc.get("data"))
        if same != (mine, self.seed, self._data_key):
            return 0  # another configuration's state: start afresh
        tensors = load_file(str(paths[0]))
        self.model.load_state_dict(
            {k.removeprefix("model."): v for k, v in tensors.items() if k.startswith("model.")}
        )
        osd = opt.state_dict()
        for pid in range(len(osd["param_groups"][0]["params"])):
            st = {k.split(".", 2)[2]: v for k, v in tensors.items() if k.startswith(f"opt.{pid}.")}
            if st:
                osd["state"][pid] = st
        opt.load_state_dict(osd)
        sched.load_state_dict(doc["scheduler"])
        history.extend(doc["history"])
        return int(doc["epoch"])

    # -- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        if self.pca is None:
            raise BackendError("grnn: not trained (no PCA, no weights): run topocli train first")
        state = {f"grnn.{k}": v.detach().numpy() for k, v in self.model.state_dict().items()}
        state.update(self.pca.state_dict("pca."))
        state.update({f"gc.{k}": v for k, v in self.gc.state_dict().items()})
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        dim = int(state["pca.components"].shape[0]) if "pca.components" in state else None
        if dim is not None and dim != self.config.feature_dim:  # fit() shrank the PCA
            c = self.config = replace(self.config, feature_dim=dim)
            self.model = GRNN(c.feature_dim, c.hidden, c.phi_v_out, c.dropout, c.temporal)
        self.model.load_state_dict(
            {
                k.removeprefix("grnn."): torch.as_tensor(v)
                for k, v in state.items()
                if k.startswith("grnn.")
            }
        )
        self.pca = PCAProjection.from_state_dict(state, "pca.")
        gc = {k.removeprefix("gc."): v for k, v in state.items() if k.startswith("gc.")}
        if gc:
            self.gc.load_state_dict(gc)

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
        prepared = getattr(self, "prepared", None)
        return prepared.flops_per_step() if prepared is not None else None

    # -- inference --------------------------------------------------------------------------
    def prepare(self, graph: TopoGraph) -> None:
        if self.pca is None:
            raise BackendError("grnn: not trained: run topocli train or give a checkpoint")
        x = torch.from_numpy(self.node_features(graph))
        self.graph = graph
        self.prepared = PreparedGraph(self.model, x, GraphBatch.of([graph]))
        if self.config.rerank != "none":
            self.gc.prepare(graph)
            c = self.gc.config
            self.verifier = GeometricVerifier(
                self.gc.layer,
                self.gc.map_shape,
                c.image_size / self.gc.map_shape[1],
                RerankConfig(scorer="ransac" if self.config.rerank == "gc" else "rapid"),
                self.gc.pca_mean,
                self.gc.pca_proj,
            )
            self.verifier.prepare(self.gc.db_maps.reshape(-1, *self.gc.map_shape))
        self.reset()

    def reset(self) -> None:
        self._z = None

    def warm(self, seq) -> None:
        feats = self._project(self.provider.for_paths([r.rgb for r in seq.records]))
        self._warm = {r.rgb.resolve(): feats[k : k + 1] for k, r in enumerate(seq.records)}
        if self.config.rerank != "none":
            self.gc.warm(seq)

    def frame_features(self, frame) -> np.ndarray:
        key = frame.path.resolve() if frame.path is not None else None
        if key in self._warm:
            return self._warm[key]
        return self._project(self.provider.for_frame(frame.rgb, frame.path))

    def step(self, frame) -> Prediction:
        timer = StageTimer()
        with timer("extract"):
            u = torch.from_numpy(self.frame_features(frame))
        with timer("localize"):
            logp, self._z = self.prepared.step(u, self._z)
            p = logp.exp().numpy().astype(np.float64)
        if self.config.rerank == "none":
            return Prediction.from_scores(p, timer.timings)
        with timer("rerank"):
            n = min(self.config.rerank_top, len(p))
            cand = np.argsort(-p, kind="stable")[:n]
            qmap = self.gc.query_map(frame)[0].reshape(self.gc.map_shape)
            g = self.verifier.consistency(self.verifier.describe(qmap), cand)
            fused = p[cand] * g  # §III-B5: consistency times probability
            order = cand[np.lexsort((-p[cand], -fused))]
            out = p - 2.0
            out[order] = 2.0 - np.arange(n) / max(n, 1)
        return Prediction.from_scores(out, timer.timings)
