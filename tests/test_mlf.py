"""The `mlf` backend: the graph localizers' input features (MLF + PCA), ranked by cosine.

Expected values are computed in numpy from the image pixels, with a hand backbone whose block
outputs are known (the preprocessed image and one subsampled channel) — not from the project's
features or PCA. Paper: S. Felicioni, B. M. Rizzo, C. Tortorici, G. Costante, "Vision-based
Topological Localization for MAVs", §III-B1 (MLF) and §III-C2 (PCA fitted on the training
graphs' node features)."""

import time

import numpy as np
import pytest
from helpers import assert_checkpoint_reproduces
from topocli_mlf import MLFConfig, MLFLocalizer
from torch import nn

from topocli.backends import create_backend
from topocli.data.native import load_dataset


class _Crop(nn.Module):
    def forward(self, x):
        return x[:, 2:3, ::4, ::4]


def _hand_backbone():
    """Blocks "b0" = the image scaled to [−1, 1] (3 × H × W), "b1" = its channel 2 every 4
    pixels (1 × H/4 × W/4)."""
    from topocli.features.backbones import Backbone

    class Hand(Backbone):
        name = "hand"
        input_mode = "tf"  # (x − 127.5) / 127.5

        def __init__(self):
            super().__init__()
            self._add("b0", nn.Identity())
            self._add("b1", _Crop())

        def block_stages(self):
            return ["b0", "b1"]

    return Hand()


@pytest.fixture
def hand_features(monkeypatch):
    """Every backbone is the hand one; no feature cache (its float16 shards would round)."""
    monkeypatch.setattr(
        "topocli.features.extract.create_backbone", lambda name, weights=None: _hand_backbone()
    )
    monkeypatch.setattr("topocli.features.provider.dataset_root_of", lambda directory: None)


def _read(path) -> np.ndarray:
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_COLOR)[:, :, ::-1]


def _pool4(a: np.ndarray) -> np.ndarray:
    """C × H × W (H, W multiples of 4) → C × 4 × 4 cell means."""
    c, h, w = a.shape
    return a.reshape(c, 4, h // 4, 4, w // 4).mean(axis=(2, 4))


def _np_mlf(rgb: np.ndarray) -> np.ndarray:
    """§III-B1 on the hand backbone: each block average-pooled to 4 × 4, flattened, concatenated."""
    f = (rgb.astype(np.float64).transpose(2, 0, 1) - 127.5) / 127.5
    return np.concatenate([_pool4(f).ravel(), _pool4(f[2:3, ::4, ::4]).ravel()])


def _np_pca(feats: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(mean, top-k right singular vectors of the centred features)."""
    mu = feats.mean(axis=0)
    return mu, np.linalg.svd(feats - mu, full_matrices=False)[2][:k]


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def test_scores_are_the_cosine_of_pca_features_fitted_on_the_training_graphs(
    tiny_dataset, hand_features
):
    """§III-C2: the PCA (to ``feature_dim``) is fitted only on the node features of the
    training graphs; a map's views and the frame are projected, x ↦ (x − μ) Vᵀ, and ranked by
    cosine. Reference: numpy MLF of the image files, numpy SVD of the training graph's 32 views,
    the cosine."""
    ds = load_dataset(tiny_dataset)
    loc = MLFLocalizer(MLFConfig(feature_dim=16))
    t0 = time.perf_counter()
    report = loc.fit(ds, ["train"])
    assert report.epochs == 1 and 0.0 < report.seconds <= time.perf_counter() - t0
    train_envs = dict.fromkeys(s.env_id for s in ds.sequences(["train"]))
    n_views = sum(ds.environments[e].graph.n_micro for e in train_envs)
    assert loc.train_info == {"environments": len(train_envs), "node_images": n_views}
    feats = np.concatenate(
        [
            np.stack([_np_mlf(_read(g.view_path(i))) for i in range(g.n_micro)])
            for g in (ds.environments[e].graph for e in train_envs)
        ]
    )
    mu, vt = _np_pca(feats, 16)
    seq = ds.sequences(["test"])[0]
    g = ds.environments[seq.env_id].graph
    loc.prepare(g)
    nodes = np.stack([_np_mlf(_read(g.view_path(i))) for i in range(g.n_micro)])
    x = _unit((nodes - mu) @ vt.T)
    for frame in list(seq.frames(loc.modalities))[:3]:
        q = _unit((_np_mlf(frame.rgb) - mu) @ vt.T)
        assert loc.step(frame).scores == pytest.approx(x @ q, abs=1e-4)
    assert_checkpoint_reproduces(loc, ds, tiny_dataset.parent / "ckpt")


def test_map_variant_is_training_free_and_fits_on_each_map(tiny_dataset, hand_features):
    """``mlf:map`` fits the PCA on the map's own views: with as many components as views the
    projection keeps every inner product of the centred features, (x_a − μ)·(x_b − μ); the
    ``l2`` variant first scales each MLF vector to unit norm."""
    ds = load_dataset(tiny_dataset)
    loc = create_backend("mlf:map")
    assert not loc.needs_training and create_backend("mlf").needs_training
    assert not create_backend("mlf:raw").needs_training
    seq = ds.sequences(["test"])[0]
    g = ds.environments[seq.env_id].graph
    loc.prepare(g)
    feats = np.stack([_np_mlf(_read(g.view_path(i))) for i in range(g.n_micro)])
    assert loc.pca.mean == pytest.approx(feats.mean(axis=0), abs=1e-5)
    proj = loc.pca.transform(feats.astype(np.float32))
    centred = feats - feats.mean(axis=0)
    assert proj @ proj.T == pytest.approx(centred @ centred.T, abs=1e-3)
    l2 = MLFLocalizer(MLFConfig(pca_on="map", normalize="l2", feature_dim=12))
    l2.prepare(g)
    mu, vt = _np_pca(_unit(feats), 12)
    frame = next(iter(seq.frames(l2.modalities)))
    q = _unit((_unit(_np_mlf(frame.rgb)) - mu) @ vt.T)
    assert l2.step(frame).scores == pytest.approx(_unit((_unit(feats) - mu) @ vt.T) @ q, abs=1e-4)
    preds = loc.localize(seq)
    assert len(preds) == len(seq)


def test_untrained_row_says_so_and_bad_config_is_refused(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    from topocli.core.errors import BackendError

    with pytest.raises(BackendError, match="not trained"):
        MLFLocalizer().prepare(ds.environments[ds.sequences(["test"])[0].env_id].graph)
    for bad in ({"pca_on": "x"}, {"normalize": "l1"}, {"feature_dim": -1}):
        with pytest.raises(ValueError):
            MLFConfig(**bad)


def test_image_size_reaches_the_feature_spec_and_empty_training_sets_are_named():
    """``image_size`` (the images' own size by default) is the size the backbone reads; a
    fit on sets without sequences says so by the backend's name."""
    from types import SimpleNamespace

    from topocli.core.errors import BackendError

    assert MLFLocalizer().provider.extractor.spec.image_size is None
    assert MLFLocalizer(MLFConfig(image_size=96)).provider.extractor.spec.image_size == 96
    assert MLFLocalizer(MLFConfig(image_size="64x96")).provider.extractor.spec.image_size == (
        64,
        96,
    )
    empty = SimpleNamespace(sequences=lambda sets: [])
    with pytest.raises(BackendError) as e:
        MLFLocalizer().fit(empty)
    assert str(e.value) == "mlf: the training sets have no sequences"
