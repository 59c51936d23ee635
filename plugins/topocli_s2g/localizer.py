"""The Localizer of ``s2g``: scene graphs of the map's views (and crops of them), a place
classifier fitted on them in ``prepare`` (GCN, kNN or NBNN), and one classification a frame."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from topocli.api import Localizer, Prediction, StageTimer
from topocli.core.digest import update_digest
from topocli.core.errors import BackendError
from topocli.data.model import Frame
from topocli.features.runtime import enable_determinism
from topocli.features.scene_graph import (
    DESCRIPTORS,
    TABLES,
    TOPOLOGIES,
    SceneGraph,
    SceneGraphConfig,
    build_scene_graph,
    category_lookup,
    feature_dim,
    graph_arrays,
    histogram,
    node_features,
)
from topocli.graph.model import TopoGraph
from topocli.methods.place_classifier import random_crops
from topocli.methods.training import TrainingLoop, minibatch_epoch
from topocli_s2g import CARD

__all__ = ["METHODS", "S2GConfig", "S2GLocalizer", "S2GNet", "crop_views"]

METHODS = ("gcn", "knn", "nbnn")
RGB_ONLY = frozenset({"rgb"})
# Fits of recently prepared maps, by a digest of the map and the settings (_fit_key): a compare
# visits every map once per row, and a temporal wrapper's row (s2g+rrf) fits what s2g fitted
_MAP_FITS: dict[str, dict] = {}
MAP_FITS_KEPT = 16


@dataclass
class S2GConfig:
    method: str = "gcn"  # gcn (the S2G paper's classifier) or the §4.2 baselines knn, nbnn
    descriptor: str = "brs"  # brs (189-d 1-hot), s (7-d semantic), b-r-s (19-d 3-hot)
    topology: str = "regions"  # regions (the scene graph) or image (one node, Table 2)
    merge: bool = True  # RM: drop regions below 1,000 px of a 616 × 808 image (scaled)
    categories: str = "indoor"  # class table: indoor (topocli's simulator) or cityscapes
    segmenter: str | None = None  # a local segmentation model (RGB → classes) instead of the data's
    # The training set of each map: its node views and random crops of them (the S2G paper trains on a
    # whole traversal; a crop of a side share in [crop_scale, 1], resized back, is a step forward
    # or a small turn). Not stated by the seed: the layer count and width, the optimiser, k.
    augment: int = 15  # crops per node view
    crop_scale: float = 0.7
    layers: int = 2  # L, GCN layers
    hidden: int = 64
    epochs: int = 30
    lr: float = 1e-3
    batch: int = 64
    k: int = 5  # kNN's neighbours

    def __post_init__(self) -> None:
        for name, value, known in (
            ("method", self.method, METHODS),
            ("descriptor", self.descriptor, DESCRIPTORS),
            ("topology", self.topology, TOPOLOGIES),
            ("categories", self.categories, tuple(TABLES)),
        ):
            if value not in known:
                raise ValueError(f"{name} must be one of {', '.join(known)}")
        if self.augment < 0 or not 0 < self.crop_scale <= 1:
            raise ValueError("augment >= 0 and crop_scale in (0, 1] required")
        if min(self.layers, self.hidden, self.epochs, self.batch, self.k) < 1 or self.lr <= 0:
            raise ValueError("layers, hidden, epochs, batch and k >= 1 and lr > 0 required")


def crop_views(labels: np.ndarray, n: int, min_scale: float, rng: np.random.Generator):
    """``n`` random crops of a class image, resized back by nearest neighbour (ids stay ids)."""
    return random_crops(labels, n, min_scale, rng, nearest=True)


class S2GNet(nn.Module):
    """The S2G paper's GCN (§3.2): per layer, each node sums its own and its neighbours' features
    (a self-loop, as DGL's GCN examples add) and passes the sum through one fully connected
    layer and a ReLU; the node features are averaged (mean readout) and a fully connected layer
    gives the place logits (the softmax is the loss's)."""

    def __init__(self, d_in: int, hidden: int, layers: int, n_classes: int):
        super().__init__()
        dims = [d_in] + [hidden] * layers
        self.convs = nn.ModuleList(
            nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:], strict=True)
        )
        self.out = nn.Linear(hidden, n_classes)

    def forward(self, x, edges, graph_of, n_graphs):
        src, dst = edges
        h = x
        for lin in self.convs:
            h = torch.relu(lin(h.index_add(0, dst, h[src])))
        pooled = torch.zeros(n_graphs, h.shape[1], dtype=h.dtype, device=h.device)
        pooled = pooled.index_add_(0, graph_of, h)
        counts = torch.bincount(graph_of, minlength=n_graphs).clamp(min=1).unsqueeze(1)
        return self.out(pooled / counts)  # a graph without nodes reads zeros: the bias alone


