"""NetVLAD retrieval as a Localizer base, shared by the ``netvlad`` and ``patchnetvlad`` backends
(docs/architecture.md, 'Shared blocks': code two backends use lives once under ``topocli/``).

Local descriptors are a backbone stage's feature map, read from the shared feature cache; the
NetVLAD layer is initialised by k-means on local descriptors of the map images and, when
``train`` is on, trained as in the NetVLAD paper: graph node images as the database, flight frames
as queries, the weakly supervised triplet ranking loss with hard-negative mining (positives: the
views of the ground-truth macro node; negatives: views of macro nodes more than
``neg_min_hops - 1`` hops away, the ``negatives`` closest under the current model). The backbone
stays frozen so that training runs on cached features. Retrieval is exact inner-product search
with faiss, optionally after PCA-whitening.
"""

from __future__ import annotations

import dataclasses
import logging
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from topocli.api import FitReport, Localizer, Prediction, StageTimer
from topocli.core.digest import update_digest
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
from topocli.methods.layers.netvlad import NetVLAD, kmeans_centroids, triplet_ranking_loss
from topocli.methods.training import TrainingLoop
from topocli.search.index import SEARCH_FIELDS, SearchConfig, SearchesMap


@dataclass
class NetVLADConfig(SearchConfig):
    backbone: str = "efficientnet-lite0"
    # a local backbone checkpoint (resnet / vgg16), or an authors' NetVLAD model (Patch-NetVLAD's
    # Pittsburgh / Mapillary checkpoints, pytorch-NetVlad's, hloc's .mat): then its VGG16
    # conv5_3, clusters and WPCA are used as published, with no training and no per-map fit
    weights: str | None = None
    # local descriptors: this stage's feature map; block10 is Lite0's last stride-16 stage
    # (112-d), the counterpart of VGG16 conv5 in NetVLAD / Patch-NetVLAD
    stage: str = "block10"
    # "long:L" (aspect kept, ≤ 2× upsampling), "HxW" or N (square): topocli.features.input_size;
    # long:640 gives 480 × 640 → a 30 × 40 map for 4:3 photographs, 256² → 16 × 16 for 128² renders
    image_size: ImageSize = "long:640"
    clusters: int = 64  # K (NetVLAD: 64)
    alpha: float = 100.0  # soft-assignment sharpness of the k-means initialisation
    pca_dim: int = 0  # PCA-whitening to this many dimensions (0: none; Patch-NetVLAD 4096/512/128)
    # WPCA samples: every map image's global descriptor and the patch-level descriptors of its
    # pca_patch-cell windows (a map of 40 images gives tens of thousands), at most pca_samples;
    # with fewer than pca_min_ratio samples per output dimension WPCA falls back to none (said in
    # train_info and as a warning), never to a silently smaller dimension
    pca_patch: int = 5
    pca_samples: int = 20_000
    pca_min_ratio: float = 2.0
    kmeans_descriptors: int = 50_000  # local descriptors sampled for k-means
    train: bool = True  # False: training-free (k-means clusters only)
    # training-free clusters and WPCA come from "map" (each environment's own map images, fitted
    # in prepare: results do not depend on the order environments come in) or "train" (the
    # training sets given to fit, then frozen)
    fit_on: str = "map"
    epochs: int = 8
    lr: float = 1e-4  # Adam (Patch-NetVLAD's training uses 1e-4)
    margin: float = 0.1  # triplet margin m of the NetVLAD paper
    batch_size: int = 16  # queries per step
    negatives: int = 10  # hardest negatives per query (NetVLAD: 10)
    neg_min_hops: int = 3  # negatives lie more than 2 hops from the ground-truth node
    queries_per_epoch: int = 2000  # sampled training frames per epoch
    # mixed precision of the backbone, the network and its training (--precision): fp32, bf16,
    # fp16 (inference only); a checkpoint runs at any precision
    precision: str = "fp32"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_precision(self.precision)
        if self.clusters < 2:
            raise ValueError("clusters must be >= 2")
        if self.fit_on not in ("map", "train"):
            raise ValueError("fit_on must be 'map' or 'train'")
        if self.pca_dim < 0 or self.pca_patch < 1 or self.pca_min_ratio <= 0:
            raise ValueError("pca_dim >= 0, pca_patch >= 1 and pca_min_ratio > 0 required")
        InputSize.parse(self.image_size)  # ValueError names the bad value


