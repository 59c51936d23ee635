"""The Localizer of ``tcgat``: images, depth, training (§III-C, §IV-A) and streaming retrieval
with time-constrained graph attention (§III-D). Its settings are in :mod:`topocli_tcgat.config`,
the optional depth network in :mod:`topocli_tcgat.depth`, the network in
:mod:`topocli_tcgat.model`."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from topocli.api import FitReport, Localizer, Prediction, StageTimer
from topocli.core.errors import BackendError, InputError
from topocli.features.input_size import InputSize
from topocli.features.pca import PCAProjection, unit_rows
from topocli.features.runtime import autocast, check_training_precision, enable_determinism
from topocli.graph.model import TopoGraph
from topocli.methods.training import TrainingLoop
from topocli.search.index import SEARCH_FIELDS, SearchesMap
from topocli_tcgat import CARD
from topocli_tcgat.config import DEFAULT_LEVELS, TCGATConfig
from topocli_tcgat.depth import DepthModel
from topocli_tcgat.model import TCGATNet, tc_gat

__all__ = ["DEFAULT_LEVELS", "DepthModel", "TCGATConfig", "TCGATLocalizer"]

RGB_ONLY = frozenset({"rgb"})


def epoch_environments(rng: np.random.Generator, n_envs: int, per_epoch: int) -> list[int]:
    """The environments one epoch mines on: ``per_epoch`` of the ``n_envs`` (all where fewer),
    each at most once, drawn by ``rng``, in index order."""
    return sorted(int(k) for k in rng.choice(n_envs, size=min(per_epoch, n_envs), replace=False))


class TCGATLocalizer(SearchesMap, Localizer):
    card = CARD
    Config = TCGATConfig
    # the depth model too: a network trained on measured depth run on estimated depth is the
    # paper's Table V
    inference_fields = SEARCH_FIELDS | {
        "aggregation",
        "window",
        "theta",
        "eta",
        "depth_model",
        "precision",
    }
    # the network, its training, the depth model and the map's descriptors on the device; PCA,
    # search and the per-step TC-GAT window (a few hundred numbers) on the CPU
    devices = frozenset({"cpu", "cuda", "mps"})

    def __init__(self, config=None, *, device="cpu", seed=0):
        super().__init__(config, device=device, seed=seed)
        enable_determinism()
        from topocli.features.backbones import create_backbone, load_state_file

        c = self.config
        levels = tuple(c.levels.split(",")) if c.levels else DEFAULT_LEVELS[c.backbone]
        self.hw = InputSize.parse(c.image_size).hw
        torch.manual_seed(seed)
        backbone = create_backbone(c.backbone, c.weights)
        try:
            self.net = TCGATNet(
                backbone, levels, self.hw, c.fusion, c.clusters, c.dim, c.heads, c.ratio, c.alpha
            )
        except ValueError as exc:
            raise BackendError(f"tcgat: {exc}") from None
        if c.depth_weights and c.fusion != "none":
            try:
                self.net.depth.load_resnet18(load_state_file(c.depth_weights))
            except ValueError as exc:
                raise InputError(f"{c.depth_weights}: {exc}") from None
        self.net.to(self.device)
        self.depth_model = None
        self.reconfigured()
        self.pca: PCAProjection | None = None
        self.initialised = False
        self._warm: dict[Path, np.ndarray] = {}
        self.reset()

    def reconfigured(self) -> None:
        c = self.config
        # depth unused (RGB only) or predicted from RGB: the data need no depth images
        self.modalities = CARD.modalities if self.uses_depth and not c.depth_model else RGB_ONLY
        if not c.depth_model:
            self.depth_model = None
        elif self.depth_model is None or self.depth_model.path != Path(c.depth_model):
            self.depth_model = DepthModel(c.depth_model, self.device)

    # -- images -----------------------------------------------------------------------------
    def _rgb(self, img: np.ndarray) -> np.ndarray:
        import cv2

        if img.shape[:2] == self.hw:
            return img
        shrink = img.shape[0] * img.shape[1] > self.hw[0] * self.hw[1]
        return cv2.resize(
            img, self.hw[::-1], interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
        )

    def _depth(self, d: np.ndarray) -> np.ndarray:
        import cv2

        if d.shape[:2] != self.hw:  # nearest: no depth mixed across an object's edge
            d = cv2.resize(d, self.hw[::-1], interpolation=cv2.INTER_NEAREST)
        return np.clip(np.nan_to_num(d) / self.config.depth_max, 0.0, 1.0).astype(np.float16)

    def load_pairs(self, rgb_paths, depth_paths) -> tuple[np.ndarray, np.ndarray | None]:
        """The network's inputs for image files: S × S RGB (uint8) and scaled depth (float16),
        depth read from ``depth_paths`` or predicted by the depth model."""
        from topocli.core.images import read_dataset_rgb, read_depth

        rgb = np.stack([self._rgb(read_dataset_rgb(p)) for p in rgb_paths])
        reads = self.uses_depth and self.depth_model is None
        depths = [read_depth(d) if reads and d is not None else None for d in depth_paths]
        return rgb, self._depth_inputs(rgb, depths, rgb_paths)

    def _depth_inputs(self, rgb: np.ndarray, depths: list, names: list) -> np.ndarray | None:
        """The depth branch's input for resized ``rgb``: None when depth is unused, else the
        depth model's prediction, else ``depths`` (metres; one missing is refused, naming it)."""
        if not self.uses_depth:
            return None
        if self.depth_model is not None:
            return self._predicted_depth(rgb)
        missing = [n for n, d in zip(names, depths, strict=True) if d is None]
        if missing:
            raise BackendError(
                f"tcgat: {missing[0] or 'a frame'} has no depth image; give a dataset with depth "
                "(the simulator, a TUM RGB-D import) or --depth-model FILE"
            )
        return np.stack([self._depth(d) for d in depths])

    def _predicted_depth(self, rgb: np.ndarray) -> np.ndarray:
        out = [self.depth_model(rgb[s : s + 32]) for s in range(0, len(rgb), 32)]
        return np.stack([self._depth(d) for d in np.concatenate(out)])

    @property
    def uses_depth(self) -> bool:
        return self.config.fusion != "none"

    def _tensors(self, rgb: np.ndarray, depth: np.ndarray | None):
        # uint8 and float16 cross to the device, the conversions happen there
        x = self.net.rgb.backbone.preprocess(torch.from_numpy(rgb).to(self.device))
        if depth is None:
            return x, None
        return x, torch.from_numpy(depth).to(self.device).float()[:, None]

    # -- descriptors ------------------------------------------------------------------------
    @torch.no_grad()
    def netvlad(self, rgb: np.ndarray, depth: np.ndarray | None, batch: int = 32) -> np.ndarray:
        """NetVLAD descriptors of F_fusion (before PCA), float32."""
        self.net.eval()
        out = []
        for s in range(0, len(rgb), batch):
            d = None if depth is None else depth[s : s + batch]
            with autocast(self.device, self.config.precision):
                v = self.net(*self._tensors(rgb[s : s + batch], d))
            out.append(v.float().cpu().numpy())
        return np.concatenate(out).astype(np.float32)

    def project(self, v: np.ndarray) -> np.ndarray:
        """PCA to ``pca_dim`` (when fitted), L2-normalised: the nodes of the TC-GAT graph."""
        return unit_rows(self.pca.transform(v) if self.pca is not None else v)

    def describe(self, rgb: np.ndarray, depth: np.ndarray | None) -> np.ndarray:
        return self.project(self.netvlad(rgb, depth))

    def describe_frames(self, frames) -> np.ndarray:
        """Descriptors of live frames (RGB and, where used, depth arrays): ``topocli bench``'s
        throughput and :meth:`step`."""
        rgb = np.stack([self._rgb(f.rgb) for f in frames])
        depth = self._depth_inputs(rgb, [f.depth for f in frames], [f.path for f in frames])
        return self.describe(rgb, depth)

    # -- training ---------------------------------------------------------------------------
    def fit(self, data, sets=("train",), progress=None) -> FitReport:
        from topocli.methods.layers.netvlad import triplet_ranking_loss

        c = self.config
        check_training_precision(self.name, c.precision)
        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        t0 = time.perf_counter()
        seqs = data.sequences(list(sets))
        graphs: dict[str, TopoGraph] = {}
        queries: dict[str, list] = {}
        for s in seqs:
            graphs.setdefault(s.env_id, data.environments[s.env_id].graph)
            for r in s.records:
                if r.gt_macro >= 0:
                    queries.setdefault(s.env_id, []).append(r)
        envs = sorted(queries)
        if not envs:
            raise BackendError("tcgat: the training sets have no frames with ground truth")
        if self.uses_depth and self.depth_model is None:  # before hours of training, not after
            lacking = [r.rgb for env in envs for r in queries[env] if r.depth is None]
            for env in envs:
                rgb, depth = self._views(graphs[env])
                lacking += [v for v, d in zip(rgb, depth, strict=True) if d is None]
            if lacking:
                raise BackendError(
                    f"tcgat: {lacking[0]} has no depth image ({len(lacking)} training images "
                    "lack one); give a dataset with depth (the simulator, a TUM RGB-D import) "
                    "or --depth-model FILE"
                )
        if c.pca_dim:
            self._pca_items(graphs, queries, envs)  # enough images for the PCA, before hours
        self._init_clusters(graphs, envs, rng)
        params = [p for p in self.net.parameters() if p.requires_grad]
        if c.optimizer == "sgd":
            opt = torch.optim.SGD(params, lr=c.lr, momentum=c.momentum, weight_decay=c.weight_decay)
        else:
            opt = torch.optim.Adam(params, lr=c.lr, weight_decay=c.weight_decay)
        decay_after = max(1, round(c.epochs * c.lr_decay_at))
        sched = torch.optim.lr_scheduler.StepLR(opt, step_size=decay_after, gamma=c.lr_gamma)

        def train_epoch(epoch: int) -> dict:
            loss, n = self._epoch(graphs, queries, envs, rng, opt, triplet_ranking_loss)
            return {"loss": loss, "samples": n}  # triplets

        data_key = {"dataset": str(Path(data.root).resolve()), "environments": envs}
        loop = TrainingLoop.for_backend(
            self, self.net, opt, data_key, scheduler=sched, rng=rng, say=progress
        )
        history = loop.run(train_epoch).history
        self._fit_pca(graphs, queries, envs, rng)
        self.initialised = True
        self.train_info = {
            "environments": len(envs),
            "frames": sum(len(v) for v in queries.values()),
            "levels": list(self.net.rgb.levels),
            "level_shapes": [list(s) for s in self.net.level_shapes],
            "descriptor_dim": int(self.net.netvlad.num_clusters * self.net.netvlad.dim),
            "pca": {}
            if self.pca is None
            else {
                "dim": int(self.pca.components.shape[0]),
                "explained_variance": float(self.pca.explained_variance_ratio.sum()),
            },
            "schedule": {
                "optimizer": c.optimizer,
                "lr": c.lr,
                "epochs": c.epochs,
                "decay": f"x{c.lr_gamma} after epoch {decay_after}",
                "queries_per_epoch": c.queries_per_epoch,
                "envs_per_epoch": c.envs_per_epoch,
                "paper": "SGD momentum 0.9, weight decay 0.001, lr 1e-5, 60 epochs, x0.5 every 50",
            },
            "history": history,
        }
        return FitReport(epochs=len(history), seconds=time.perf_counter() - t0, history=history)

    def _views(self, g: TopoGraph) -> tuple[list[Path], list[Path | None]]:
        rgb = [g.view_path(i) for i in range(g.n_micro)]
        has = "depth" in g.modalities
        return rgb, [g.view_path(i, "depth") if has else None for i in range(g.n_micro)]

    def _init_clusters(self, graphs, envs, rng) -> None:
        """NetVLAD's clusters start at k-means of the last level's local features of map views
        (at initialisation F_fusion = F_R, the depth paths starting at zero)."""
        from topocli.methods.layers.netvlad import kmeans_centroids

        picks = []
        for env in envs:
            rgb, depth = self._views(graphs[env])
            picks += list(zip(rgb, depth, strict=True))
        take = rng.choice(len(picks), size=min(len(picks), 512), replace=False)
        rgb, depth = self.load_pairs([picks[k][0] for k in take], [picks[k][1] for k in take])
        feats = []
        with torch.no_grad():
            self.net.eval()
            for s in range(0, len(rgb), 32):
                d = None if depth is None else depth[s : s + 32]
                f = self.net.local_features(*self._tensors(rgb[s : s + 32], d))
                feats.append(f.flatten(2).transpose(1, 2).reshape(-1, f.shape[1]).cpu().numpy())
        x = np.concatenate(feats)
        x = x[rng.choice(len(x), size=min(len(x), self.config.kmeans_descriptors), replace=False)]
        self.net.netvlad.init_from_centroids(
            kmeans_centroids(x, self.config.clusters, seed=self.seed)
        )

    def _epoch(self, graphs, queries, envs, rng, opt, loss_fn) -> tuple[float, int]:
        """Mine on ``envs_per_epoch`` environments' maps under the current network — each query's
        positive is its place's closest view, its negatives the hardest views at least
        ``neg_min_hops`` hops away — then step through the triplets with gradients through all."""
        c = self.config
        picked = epoch_environments(rng, len(envs), c.envs_per_epoch)
        per_env = max(1, c.queries_per_epoch // len(picked))
        triplets = []
        for k in picked:
            env = envs[k]
            g = graphs[env]
            vrgb, vdepth = self.load_pairs(*self._views(g))
            recs = queries[env]
            sel = rng.choice(len(recs), size=min(per_env, len(recs)), replace=False)
            recs = [recs[j] for j in sorted(sel)]
            qrgb, qdepth = self.load_pairs([r.rgb for r in recs], [r.depth for r in recs])
            vd, qd = self.netvlad(vrgb, vdepth), self.netvlad(qrgb, qdepth)
            for j, r in enumerate(recs):
                pos = np.flatnonzero(g.macro_of == r.gt_macro)
                neg = np.flatnonzero(g.hop_distances[r.gt_macro][g.macro_of] >= c.neg_min_hops)
                if len(pos) == 0 or len(neg) == 0:
                    continue
                best = pos[np.argmax(vd[pos] @ qd[j])]
                hard = neg[np.argsort(-(vd[neg] @ qd[j]), kind="stable")[: c.negatives]]
                hard = np.resize(hard, c.negatives)
                pick = lambda a, i: None if a is None else a[i]  # noqa: E731
                triplets.append(
                    (
                        (qrgb[j], pick(qdepth, j)),
                        (vrgb[best], pick(vdepth, best)),
                        (vrgb[hard], pick(vdepth, hard)),
                    )
                )
        if not triplets:  # the settings do not fit the maps: say so before hours of nothing
            raise BackendError(
                f"{self.name}: no training query has both a view of its place and one "
                f"{c.neg_min_hops} or more hops away (neg_min_hops) in this epoch's maps"
            )
        order = rng.permutation(len(triplets))
        self.net.train()
        total, n = 0.0, 0
        for s in range(0, len(order), c.batch_size):
            chunk = [triplets[i] for i in order[s : s + c.batch_size]]
            b, m = len(chunk), c.negatives
            rgb = np.concatenate(
                [np.stack([t[0][0] for t in chunk]), np.stack([t[1][0] for t in chunk])]
                + [t[2][0] for t in chunk]
            )
            depth = None
            if self.uses_depth:
                depth = np.concatenate(
                    [np.stack([t[0][1] for t in chunk]), np.stack([t[1][1] for t in chunk])]
                    + [t[2][1] for t in chunk]
                )
            with autocast(self.device, c.precision):
                v = self.net(*self._tensors(rgb, depth))
            v = v.float()
            loss = loss_fn(v[:b], v[b : 2 * b, None], v[2 * b :].reshape(b, m, -1), c.margin)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.item()) * b
            n += b
        return total / max(n, 1), n

    def _pca_items(self, graphs, queries, envs) -> list[tuple[Path, Path | None]]:
        """The images PCA may be fitted on: every training map view and frame; refused before
        any training when fewer than ``pca_dim``."""
        items = [(v, d) for env in envs for v, d in zip(*self._views(graphs[env]), strict=True)]
        items += [(r.rgb, r.depth) for env in envs for r in queries[env]]
        if len(items) < self.config.pca_dim:
            raise BackendError(
                f"tcgat: PCA to {self.config.pca_dim} dimensions needs at least as many "
                f"training images, the training sets have {len(items)}; use a smaller "
                "--set pca_dim"
            )
        return items

    def _fit_pca(self, graphs, queries, envs, rng) -> None:
        """PCA on the descriptors of ``pca_samples`` training frames and map views."""
        c = self.config
        if not c.pca_dim:
            self.pca = None
            return
        items = self._pca_items(graphs, queries, envs)
        take = sorted(rng.choice(len(items), size=min(len(items), c.pca_samples), replace=False))
        feats = []
        for s in range(0, len(take), 256):
            part = [items[k] for k in take[s : s + 256]]
            feats.append(self.netvlad(*self.load_pairs([p[0] for p in part], [p[1] for p in part])))
        self.pca = PCAProjection.fit(np.concatenate(feats), c.pca_dim, seed=self.seed)

    # -- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        out = {f"net.{k}": v.detach().cpu().numpy() for k, v in self.net.trainable_state().items()}
        if self.pca is not None:
            out.update(self.pca.state_dict("pca."))
        return out

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        net = {
            k.removeprefix("net."): torch.as_tensor(v)
            for k, v in state.items()
            if k.startswith("net.")
        }
        missing = set(self.net.trainable_state()) - set(net)
        if missing:
            raise BackendError(f"tcgat: the checkpoint lacks {sorted(missing)[0]}")
        self.net.load_state_dict(net, strict=False)
        self.pca = PCAProjection.from_state_dict(state, "pca.") if "pca.mean" in state else None
        self.initialised = True

    def init_untrained(self) -> None:
        self.initialised = True  # random weights: for latency benchmarks only

    def memory_bytes(self) -> dict[str, int]:
        """What inference keeps — the map's descriptors, the TC-GAT window of past frames — and
        what one frame's forward pass writes (every module's outputs summed, an upper bound of
        its peak: not all of them are alive at once)."""
        db = int(self.db.nbytes) if hasattr(self, "db") else 0
        return {
            "map_descriptors": db,
            "window": int(sum(v.nbytes for v in self._hist_v)),
            "activations_per_frame": self._activation_bytes(),
        }

    def _activation_bytes(self) -> int:
        total = 0

        def count(_module, _inputs, output):
            nonlocal total
            for t in output if isinstance(output, (tuple, list)) else (output,):
                if isinstance(t, torch.Tensor):
                    total += t.numel() * t.element_size()

        leaves = [m for m in self.net.modules() if not list(m.children())]
        hooks = [m.register_forward_hook(count) for m in leaves]
        try:
            depth = np.zeros((1, *self.hw), np.float16) if self.uses_depth else None
            self.netvlad(np.zeros((1, *self.hw, 3), np.uint8), depth)
        finally:
            for h in hooks:
                h.remove()
        return total

    # -- inference --------------------------------------------------------------------------
    def prepare(self, graph: TopoGraph) -> None:
        if not self.initialised:
            raise BackendError(
                "tcgat: not trained: run topocli train --backend tcgat or give a checkpoint"
            )
        if self.uses_depth and self.depth_model is None and "depth" not in graph.modalities:
            raise BackendError(
                f"tcgat: {graph.source}: its views have no depth; give a dataset with depth "
                "or --depth-model FILE"
            )
        rgb, depth = self._views(graph)
        self.db = self.describe(*self.load_pairs(rgb, depth))
        self.index_map(self.db)
        self.reset()  # a new map: no window carried over from another

    def reset(self) -> None:
        self._hist_v: list[np.ndarray] = []
        self._hist_t: list[float] = []

    def warm(self, seq) -> None:
        """Describe a recorded sequence's frames in batches (TC-GAT itself stays per step)."""
        recs = seq.records
        self._warm = {}
        for s in range(0, len(recs), 64):
            part = recs[s : s + 64]
            d = self.describe(*self.load_pairs([r.rgb for r in part], [r.depth for r in part]))
            self._warm.update({r.rgb.resolve(): d[k] for k, r in enumerate(part)})

    def step(self, frame) -> Prediction:
        c = self.config
        timer = StageTimer()
        with timer("extract"):
            key = frame.path.resolve() if frame.path is not None else None
            v = self._warm.get(key) if key is not None else None
            if v is None:
                v = self.describe_frames([frame])[0]
        with timer("aggregate"):
            if c.aggregation != "none":
                self._hist_v = (self._hist_v + [v])[-c.window :]
                self._hist_t = (self._hist_t + [float(frame.t)])[-c.window :]
                nodes = torch.from_numpy(np.stack(self._hist_v))
                times = torch.tensor(self._hist_t, dtype=torch.float64, device="cpu")
                q = tc_gat(nodes, times, c.theta, c.eta, use_time=c.aggregation == "tcgat")
                v = q[-1].numpy()
        return self.predict(v, timer)