def collate(graphs: list[tuple[np.ndarray, np.ndarray]], device="cpu"):
    """(x, edges both ways, graph index per node, n graphs) of a batch of (features, edges), the
    tensors on ``device``."""
    xs, srcs, dsts, owner = [], [], [], []
    offset = 0
    for g, (x, e) in enumerate(graphs):
        xs.append(x)
        if len(e):
            srcs += [e[:, 0] + offset, e[:, 1] + offset]
            dsts += [e[:, 1] + offset, e[:, 0] + offset]
        owner.append(np.full(len(x), g, dtype=np.int64))
        offset += len(x)
    d = graphs[0][0].shape[1] if graphs else 0
    x = torch.from_numpy(np.concatenate(xs) if offset else np.zeros((0, d), np.float32))
    cat = np.concatenate if srcs else (lambda _: np.zeros(0, dtype=np.int64))
    edges = torch.from_numpy(np.stack([cat(srcs), cat(dsts)]).astype(np.int64))
    owner = torch.from_numpy(np.concatenate(owner) if owner else np.zeros(0, np.int64))
    return x.to(device), edges.to(device), owner.to(device), len(graphs)


@dataclass
class MapStats:
    """What ``prepare`` fitted on, for the docs' tables (the seed: 7.2 nodes, 57.8 + 12.5 bits)."""

    views: int = 0
    samples: int = 0
    nodes: list[int] = field(default_factory=list)  # per node-view scene graph
    node_bits: list[int] = field(default_factory=list)
    edge_bits: list[int] = field(default_factory=list)
    fit_seconds: float = 0.0


