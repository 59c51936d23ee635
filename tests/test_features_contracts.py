"""Small contracts of the feature modules, worked out by hand: the input-size grammar and its
limits, the PCA's checks, solver choice, defaults and dtypes, and the ImageNet centre crop."""

import cv2
import numpy as np
import pytest

from topocli.errors import InputError
from topocli.features.diagnostics import center_crop
from topocli.features.input_size import InputSize
from topocli.features.pca import PCAProjection, unit_rows


@pytest.mark.parametrize(
    ("value", "expect"),
    [
        (16, InputSize("exact", hw=(16, 16))),
        ("256", InputSize("exact", hw=(256, 256))),
        (" Long:32 ", InputSize("long", long_side=32)),
        ("16x20", InputSize("exact", hw=(16, 20))),
    ],
)
def test_input_sizes_at_their_limits_parse(value, expect):
    assert InputSize.parse(value) == expect


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (True, "image_size True: expected 'long:L', 'HxW' or an integer"),
        (15, "image_size 15: at least 16 pixels"),
        ("long:31", "image_size 'long:31': the long side needs at least 32 pixels"),
        ("15x20", "image_size '15x20': at least 16 pixels a side"),
        ("20x15", "image_size '20x15': at least 16 pixels a side"),
        ("15", "image_size 15: at least 16 pixels"),
        ("wide", "image_size 'wide': expected 'long:L', 'HxW' or an integer"),
    ],
)
def test_input_sizes_out_of_range_say_why(value, message):
    with pytest.raises(ValueError) as e:
        InputSize.parse(value)
    assert str(e.value) == message


def test_pca_refuses_too_few_dimensions_or_samples_naming_which():
    rng = np.random.default_rng(0)
    with pytest.raises(InputError) as e:
        PCAProjection.fit(rng.normal(size=(100, 8)), dim=16)
    assert e.value.message == "PCA to 16 dimensions: the features have only 8"
    assert e.value.hint == "ask for at most 8 (--param BACKEND.feature_dim or BACKEND.pca_dim)"
    with pytest.raises(InputError) as e:
        PCAProjection.fit(rng.normal(size=(10, 40)), dim=16)
    assert e.value.message == "PCA to 16 dimensions needs at least 16 training samples, got 10"
    assert e.value.hint == (
        "use more training graphs, or fewer dimensions (--param BACKEND.feature_dim or "
        "BACKEND.pca_dim)"
    )


def test_pca_uses_the_randomised_solver_only_when_it_pays(monkeypatch):
    import sklearn.decomposition

    seen = []
    real = sklearn.decomposition.PCA

    def spy(**kw):
        seen.append((kw["n_components"], kw["svd_solver"], kw["random_state"]))
        return real(**kw)

    monkeypatch.setattr(sklearn.decomposition, "PCA", spy)
    rng = np.random.default_rng(1)
    PCAProjection.fit(rng.normal(size=(40, 33)), dim=16, seed=5)  # 33 > 2 · 16: randomised
    PCAProjection.fit(rng.normal(size=(40, 32)), dim=16, seed=5)  # 32 = 2 · 16: exact
    assert seen == [(16, "randomized", 5), (16, "full", 5)]


def test_pca_defaults_to_512_dimensions_seed_0_and_float32_arrays():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(1100, 1100)).astype(np.float32)
    pca = PCAProjection.fit(x)
    assert pca.components.shape == (512, 1100)
    assert {pca.mean.dtype, pca.components.dtype, pca.explained_variance_ratio.dtype} == {
        np.dtype(np.float32)
    }
    again = PCAProjection.fit(x, seed=0)
    assert np.array_equal(pca.components, again.components)
    back = PCAProjection.from_state_dict(pca.state_dict("p."), "p.")
    for a, b in zip(
        (back.mean, back.components, back.explained_variance_ratio),
        (pca.mean, pca.components, pca.explained_variance_ratio),
        strict=True,
    ):
        assert a is b
    rows = unit_rows(np.array([[3.0, 4.0], [0.0, 0.0]]))
    assert rows.dtype == np.float32 and np.array_equal(rows, np.float32([[0.6, 0.8], [0, 0]]))


def test_center_crop_is_resize_to_256_then_the_central_224_by_hand():
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (300, 400, 3), dtype=np.uint8)
    # the short side 300 → 256 (224 / 0.875), the long side 400 → 341; then the middle 224²
    big = cv2.resize(img, (341, 256), interpolation=cv2.INTER_AREA)
    expect = big[16 : 16 + 224, 58 : 58 + 224]
    out = center_crop(img)
    assert out.shape == (224, 224, 3) and np.array_equal(out, expect)
    tall = rng.integers(0, 256, (400, 300, 3), dtype=np.uint8)
    big = cv2.resize(tall, (256, 341), interpolation=cv2.INTER_AREA)
    assert np.array_equal(center_crop(tall), big[58 : 58 + 224, 16 : 16 + 224])


def test_stage_maps_of_a_warmed_sequence_come_from_the_warm_up_and_equal_live_ones(
    tiny_dataset, monkeypatch
):
    """After ``warm(seq)`` a frame of that sequence is read from the warm-up (no extraction),
    one 1 × D row, equal to what live extraction gives (to the cache's float16); a frame without a path is extracted."""
    from dataclasses import replace

    from topocli.data.native import load_dataset
    from topocli.nn.netvlad_retrieval import NetVLADConfig, NetVLADDescriptor

    ds = load_dataset(tiny_dataset)
    seq = ds.sequences(["test"])[0]
    d = NetVLADDescriptor(NetVLADConfig(train=False, image_size=64, clusters=8))
    d.use_images_of(seq.records[0].rgb)
    frames = list(seq.frames())[:3]
    live = [d.provider.for_frame(f.rgb, None) for f in frames]
    d.warm(seq)
    calls = []
    real = d.provider.for_frame
    monkeypatch.setattr(
        d.provider, "for_frame", lambda rgb, path: calls.append(path) or real(rgb, path)
    )
    for f, want in zip(frames, live, strict=True):
        got = d.query_map(f)
        # the warm-up reads the feature cache, which stores float16
        assert got.shape == (1, want.shape[1]) and np.allclose(got, want, rtol=1e-3, atol=1e-2)
    assert calls == []
    bare = replace(frames[1], path=None)
    assert np.allclose(d.query_map(bare), live[1], atol=1e-5) and calls == [None]