def published_model(c: NetVLADConfig):
    """The authors' NetVLAD model ``c.weights`` names (topocli.features.published), or None
    when there is none or it is a plain backbone checkpoint."""
    if not c.weights:
        return None
    from topocli.features.published import read_published_netvlad

    return read_published_netvlad(c.weights)


def adopt_published(c: NetVLADConfig, m) -> NetVLADConfig:
    """``c`` with the published model's backbone, cut, clusters and WPCA size (the defaults give
    way; another backbone or stage asked for explicitly is an error), training off."""
    import dataclasses

    defaults = NetVLADConfig()
    for field, want in (("backbone", "vgg16"), ("stage", "conv5_3")):
        have = getattr(c, field)
        if have not in (want, getattr(defaults, field)):
            raise BackendError(
                f"{m.path}: a VGG16 conv5_3 NetVLAD model ({m.describe()}); {field}={have} "
                "cannot use it"
            )
    return dataclasses.replace(
        c, backbone="vgg16", stage="conv5_3", clusters=m.clusters, pca_dim=m.pca_dim, train=False
    )


# Training-free fits (clusters + WPCA) of recently prepared maps, by a digest of the map and the
# settings that shape the fit (see NetVLADBase._fit_on_map); insertion order = age.
_MAP_FITS: dict[str, tuple[dict[str, np.ndarray], dict]] = {}
# a compare visits every map once per row: keep a benchmark's worth (≈ 15 MB each)
MAP_FITS_KEPT = 64