class S2GLocalizer(Localizer):
    card = CARD
    Config = S2GConfig
    # Nothing is learned across maps: every field is an inference setting.
    inference_fields = frozenset(f for f in S2GConfig.__dataclass_fields__)
    # the GCN, its training and a segmenter on the device; scene graphs, k-NN and NBNN in numpy
    devices = frozenset({"cpu", "cuda", "mps"})

    def __init__(self, config=None, *, device="cpu", seed=0):
        super().__init__(config, device=device, seed=seed)
        enable_determinism()
        self.segmenter = None
        self.stats = MapStats()
        self.reconfigured()

    def reconfigured(self) -> None:
        c = self.config
        self.lookup = category_lookup(c.categories)
        self.sg_config = SceneGraphConfig(merge=c.merge)
        self.modalities = RGB_ONLY if c.segmenter else CARD.modalities
        if not c.segmenter:
            self.segmenter = None
        elif self.segmenter is None or str(self.segmenter.path) != c.segmenter:
            from topocli.methods.layers.local_model import Segmenter

            self.segmenter = Segmenter(c.segmenter, self.device)

    # -- scene graphs ----------------------------------------------------------------------
    def scene_graph(self, classes: np.ndarray) -> SceneGraph:
        return build_scene_graph(classes, self.lookup, self.sg_config)

    def _classes(self, semantics: np.ndarray | None, rgb: np.ndarray | None, where: str):
        if self.segmenter is not None:
            return self.segmenter(rgb[None])[0]
        if semantics is None:
            raise BackendError(f"{where} has no semantics image (or give s2g a --segmenter)")
        return semantics

    def _arrays(self, sg: SceneGraph) -> tuple[np.ndarray, np.ndarray]:
        return graph_arrays(sg, self.config.descriptor, self.config.topology)

    # -- fitting on the map ----------------------------------------------------------------
    def prepare(self, graph: TopoGraph) -> None:
        import time

        t0 = time.perf_counter()
        c = self.config
        mod = "rgb" if self.segmenter is not None else "semantics"
        views = [graph.load_view(i, mod) for i in range(graph.n_micro)]
        key = self._fit_key(views, graph.macro_of)
        hit = _MAP_FITS.get(key)
        if hit is not None:  # the same map and settings, fitted by an earlier row of this process
            self._restore(hit)
            return
        rng = np.random.default_rng(self.seed)
        self.macro_of = graph.macro_of
        self.n_classes = graph.n_macro
        samples, labels = [], []
        stats = MapStats(views=graph.n_micro)
        for i, img in enumerate(views):
            classes = self._classes(img if mod == "semantics" else None, img, f"micro node {i}")
            for k, view in enumerate([classes, *crop_views(classes, c.augment, c.crop_scale, rng)]):
                sg = self.scene_graph(view)
                if k == 0:
                    stats.nodes.append(sg.n_nodes)
                    nb, eb = sg.bits()
                    stats.node_bits.append(nb)
                    stats.edge_bits.append(eb)
                samples.append(sg)
                labels.append(int(graph.macro_of[i]))
        self.labels = np.array(labels)
        stats.samples = len(samples)
        if c.method == "gcn":
            self._fit_gcn([self._arrays(s) for s in samples])
        elif c.method == "knn":
            self.train_hist = np.stack([self._histogram(s) for s in samples])
        else:
            self._fit_nbnn(samples)
        stats.fit_seconds = time.perf_counter() - t0
        self.stats = stats
        _MAP_FITS[key] = copy.deepcopy(self._fitted())
        while len(_MAP_FITS) > MAP_FITS_KEPT:
            _MAP_FITS.pop(next(iter(_MAP_FITS)))

    def _fit_key(self, views: list[np.ndarray], macro_of: np.ndarray) -> str:
        """A digest of what a map's fit depends on: the settings, seed and device, and the
        views and their places (``s2g`` and ``s2g+rrf`` in one compare fit each map once)."""
        h = hashlib.blake2b(digest_size=20)
        h.update(repr((sorted(dataclasses.asdict(self.config).items()), self.seed)).encode())
        h.update(repr((str(self.device), self.segmenter is not None)).encode())
        for a in (np.asarray(macro_of), *views):
            update_digest(h, a)
        return h.hexdigest()

    def _fitted(self) -> dict:
        keep = ("macro_of", "n_classes", "labels", "stats", "net", "train_hist", "class_feats")
        return {k: getattr(self, k) for k in keep if hasattr(self, k)}

    def _restore(self, fitted: dict) -> None:
        for k, v in copy.deepcopy(fitted).items():
            setattr(self, k, v)

    def _histogram(self, sg: SceneGraph) -> np.ndarray:
        return histogram(sg, self.config.descriptor)

    def _fit_gcn(self, data: list[tuple[np.ndarray, np.ndarray]]) -> None:
        c = self.config
        gen = torch.Generator().manual_seed(self.seed)
        d = feature_dim(c.descriptor)
        # seeded weights made on the CPU (the same on any device), the global stream untouched
        with torch.random.fork_rng(devices=[]), torch.device("cpu"):
            torch.manual_seed(self.seed)
            self.net = S2GNet(d, c.hidden, c.layers, self.n_classes)
        self.net.to(self.device)
        opt = torch.optim.Adam(self.net.parameters(), lr=c.lr)
        y = torch.from_numpy(self.labels).to(self.device)

        def train_epoch(epoch: int) -> dict:
            order = torch.randperm(len(data), generator=gen, device="cpu").numpy()
            return minibatch_epoch(
                order,
                c.batch,
                lambda idx: nn.functional.cross_entropy(
                    self.net(*collate([data[j] for j in idx], self.device)), y[idx]
                ),
                opt,
            )

        self.net.train()
        # fitted per map in prepare: nothing to resume
        TrainingLoop("s2g", self.net, opt, epochs=c.epochs, seed=self.seed, key={}).run(train_epoch)
        self.net.eval()

    def _fit_nbnn(self, samples: list[SceneGraph]) -> None:
        """Each place's node features from all its training graphs, duplicates removed (the
        nearest-neighbour distance does not change)."""
        feats = [node_features(s, self.config.descriptor) for s in samples]
        self.class_feats = []
        for cls in range(self.n_classes):
            rows = [f for f, lab in zip(feats, self.labels, strict=True) if lab == cls and len(f)]
            d = feature_dim(self.config.descriptor)
            self.class_feats.append(
                np.unique(np.concatenate(rows), axis=0) if rows else np.zeros((0, d), np.float32)
            )

    # -- one frame -------------------------------------------------------------------------
    def place_scores(self, sg: SceneGraph) -> np.ndarray:
        """One score per place (macro id), higher is better."""
        c = self.config
        if c.method == "gcn":
            with torch.no_grad():
                logits = self.net(*collate([self._arrays(sg)], self.device))[0]
            return torch.log_softmax(logits, dim=0).cpu().numpy()
        if c.method == "knn":
            return self._knn(self._histogram(sg))
        return self._nbnn(node_features(sg, c.descriptor))

    def _knn(self, h: np.ndarray) -> np.ndarray:
        """Votes among the k nearest training histograms (L2), ties ordered by each place's
        nearest distance (a half-vote at most, so votes always decide first)."""
        dist = np.linalg.norm(self.train_hist - h, axis=1)
        k = min(self.config.k, len(dist))
        near = np.argpartition(dist, k - 1)[:k]
        votes = np.bincount(self.labels[near], minlength=self.n_classes).astype(np.float64)
        nearest = np.full(self.n_classes, np.inf)
        np.minimum.at(nearest, self.labels, dist)
        finite = np.where(np.isfinite(nearest), nearest, np.nan)
        scale = np.nanmax(finite) if np.isfinite(np.nanmax(finite)) and np.nanmax(finite) > 0 else 1
        return votes + 0.5 * (1 - np.nan_to_num(finite / scale, nan=1.0))

    def _nbnn(self, q: np.ndarray) -> np.ndarray:
        """Minus the NBNN dissimilarity: each query node's L2 distance to the nearest node
        feature of the place, averaged over the query's nodes (Tommasi & Caputo 2013)."""
        out = np.zeros(self.n_classes)
        if len(q) == 0:
            return out
        for cls, f in enumerate(self.class_feats):
            if len(f) == 0:
                out[cls] = -np.inf
                continue
            d2 = (q * q).sum(1)[:, None] + (f * f).sum(1)[None, :] - 2 * q @ f.T
            out[cls] = -np.sqrt(np.maximum(d2.min(axis=1), 0)).mean()
        return out

    def step(self, frame: Frame) -> Prediction:
        timer = StageTimer()
        with timer("extract"):
            classes = self._classes(frame.semantics, frame.rgb, f"frame {frame.index}")
            sg = self.scene_graph(classes)
        with timer("localize"):
            place = self.place_scores(sg)
            scores = place[self.macro_of]
        return Prediction.from_scores(np.nan_to_num(scores, neginf=-1e30), timer.timings)
