"""The Localizer of ``csmg``: features, training (§III-E) and retrieval (§III-F, Alg. 1)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from topocli.api import FitReport, Localizer, Prediction, StageTimer, top_order
from topocli.core.errors import BackendError
from topocli.features.input_size import ImageSize, InputSize
from topocli.features.runtime import (
    autocast,
    check_precision,
    check_training_precision,
    enable_determinism,
)
from topocli.features.stage_maps import StageMaps
from topocli.graph.model import TopoGraph
from topocli.methods.rerank.fusion import FUSIONS, fuse_orders, reordered_candidates
from topocli.methods.training import TrainingLoop
from topocli.search.index import SEARCH_FIELDS, SearchConfig, SearchesMap
from topocli_csmg import CARD
from topocli_csmg.model import CSMGNet, count_flops, csmg_loss

__all__ = ["CSMGConfig", "CSMGLocalizer"]

RETRIEVALS = ("graph", "global", "semi")
# the backbone cut of the paper (VGG16 conv4 without its pooling) and its counterpart
DEFAULT_STAGES = {"vgg16": "conv4"}
DEFAULT_STAGE = "block10"  # EfficientNet-Lite0's last stride-16 stage (112-d)


@dataclass
class CSMGConfig(SearchConfig):
    backbone: str = "efficientnet-lite0"
    weights: str | None = None  # a local VGG16 (or other) checkpoint: backbone vgg16, stage conv4
    stage: str = ""  # "": conv4 for vgg16, block10 (stride 16) for the default backbone
    image_size: ImageSize = 224  # Table II: 3 × 224 × 224 (resized, aspect not kept)
    dim: int = 256  # D of the node descriptors and of x_g (the paper: NetVLAD's 256)
    clusters: int = 4  # K (the paper's choice; Fig. 6-7 sweep 1-16)
    kernel: int = 3  # the channel-adapting convolution (3 × 3: Table III's 1.3 M parameters)
    intra_norm: bool = True  # L2-normalise each node descriptor before flattening
    # "graph": Alg. 1 (top-N by Ω, re-scored by the semi-global descriptor); "global": Ω only;
    # "semi": the semi-global descriptor only (the ablation of Fig. 11)
    retrieval: str = "graph"
    top_n: int = 10  # N of Alg. 1 (not stated in the paper)
    # Alg. 1 replaces the global order of the top N by the semi-global one ("replace"); "rrf"
    # fuses the two orders by reciprocal rank (topocli.methods.rerank.fusion), as patchnetvlad can
    fusion: str = "replace"
    beta: float = 0.5  # Eq. (10)
    margin: float = 0.1  # α of Eq. (9) (not stated in the paper)
    # Table II: Adam 1e-3, batch 128, 100 epochs; on cached features of a frozen backbone and two
    # cores the default is 20 epochs of anchors_per_epoch anchors (said in the train info)
    lr: float = 1e-3
    epochs: int = 20
    batch_size: int = 32  # anchors per step (each with its positives and negatives)
    positives: int = 4  # flight frames of the anchor's micro node per anchor
    negatives: int = 5  # hardest of negative_pool frames more than neg_min_hops - 1 hops away
    negative_pool: int = 20
    neg_min_hops: int = 3
    anchors_per_epoch: int = 2000
    kmeans_descriptors: int = 20_000  # x_g vectors of the map views for the centroids' k-means
    # mixed precision of the backbone, the network and its training (--precision): fp32, bf16,
    # fp16 (inference only); a checkpoint runs at any precision
    precision: str = "fp32"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_precision(self.precision)
        if self.fusion not in FUSIONS:
            raise ValueError(f"fusion must be one of {', '.join(FUSIONS)}")
        if self.retrieval not in RETRIEVALS:
            raise ValueError(f"retrieval must be one of {', '.join(RETRIEVALS)}")
        if self.clusters < 1 or self.dim < 1 or self.top_n < 1 or self.kernel < 1:
            raise ValueError("clusters, dim, top_n and kernel must be >= 1")
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError("beta must lie in [0, 1]")
        if min(self.batch_size, self.positives, self.negatives, self.negative_pool) < 1:
            raise ValueError("batch_size, positives, negatives and negative_pool must be >= 1")
        InputSize.parse(self.image_size)


def explanation_layout(
    g, side: int
) -> tuple[list[list[tuple[int, int]]], list[list[int]], list[float]]:
    """Where ``explain`` draws the scene-graph nodes of a query (0) and a map view (1), each
    image ``side`` pixels square below a 40-pixel title band, the map view 20 pixels right of
    the query: node k of image b at its position p(k) = (row, col) in [0, 1]² (pixels), a disc
    of radius 4 + 18 √share (area ∝ the node's share), and the cosine of the two images' nodes
    of rank k (their Φ rows, each normalised)."""
    phi = torch.nn.functional.normalize(g.phi, dim=2)
    centres, radii = [], []
    for b, x0 in ((0, 0), (1, side + 20)):
        pts, rads = [], []
        for k in range(g.positions.shape[1]):
            r, c = g.positions[b, k].tolist()
            pts.append((int(x0 + c * side), int(40 + r * side)))
            rads.append(int(4 + 18 * math.sqrt(float(g.share[b, k]))))
        centres.append(pts)
        radii.append(rads)
    cosines = [float(phi[0, k] @ phi[1, k]) for k in range(g.positions.shape[1])]
    return centres, radii, cosines


def draw_explanation(canvas, centres, radii, cosines, colours, title: str) -> None:
    """Draw :func:`explanation_layout`'s nodes on ``canvas`` (in place): node k of each image
    a circle in colour k with its rank (k + 1) at its centre, the line between the two images'
    nodes of rank k labelled with their cosine just above its midpoint, and ``title`` in the
    band above the images; text in thin anti-aliased strokes."""
    import cv2

    for b in (0, 1):
        for k, (pt, rad) in enumerate(zip(centres[b], radii[b], strict=True)):
            cv2.circle(canvas, pt, rad, colours[k], 2, cv2.LINE_AA)
            cv2.putText(
                canvas,
                str(k + 1),
                (pt[0] - 4, pt[1] + 4),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                colours[k],
                1,
                cv2.LINE_AA,
            )
    for k, cos in enumerate(cosines):
        a, b = centres[0][k], centres[1][k]
        cv2.line(canvas, a, b, colours[k], 1, cv2.LINE_AA)
        mid = ((a[0] + b[0]) // 2, (a[1] + b[1]) // 2 - 4)
        cv2.putText(
            canvas, f"{cos:.2f}", mid, cv2.FONT_HERSHEY_SIMPLEX, 0.35, colours[k], 1, cv2.LINE_AA
        )
    cv2.putText(canvas, title, (6, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)


class CSMGLocalizer(StageMaps, SearchesMap, Localizer):
    card = CARD
    devices = frozenset({"cpu", "cuda", "mps"})
    Config = CSMGConfig
    inference_fields = SEARCH_FIELDS | {"retrieval", "top_n", "fusion", "precision"}

    def reconfigured(self) -> None:
        self.set_precision(self.config.precision)

    def __init__(self, config=None, *, device="cpu", seed=0):
        Localizer.__init__(self, config, device=device, seed=seed)
        enable_determinism()
        c = self.config
        stage = c.stage or DEFAULT_STAGES.get(c.backbone, DEFAULT_STAGE)
        self.setup_stage_maps(c.backbone, c.weights, stage, c.image_size, self.device, c.precision)
        nominal = self.input_size.resolve((224, 224))
        stride = nominal[1] / self.provider.stage_shape(nominal)[2]
        # x_g at output stride 16 whatever the cut (conv4: stride 8, pooled by 2; Table IV)
        self.pool = max(1, round(16 / stride))
        torch.manual_seed(seed)
        self.net = CSMGNet(self.map_shape[0], c.dim, c.clusters, c.kernel, self.pool, c.intra_norm)
        self.net.to(self.device)
        self.initialised = False

    # -- descriptors ------------------------------------------------------------------------
    @torch.no_grad()
    def describe(self, feats: np.ndarray, batch: int = 64) -> tuple[np.ndarray, np.ndarray]:
        """(Ω, FS(Φ)) of flattened stage maps, both L2-normalised, float32."""
        self.net.eval()
        om, fs = [], []
        for s in range(0, len(feats), batch):
            with autocast(self.device, self.config.precision):
                o, g = self.net(self._maps(feats[s : s + batch]))
            om.append(o.float().cpu().numpy())
            fs.append(g.f.float().cpu().numpy())
        return np.concatenate(om), np.concatenate(fs)

    # -- training ---------------------------------------------------------------------------
    def fit(self, data, sets=("train",), progress=None) -> FitReport:
        c = self.config
        check_training_precision(self.name, c.precision)
        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        t0 = time.perf_counter()
        seqs = data.sequences(list(sets))
        envs = list(dict.fromkeys(s.env_id for s in seqs))
        if not envs:
            raise BackendError("csmg: the training sets have no sequences")
        self.use_map(data.environments[envs[0]].graph)
        maps, frames = {}, {}
        for env_id in envs:
            g = data.environments[env_id].graph
            maps[env_id] = (g, self.provider.for_paths([g.view_path(i) for i in range(g.n_micro)]))
        for s in seqs:
            keep = [r for r in s.records if r.gt_micro is not None and r.gt_micro >= 0]
            if keep:
                e = frames.setdefault(s.env_id, [[], [], []])
                e[0].append(np.array([r.gt_micro for r in keep]))
                e[1].append(np.array([r.gt_macro for r in keep]))
                e[2].append(self.provider.for_paths([r.rgb for r in keep]))
        frames = {k: tuple(np.concatenate(v) for v in vals) for k, vals in frames.items()}
        anchors = [
            (env, m)
            for env, (micro, _, _) in frames.items()
            for m in np.unique(micro)
            if m < maps[env][0].n_micro
        ]
        if not anchors:
            raise BackendError("csmg: the training sets have no frames with ground truth")
        self._init_centroids(np.concatenate([f for _, f in maps.values()]), rng)
        opt = torch.optim.Adam(self.net.parameters(), lr=c.lr)

        def train_epoch(epoch: int) -> dict:
            order = rng.permutation(len(anchors))[: c.anchors_per_epoch]
            total, n = 0.0, 0
            for s in range(0, len(order), c.batch_size):
                batch = [anchors[k] for k in order[s : s + c.batch_size]]
                loss = self._step(batch, maps, frames, rng, opt)
                total += loss * len(batch)
                n += len(batch)
            return {"loss": total / max(n, 1), "samples": n}

        data_key = {"dataset": str(Path(data.root).resolve()), "anchors": len(anchors)}
        loop = TrainingLoop.for_backend(self, self.net, opt, data_key, rng=rng, say=progress)
        history = loop.run(train_epoch).history
        self.initialised = True
        self.train_info = {
            "environments": len(envs),
            "anchors": len(anchors),
            "frames": int(sum(len(v[0]) for v in frames.values())),
            "input_hw": list(self.input_hw),
            "schedule": {
                "optimizer": "adam",
                "lr": c.lr,
                "epochs": c.epochs,
                "anchors_per_epoch": min(c.anchors_per_epoch, len(anchors)),
                "batch_anchors": c.batch_size,
                "paper": "Adam 1e-3, batch 128, 100 epochs (Table II)",
            },
            "history": history,
        }
        return FitReport(epochs=len(history), seconds=time.perf_counter() - t0, history=history)

    def _init_centroids(self, map_feats: np.ndarray, rng: np.random.Generator) -> None:
        """The K centroids start at k-means of the x_g vectors of the map views (NetVLAD's
        initialisation of its clusters); K = 1 is their normalised mean."""
        from topocli.methods.layers.netvlad import kmeans_centroids

        with torch.no_grad():
            self.net.eval()
            xs = [
                self.net.encoder(self._maps(map_feats[s : s + 64])).flatten(2).transpose(1, 2)
                for s in range(0, len(map_feats), 64)
            ]
        x = torch.cat(xs).reshape(-1, self.config.dim).cpu().numpy()
        x = x[rng.choice(len(x), size=min(len(x), self.config.kmeans_descriptors), replace=False)]
        if self.config.clusters == 1:
            cents = x.mean(axis=0, keepdims=True)
        else:
            cents = kmeans_centroids(x, self.config.clusters, seed=self.seed)
        self.net.csmg.init_from_centroids(cents)

    def _step(self, batch, maps, frames, rng, opt) -> float:
        """One optimiser step on a batch of anchors (env, micro node): positives are flight
        frames labelled with the anchor's micro node, negatives the hardest of a random pool of
        frames of macro nodes at least ``neg_min_hops`` hops away under the current network."""
        c = self.config
        a_feats, p_feats, pools = [], [], []
        for env, m in batch:
            g, mfeats = maps[env]
            micro, macro, ffeats = frames[env]
            pos = np.flatnonzero(micro == m)
            far = g.hop_distances[g.macro_of[m]][np.clip(macro, 0, None)] >= c.neg_min_hops
            far &= macro >= 0
            neg = np.flatnonzero(far)
            if len(neg) == 0:  # a map too small for far frames: any frame of another place
                neg = np.flatnonzero(g.macro_of[np.clip(micro, 0, None)] != g.macro_of[m])
            if len(neg) == 0:
                continue
            a_feats.append(mfeats[m])
            p_feats.append(
                ffeats[rng.choice(pos, size=c.positives, replace=len(pos) < c.positives)]
            )
            pools.append(
                ffeats[rng.choice(neg, size=c.negative_pool, replace=len(neg) < c.negative_pool)]
            )
        if not a_feats:
            return 0.0
        b = len(a_feats)
        # hard negatives under the current network: Eq. (10)'s mix of the two cosines
        with torch.no_grad(), autocast(self.device, c.precision):
            self.net.eval()
            ao, ag = self.net(self._maps(np.stack(a_feats)))
            po, pg = self.net(self._maps(np.concatenate(pools)))
            sim = c.beta * torch.einsum("bd,bpd->bp", ao, po.reshape(b, c.negative_pool, -1))
            sim += (1 - c.beta) * torch.einsum(
                "bd,bpd->bp", ag.f, pg.f.reshape(b, c.negative_pool, -1)
            )
            hard = torch.argsort(-sim, dim=1, stable=True)[:, : c.negatives].cpu().numpy()
        n_feats = np.concatenate([pools[k][hard[k]] for k in range(b)])
        self.net.train()
        x = self._maps(np.concatenate([np.stack(a_feats), np.concatenate(p_feats), n_feats]))
        P, M = c.positives, c.negatives

        def split(t: torch.Tensor):
            return t[:b], t[b : b + b * P].reshape(b, P, -1), t[b + b * P :].reshape(b, M, -1)

        with autocast(self.device, c.precision):
            omega, graph = self.net(x)
            loss = csmg_loss(split(omega), split(graph.f), c.beta, c.margin).float()
        opt.zero_grad()
        loss.backward()
        opt.step()
        return float(loss.item())

    # -- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        return {f"csmg.{k}": v.detach().cpu().numpy() for k, v in self.net.state_dict().items()}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.net.load_state_dict(
            {k.removeprefix("csmg."): torch.as_tensor(v) for k, v in state.items()}
        )
        self.initialised = True

    def init_untrained(self) -> None:
        self.initialised = True  # random weights: for latency benchmarks only

    def flops_per_step(self) -> int | None:
        if not hasattr(self, "db_omega"):
            return None
        head = count_flops(self.net, torch.zeros(1, *self.map_shape, device=self.device))
        return (
            head
            + 2 * self.db_omega.size
            + 2 * min(self.config.top_n, len(self.db_f)) * self.db_f.shape[1]
        )

    # -- explanation (Fig. 8) ---------------------------------------------------------------
    def explain(self, graph: TopoGraph, record, micro: int) -> np.ndarray:
        """The query beside map view ``micro``, each with its K scene-graph nodes at their
        positions p(k) (disc area ∝ the node's share, colour = its sorted rank) and a line
        between the nodes of equal rank — the pairs whose cosines the semi-global descriptor
        sums — labelled with that cosine; the title gives the Ω and semi-global cosines."""
        import cv2

        from topocli.core.images import read_rgb

        self.use_map(graph)
        feats = self.provider.for_paths([record.rgb, graph.view_path(int(micro))])
        with torch.no_grad():
            self.net.eval()
            omega, g = self.net(self._maps(feats))
        f = g.f
        side = 256
        imgs = [
            cv2.resize(read_rgb(p), (side, side), interpolation=cv2.INTER_AREA)
            for p in (record.rgb, graph.view_path(int(micro)))
        ]
        canvas = np.full((side + 40, 2 * side + 20, 3), 255, np.uint8)
        canvas[40:, :side] = imgs[0]
        canvas[40:, side + 20 :] = imgs[1]
        k_max = max(self.config.clusters - 1, 1)
        levels = np.uint8([[k * 255 // k_max] for k in range(self.config.clusters)])
        colours = [  # turbo colour map, one colour per node rank (cv2 maps to BGR)
            tuple(int(v) for v in bgr[::-1])
            for bgr in cv2.applyColorMap(levels, cv2.COLORMAP_TURBO)[:, 0]
        ]
        centres, radii, cosines = explanation_layout(g, side)
        title = (
            f"query vs map view {int(micro)}: cos Omega {float(omega[0] @ omega[1]):.3f}, "
            f"semi-global {float(f[0] @ f[1]):.3f}"
        )
        draw_explanation(canvas, centres, radii, cosines, colours, title)
        return canvas

    # -- inference --------------------------------------------------------------------------
    def prepare(self, graph: TopoGraph) -> None:
        if not self.initialised:
            raise BackendError(
                "csmg: not trained: run topocli train --backend csmg or give a checkpoint"
            )
        self.use_map(graph)
        feats = self.provider.for_paths([graph.view_path(i) for i in range(graph.n_micro)])
        self.db_omega, self.db_f = self.describe(feats)
        # the search runs on Ω (Alg. 1's first stage), or on the semi-global descriptor alone
        self.index_map(self.db_f if self.config.retrieval == "semi" else self.db_omega)

    def step(self, frame) -> Prediction:
        timer = StageTimer()
        with timer("extract"):
            q_omega, q_f = self.describe(self.query_map(frame))
        mode = self.config.retrieval
        if mode != "graph":
            return self.predict(q_f[0] if mode == "semi" else q_omega[0], timer)
        with timer("localize"):
            # Alg. 1: simscore = [Ω^q]ᵀ [Ω^r_1 … Ω^r_N]
            ids, sims = self.search.candidates(q_omega[0], self.config.top_n)
        with timer("rerank"):
            n = min(self.config.top_n, len(ids))
            cand = ids[top_order(ids, sims, n)]
            rescore = self.db_f[cand] @ q_f[0]  # cosine of FS(Φ^r) and FS(Φ^q)
            order = fuse_orders(cand, cand[np.argsort(-rescore, kind="stable")], self.config.fusion)
            ids, sims = reordered_candidates(ids, sims, cand, order)
        return Prediction.from_candidates(ids, sims, len(self.search), timer.timings)