def _read_only(a: np.ndarray) -> torch.Tensor:
    """A tensor over ``a`` without a copy, also where ``a`` is frozen (a published WPCA, 512 MB:
    only read here, so torch's warning about non-writable arrays does not apply)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "The given NumPy array is not writable")
        return torch.from_numpy(a)


class NetVLADDescriptor(StageMaps, SearchesMap):
    """NetVLAD descriptors of a map and its queries — local stage maps from the feature cache,
    the NetVLAD layer (k-means initialised, optionally triplet-trained), WPCA — with no
    Localizer interface: the component that :class:`NetVLADBase` retrieves with and that
    GRNN's geometric-consistency module (:class:`topocli.methods.rerank.consistency.
    GeometricConsistency`) owns."""

    name = "netvlad"
    # where fit() keeps its resumable training state (``topocli train`` sets it; GRNN passes
    # its own for its consistency module's NetVLAD)
    work_dir: Path | None = None
    device = "cpu"  # the torch device (a NetVLADBase's is the backend's)

    def __init__(self, config: NetVLADConfig | None = None, seed: int = 0):
        self.config = config or NetVLADConfig()
        self.seed = seed
        self.train_info: dict = {}
        self._setup()

    def _setup(self) -> None:
        enable_determinism()
        self.published = published_model(self.config)
        if self.published is not None:
            self.config = adopt_published(self.config, self.published)
        c = self.config
        self.setup_stage_maps(
            c.backbone, c.weights, c.stage, c.image_size, self.device, c.precision
        )
        if self.published is not None:  # the backbone holds the encoder now: keep the rest
            self.published = dataclasses.replace(self.published, backbone={})
        with torch.random.fork_rng(devices=[]):  # seeded: a checkpoint's bytes follow --seed
            torch.manual_seed(self.seed)
            self.layer = NetVLAD(c.clusters, self.map_shape[0], alpha=c.alpha).to(self.device)
        self.initialised = False  # clusters (and WPCA) learnt in fit() or loaded
        self.pca_mean: np.ndarray | None = None
        self.pca_proj: np.ndarray | None = None
        self.pca_bias: np.ndarray | None = None  # a published WPCA's (Wx + b); ours: none
        self.pca_info: dict = {}
        if self.published is not None:
            self._use_published(self.published)

    def _use_published(self, m) -> None:
        """The published model's NetVLAD layer and WPCA (y = W v + b, then L2), frozen."""
        # copies of the frozen (read-only) arrays: copy_ moves them to the layer's device
        with torch.no_grad():
            self.layer.centroids.copy_(torch.tensor(m.centroids))
            self.layer.conv.weight.copy_(torch.tensor(m.assign_weight)[:, :, None, None])
            bias = m.assign_bias if m.assign_bias is not None else np.zeros(m.clusters, np.float32)
            self.layer.conv.bias.copy_(torch.tensor(bias))
        if m.wpca_weight is not None:
            kd = m.wpca_weight.shape[1]
            self.pca_mean = np.zeros(kd, np.float32)
            self.pca_proj = m.wpca_weight.T  # a view: the published 4096 × 32,768 is 512 MB
            self.pca_bias = np.zeros(m.pca_dim, np.float32) if m.wpca_bias is None else m.wpca_bias
            self.pca_info = {"dim": m.pca_dim, "published": True}
        self.initialised = True
        self.train_info = {"mode": "published", "weights": str(m.path), "layout": m.layout}

    @property
    def needs_training(self) -> bool:
        # training-free and fitted per map in prepare, or published: fit() has nothing to learn
        if self.published is not None:
            return False
        return self.config.train or self.config.fit_on == "train"

    # -- descriptors ------------------------------------------------------------------------
    @torch.no_grad()
    def describe(self, feats: np.ndarray, batch: int = 256) -> np.ndarray:
        """NetVLAD (then PCA-whitened, L2-normalised) descriptors of flattened stage maps."""
        self.layer.eval()
        with autocast(self.device, self.config.precision):
            out = np.concatenate(
                [
                    self.layer(self._maps(feats[s : s + batch])).float().cpu().numpy()
                    for s in range(0, len(feats), batch)
                ]
            )
        if self.pca_proj is not None:  # in torch: see PCAProjection.transform
            t = (torch.from_numpy(out) - torch.from_numpy(self.pca_mean)) @ _read_only(
                self.pca_proj
            )
            if self.pca_bias is not None:
                t = t + _read_only(self.pca_bias)
            out = torch.nn.functional.normalize(t, dim=1, eps=1e-12).numpy()
        return out.astype(np.float32)

    def _init_clusters(self, db_feats: np.ndarray, mark: bool = True) -> None:
        rng = np.random.default_rng(self.seed)
        local = (
            self._maps(db_feats)
            .flatten(2)
            .transpose(1, 2)
            .reshape(-1, self.map_shape[0])
            .cpu()
            .numpy()
        )
        pick = rng.choice(
            len(local), size=min(len(local), self.config.kmeans_descriptors), replace=False
        )
        self.layer.init_from_centroids(
            kmeans_centroids(local[pick], self.config.clusters, seed=self.seed)
        )
        self.initialised = mark

    # -- training ---------------------------------------------------------------------------
    def fit(self, data, sets=("train",), progress=None) -> FitReport:
        if self.published is not None:  # the authors' trained model: nothing to learn
            return FitReport(epochs=0, seconds=0.0)
        if self.config.train:
            check_training_precision(self.name, self.config.precision)
        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        t0 = time.perf_counter()
        seqs = data.sequences(list(sets))
        envs = list(dict.fromkeys(s.env_id for s in seqs))
        if not self.config.train and self.config.fit_on == "map":
            # training-free, fitted on each environment's own map in prepare: nothing to learn
            self.initialised = False
            self.train_info = {"mode": "kmeans", "fit_on": "map", "environments": 0}
            return FitReport(epochs=0, seconds=time.perf_counter() - t0)
        first = data.environments[envs[0]].graph
        self.use_map(first)
        db, queries = {}, []
        for env_id in envs:
            g = data.environments[env_id].graph
            db[env_id] = (g, self.provider.for_paths([g.view_path(i) for i in range(g.n_micro)]))
        for s in seqs if self.config.train else ():  # training-free mode needs only the maps
            keep = [r for r in s.records if r.gt_macro >= 0]
            if keep:
                queries.append(
                    (
                        s.env_id,
                        np.array([r.gt_macro for r in keep]),
                        self.provider.for_paths([r.rgb for r in keep]),
                    )
                )
        if self.config.train and not queries:
            raise BackendError("netvlad: the training sets have no frames with ground truth")
        self._init_clusters(np.concatenate([f for _, f in db.values()]))
        history = []
        if self.config.train:
            opt = torch.optim.Adam(self.layer.parameters(), lr=self.config.lr)
            flat = [
                (e, int(m), f)
                for e, macros, feats in queries
                for m, f in zip(macros, feats, strict=True)
            ]
            data_key = {"dataset": str(Path(data.root).resolve()), "queries": len(flat)}
            loop = TrainingLoop.for_backend(self, self.layer, opt, data_key, rng=rng, say=progress)
            history = loop.run(lambda epoch: self._epoch(db, flat, rng, opt)).history
        if self.config.pca_dim:
            self._fit_pca(np.concatenate([f for _, f in db.values()]))
        self.train_info = {
            "queries": sum(len(m) for _, m, _ in queries),
            "environments": len(envs),
            "mode": "triplet" if self.config.train else "kmeans",
            "fit_on": "train",
            "input_hw": list(self.input_hw),
            "pca": self.pca_info,
        }
        return FitReport(epochs=len(history), seconds=time.perf_counter() - t0, history=history)

    def _epoch(self, db, flat, rng, opt) -> dict[str, float]:
        """One epoch of triplet training: the record of its mean loss and its triplets."""
        c = self.config
        pick = rng.choice(len(flat), size=min(len(flat), c.queries_per_epoch), replace=False)
        desc = {e: self.describe(f) for e, (_, f) in db.items()}
        qdesc = self.describe(np.stack([flat[k][2] for k in pick]))
        triplets = []
        for k, pos, neg in self.mine_triplets(db, flat, pick, desc, qdesc):
            env, _, qf = flat[k]
            feats = db[env][1]
            triplets.append((qf, feats[pos], feats[neg]))
        self.layer.train()
        total, n = 0.0, 0
        for s in range(0, len(triplets), c.batch_size):
            chunk = triplets[s : s + c.batch_size]
            npos = min(len(t[1]) for t in chunk)
            with autocast(self.device, c.precision):
                qs = self.layer(self._maps(np.stack([t[0] for t in chunk])))
                ps = self.layer(self._maps(np.concatenate([t[1][:npos] for t in chunk])))
                ns = self.layer(self._maps(np.concatenate([t[2] for t in chunk])))
            ps = ps.float().reshape(len(chunk), npos, -1)
            ns = ns.float().reshape(len(chunk), c.negatives, -1)
            loss = triplet_ranking_loss(qs.float(), ps, ns, c.margin)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(chunk)
            n += len(chunk)
        return {"loss": total / max(n, 1), "samples": n}

    def mine_triplets(
        self, db, flat, pick, desc, qdesc
    ) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """NetVLAD's weakly supervised triplets, one per picked query ``k`` of ``flat``
        ((environment, place, map) rows): its positives, every view of its own place (the loss
        takes the closest), and its ``negatives`` hardest negatives, the views at least
        ``neg_min_hops`` hops away most similar to the query's current descriptor (``qdesc``,
        against each map's ``desc``; ties in index order), repeated in turn when there are
        fewer. A query with no negative gives no triplet. Returns (k, positive views, negative
        views)."""
        c = self.config
        out = []
        for q, k in zip(qdesc, pick, strict=True):
            env, macro, _ = flat[k]
            g, _ = db[env]
            hops = g.hop_distances[macro][g.macro_of]
            pos = np.flatnonzero(g.macro_of == macro)
            neg = np.flatnonzero(hops >= c.neg_min_hops)
            if len(neg) == 0:
                continue
            hardest = neg[np.argsort(-(desc[env][neg] @ q), kind="stable")[: c.negatives]]
            if len(hardest) < c.negatives:
                hardest = np.resize(hardest, c.negatives)
            out.append((int(k), pos, hardest))
        return out

    def pca_samples(self, db_feats: np.ndarray) -> np.ndarray:
        """WPCA training samples: the global NetVLAD descriptor of every map image and the
        patch-level descriptors of its ``pca_patch``-cell windows (stride 1), deterministically
        subsampled to ``pca_samples``. Patch-NetVLAD fits its WPCA on a training set of tens of
        thousands of images; one environment's map has tens of images but tens of thousands
        of windows, and its patch descriptors are what the re-ranker projects."""
        from topocli.methods.layers.patches import patch_descriptors_batch

        c = self.config
        rng = np.random.default_rng(self.seed)
        glob = self.describe(db_feats)
        maps = self._maps(db_feats)
        per_map = max(1, (c.pca_samples - len(glob)) // max(len(maps), 1))
        parts = [glob]
        for s in range(0, len(maps), 16):
            for (patches,) in patch_descriptors_batch(self.layer, maps[s : s + 16], (c.pca_patch,)):
                pick = rng.choice(len(patches), size=min(per_map, len(patches)), replace=False)
                parts.append(patches[np.sort(pick)])
        return np.concatenate(parts)[: c.pca_samples]

    def _fit_pca(self, db_feats: np.ndarray) -> None:
        """PCA-whitening (Patch-NetVLAD's WPCA) learnt on :meth:`pca_samples`; falls back to no
        PCA, and says so, when there are too few samples for the requested dimension."""
        from topocli.features.pca import PCAProjection

        c = self.config
        self.pca_proj = self.pca_mean = None
        x = self.pca_samples(db_feats)
        dim = c.pca_dim
        need = int(np.ceil(c.pca_min_ratio * dim))
        if dim > x.shape[1] or len(x) < need:
            why = (
                f"the descriptors have only {x.shape[1]} dimensions"
                if dim > x.shape[1]
                else f"{len(x)} samples < {need} needed"
            )
            self.pca_info = {
                "dim": 0,
                "requested": dim,
                "samples": len(x),
                "fallback": f"{why} for {dim} dimensions: no PCA",
            }
            logging.getLogger("topocli").warning(
                "%s: WPCA to %d dimensions: %s; using no PCA", self.name, dim, why
            )
            return
        pca = PCAProjection.fit(x, dim, seed=self.seed)
        var = np.maximum(pca.explained_variance_ratio * x.var(axis=0).sum(), 1e-12)
        self.pca_mean = pca.mean
        self.pca_proj = (pca.components.T / np.sqrt(var)[None, :]).astype(np.float32)
        self.pca_info = {"dim": dim, "samples": len(x)}

    # -- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        state = {
            f"netvlad.{k}": v.detach().cpu().numpy() for k, v in self.layer.state_dict().items()
        }
        if self.pca_proj is not None:
            state.update({"pca.mean": self.pca_mean, "pca.projection": self.pca_proj})
        if self.pca_bias is not None:
            state["pca.bias"] = self.pca_bias
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.layer.load_state_dict(
            {
                k.removeprefix("netvlad."): torch.as_tensor(v)
                for k, v in state.items()
                if k.startswith("netvlad.")
            }
        )
        if "pca.mean" in state:
            self.pca_mean, self.pca_proj = state["pca.mean"], state["pca.projection"]
        self.pca_bias = state.get("pca.bias")
        # a training-free checkpoint fitted per map carries no clusters worth keeping
        self.initialised = self.needs_training or self.published is not None

    # -- inference --------------------------------------------------------------------------
    def prepare(self, graph: TopoGraph) -> None:
        self.use_map(graph)
        feats = self.provider.for_paths([graph.view_path(i) for i in range(graph.n_micro)])
        if not self.initialised:
            # training-free (or never trained): k-means and WPCA on this map's own images, for
            # every map anew, so no environment's result depends on which came before it
            self._fit_on_map(feats)
        self.db_maps = feats
        self.db = self.describe(feats)
        self.index_map(self.db)

    def _fit_on_map(self, feats: np.ndarray) -> None:
        """k-means (and WPCA) on one map's images; the same fit for the same map and settings
        is reused across backends of one process (``netvlad:kmeans-pca512``, ``patchnetvlad:5``
        and its variants fit identical clusters and WPCA: 20 s a map at 30 × 40)."""
        key = self._map_fit_key(feats)
        hit = _MAP_FITS.get(key)
        if hit is None:
            self._init_clusters(feats, mark=False)
            self.pca_proj = self.pca_mean = None
            self.pca_info = {}
            if self.config.pca_dim:
                self._fit_pca(feats)
            hit = (
                {k: np.array(v, copy=True) for k, v in self.state_dict().items()},
                dict(self.pca_info),
            )
            _MAP_FITS[key] = hit
            while len(_MAP_FITS) > MAP_FITS_KEPT:
                _MAP_FITS.pop(next(iter(_MAP_FITS)))
        state, info = hit
        self.layer.load_state_dict(
            {
                k.removeprefix("netvlad."): torch.as_tensor(v)
                for k, v in state.items()
                if "netvlad." in k
            }
        )
        self.pca_mean, self.pca_proj = state.get("pca.mean"), state.get("pca.projection")
        self.pca_info = dict(info)

    def _map_fit_key(self, feats: np.ndarray) -> str:
        import hashlib

        c = self.config
        h = hashlib.blake2b(digest_size=20)
        fields = (c.backbone, c.weights, c.stage, c.clusters, c.alpha, c.kmeans_descriptors,
                  c.precision)  # fmt: skip
        pca = (c.pca_dim, c.pca_patch, c.pca_samples, c.pca_min_ratio) if c.pca_dim else ()
        h.update(repr((fields, pca, self.seed, self.input_hw, feats.shape)).encode())
        update_digest(h, feats)
        return h.hexdigest()

    def retrieve(
        self, frame, timer: StageTimer, at_least: int = 0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(the frame's stage map, the searched micro ids and their NetVLAD similarities: every
        micro node, or an approximate index's shortlist — at least ``at_least`` — on a large
        map)."""
        with timer("extract"):
            qmap = self.query_map(frame)
            q = self.describe(qmap)
        with timer("localize"):
            ids, sims = self.search.candidates(q[0], at_least)
        return qmap[0], ids, sims


class NetVLADBase(NetVLADDescriptor, Localizer):
    """NetVLAD retrieval over micro-node images; subclasses set ``name`` and ``variants``."""

    modalities = frozenset({"rgb"})
    temporal = False
    trainable = True
    Config = NetVLADConfig
    devices = frozenset({"cpu", "cuda", "mps"})
    inference_fields = SEARCH_FIELDS | {"precision"}

    def reconfigured(self) -> None:
        self.set_precision(self.config.precision)

    def __init__(self, config=None, *, device="cpu", seed=0):
        Localizer.__init__(self, config, device=device, seed=seed)
        self._setup()

    def step(self, frame) -> Prediction:
        timer = StageTimer()
        _, ids, sims = self.retrieve(frame, timer)
        return Prediction.from_candidates(ids, sims, len(self.search), timer.timings)
