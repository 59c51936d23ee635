"""The `mlf` backend: the graph localizers' input features (MLF + PCA), ranked by cosine."""

import numpy as np
import pytest
from conftest import assert_checkpoint_reproduces
from topocli_grnn import GRNNConfig, GRNNLocalizer
from topocli_mlf import MLFConfig, MLFLocalizer

from topocli.backend import create_backend
from topocli.data.native import load_dataset
from topocli.features.pca import PCAProjection


def test_scores_are_the_cosine_of_the_same_pca_features_grnn_uses(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    loc = MLFLocalizer(MLFConfig(feature_dim=16))
    loc.fit(ds, ["train"])
    # the PCA is the graph localizers' one: fitted on the training graphs' node images
    grnn = GRNNLocalizer(GRNNConfig(feature_dim=16, rerank="none", gc_train=False, epochs=1))
    grnn.fit(ds, ["train"])
    assert np.allclose(loc.pca.components, grnn.pca.components, atol=1e-5)
    seq = ds.sequences(["test"])[0]
    g = ds.environments[seq.env_id].graph
    loc.prepare(g)
    frame = next(iter(seq.frames(loc.modalities)))
    got = loc.step(frame).scores
    x = grnn.node_features(g)
    u = grnn.frame_features(frame)[0]
    want = (x / np.linalg.norm(x, axis=1, keepdims=True)) @ (u / np.linalg.norm(u))
    assert np.allclose(got, want, atol=1e-5)
    assert_checkpoint_reproduces(loc, ds, tiny_dataset.parent / "ckpt")


def test_map_variant_is_training_free_and_fits_on_each_map(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    loc = create_backend("mlf:map")
    assert not loc.needs_training and create_backend("mlf").needs_training
    assert not create_backend("mlf:raw").needs_training
    seq = ds.sequences(["test"])[0]
    g = ds.environments[seq.env_id].graph
    loc.prepare(g)
    raw = loc._node_raw(g)
    ref = PCAProjection.fit(raw, min(512, len(raw)), seed=0)
    assert np.allclose(np.abs(loc.pca.components), np.abs(ref.components), atol=1e-4)
    preds = loc.localize(seq)
    assert len(preds) == len(seq)


def test_untrained_row_says_so_and_bad_config_is_refused(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    from topocli.errors import BackendError

    with pytest.raises(BackendError, match="not trained"):
        MLFLocalizer().prepare(ds.environments[ds.sequences(["test"])[0].env_id].graph)
    for bad in ({"pca_on": "x"}, {"normalize": "l1"}, {"feature_dim": -1}):
        with pytest.raises(ValueError):
            MLFConfig(**bad)
