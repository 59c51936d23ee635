"""Small contracts of the feature modules, worked out by hand: the input-size grammar and its
limits, the PCA's checks, solver choice, defaults and dtypes, the ImageNet centre crop, and the
extractor's batching, threads, resizing and stages."""

import os
import sys

import cv2
import numpy as np
import pytest
import torch

from topocli.core.errors import InputError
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
        (None, InputSize("native")),
    ],
)
def test_input_sizes_at_their_limits_parse(value, expect):
    assert InputSize.parse(value) == expect


def test_one_input_size_type_for_every_backend_config():
    """Every backend's image_size (and GRNN's gc_image_size) is an ``ImageSize``, parsed by
    InputSize; a backend built around a fixed input says so for a policy it cannot take."""
    import typing

    from topocli.backends import backend_class, installed_backends
    from topocli.features.input_size import ImageSize

    fields = {}
    for name in installed_backends():
        hints = typing.get_type_hints(backend_class(name).Config)
        for f in ("image_size", "gc_image_size"):
            if f in hints:
                fields[f"{name}.{f}"] = hints[f]
    assert set(fields.values()) == {ImageSize}
    assert sorted(fields) == [
        "csmg.image_size", "goln.image_size", "grnn.gc_image_size", "grnn.image_size",
        "mlf.image_size", "netvlad.image_size", "patchnetvlad.image_size",
        "stgln.image_size", "tcgat.image_size", "transfer.image_size",
    ]  # fmt: skip
    fixed = InputSize.parse("long:640")
    for who, native in (("grnn", True), ("tcgat", False)):
        with pytest.raises(ValueError, match=f"image_size: {who} takes a fixed input size"):
            fixed.fixed(who, native)
    assert InputSize.parse(64).fixed("x") == 64  # the feature cache's key as before
    assert InputSize.parse("48x64").fixed("x") == (48, 64)
    assert InputSize.parse(None).fixed("x") is None
    with pytest.raises(ValueError, match=r"\(N or 'HxW'\)$"):
        InputSize.parse(None).fixed("tcgat", native=False)
    assert InputSize.parse(None).resolve((37, 53)) == (37, 53)
    assert InputSize.parse("256") is InputSize.parse("256")  # parsed once


def test_backend_configs_refuse_a_size_they_cannot_take_by_name():
    from topocli.backends import create_backend
    from topocli.core.errors import BackendError

    for name, who, value in (
        ("grnn", "a graph localizer", "long:640"),
        ("mlf", "mlf", "long:320"),
        ("tcgat", "tcgat", None),
    ):
        with pytest.raises(BackendError, match=f"image_size: {who} takes a fixed input size"):
            create_backend(name, params={name: {"image_size": value}})
    b = create_backend("transfer", params={"transfer": {"image_size": "long:64"}})
    images = [np.zeros((30, 40, 3), np.uint8), np.zeros((64, 64, 3), np.uint8)]
    from topocli.methods.place_classifier import resize_images

    out = resize_images(images, InputSize.parse(b.config.image_size))
    # 30 × 40 at long:64: × 1.6 to 48 × 64, rounded to multiples of 32: 64 × 64
    assert [im.shape[:2] for im in out] == [(64, 64), (64, 64)]
    assert out[1] is images[1]  # already that size: as it is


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
    from topocli.methods.retrieval import NetVLADConfig, NetVLADDescriptor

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


# -- the extractor's batching and threads ---------------------------------------------------
def _png_files(tmp_path, n, hw=(32, 32), seed=0):
    from topocli.core.images import write_rgb

    rng = np.random.default_rng(seed)
    imgs = rng.integers(0, 256, (n, *hw, 3), np.uint8)
    paths = []
    for k, im in enumerate(imgs):
        paths.append(tmp_path / f"{k}.png")
        write_rgb(paths[-1], im)
    return paths, imgs


@pytest.mark.parametrize(("omp", "pipelines"), [("1", 1), ("2", 2), ("3", 1), ("4", 1)])
def test_two_pipelines_run_only_on_a_budget_of_two_threads(monkeypatch, lite0, omp, pipelines):
    from topocli.features.extract import FeatureExtractor, FeatureSpec

    monkeypatch.setenv("OMP_NUM_THREADS", omp)
    before = torch.get_num_threads()
    try:
        ex = FeatureExtractor(FeatureSpec(layers=("block4",)), backbone=lite0)
        assert ex.pipelines == pipelines
        assert torch.get_num_threads() == int(omp)  # the budget, set on construction
    finally:
        torch.set_num_threads(before)


def test_batches_run_in_order_on_one_thread_each_and_threads_come_back(monkeypatch, lite0):
    from topocli.features.extract import FeatureExtractor, FeatureSpec

    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    before = torch.get_num_threads()
    try:
        ex = FeatureExtractor(FeatureSpec(layers=("block4",)), backbone=lite0)
        seen = []

        def work(s):
            seen.append(torch.get_num_threads())
            return np.full(1, s)

        out = list(ex.map_batches([0, 3, 6, 9, 12], work))
        assert [s for s, _ in out] == [0, 3, 6, 9, 12]
        assert [int(v[0]) for _, v in out] == [0, 3, 6, 9, 12]
        assert seen and set(seen) == {1}  # two pipelines of one thread on a budget of two
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("omp", ["1", "2"])
def test_extraction_is_the_same_on_one_pipeline_or_two(monkeypatch, tmp_path, lite0, omp):
    from topocli.features.extract import FeatureExtractor, FeatureSpec

    paths, imgs = _png_files(tmp_path, 7)
    monkeypatch.setenv("OMP_NUM_THREADS", omp)
    before = torch.get_num_threads()
    try:
        ex = FeatureExtractor(FeatureSpec(layers=("block4",)), batch_size=3, backbone=lite0)
        sizes = []
        got = ex.extract(paths, on_batch=sizes.append, dtype="float16")
        assert sizes == [3, 3, 1]
        assert got.dtype == np.float16 and got.shape == (7, 40 * 4 * 4)
        for k in range(7):
            one = ex.forward(imgs[k : k + 1])[0]
            assert np.allclose(got[k], one, rtol=2e-3, atol=2e-3), k
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("n", [1, 2, 5, 6, 7])
@pytest.mark.parametrize("prefetch", [0, 1, 2, 5])
def test_decoding_ahead_yields_every_batch_once_in_order(tmp_path, lite0, n, prefetch):
    from topocli.features.extract import FeatureExtractor, FeatureSpec

    paths, imgs = _png_files(tmp_path, n, hw=(8, 8), seed=n)
    ex = FeatureExtractor(FeatureSpec(layers=("block4",)), batch_size=2, backbone=lite0)
    got = list(ex.batches(paths, prefetch=prefetch))
    assert [s for s, _ in got] == list(range(0, n, 2))
    for s, batch in got:
        assert len(batch) == min(2, n - s)
        for k, im in enumerate(batch):
            assert np.array_equal(im, imgs[s + k])


def test_resizing_goes_to_height_by_width_with_area_interpolation(lite0):
    from topocli.features.extract import FeatureExtractor, FeatureSpec

    img = np.random.default_rng(3).integers(0, 256, (40, 60, 3), np.uint8)
    ex = FeatureExtractor(FeatureSpec(layers=("block4",), image_size=(20, 24)), backbone=lite0)
    assert np.array_equal(ex.resize(img), cv2.resize(img, (24, 20), interpolation=cv2.INTER_AREA))
    same = img[:20, :24]
    assert ex.resize(same) is same  # already the input size: not resampled
    square = FeatureExtractor(FeatureSpec(layers=("block4",), image_size=16), backbone=lite0)
    assert square.resize(img).shape == (16, 16, 3)
    free = FeatureExtractor(FeatureSpec(layers=("block4",)), backbone=lite0)
    assert free.resize(img) is img


def test_feature_specs_read_sizes_from_json_and_name_their_stages(lite0):
    from topocli.features.extract import FeatureExtractor, FeatureSpec

    assert FeatureSpec(image_size=[12, 20]).image_size == (12, 20)
    assert FeatureSpec(image_size=[12, 20]).input_hw == (12, 20)
    assert FeatureSpec(image_size=9).input_hw == (9, 9)
    assert FeatureSpec().input_hw is None
    assert FeatureSpec().as_dict() == {
        "backbone": "efficientnet-lite0",
        "weights": None,
        "layers": ("mlf",),
        "pool": 4,
        "image_size": None,
    }
    mlf = FeatureExtractor(FeatureSpec(), backbone=lite0)
    last = FeatureExtractor(FeatureSpec(layers=("last",)), backbone=lite0)
    maps = FeatureExtractor(FeatureSpec(layers=("block2", "block4")), backbone=lite0)
    assert mlf.stages == lite0.block_stages() and len(mlf.stages) == 17
    assert last.stages == ["block15"]
    assert maps.stages == ["block2", "block4"]
    x = np.zeros((1, 32, 32, 3), np.uint8)
    assert last.forward(x).shape == (1, 320 * 16)
    assert maps.forward(x).shape == (1, 24 * 8 * 8 + 40 * 4 * 4)  # raw maps, flattened
    assert maps.stage_shapes((32, 64)) == {"block2": (24, 8, 16), "block4": (40, 4, 8)}
    assert mlf.weights_id == lite0.weights_id != "random"
    pooled2 = FeatureExtractor(FeatureSpec(layers=("last",), pool=2), backbone=lite0)
    assert pooled2.forward(x).shape == (1, 320 * 4)


def test_a_frame_from_a_dataset_file_reads_the_cache_and_any_other_is_computed(
    tiny_dataset, tmp_path
):
    """``for_frame`` with a path inside a dataset goes through that dataset's cache (float16,
    a shard written); a frame without a path, or with one outside every dataset, is computed
    live in float32 and leaves no cache."""
    import shutil

    from topocli.core.images import read_dataset_rgb
    from topocli.features.extract import FeatureSpec
    from topocli.features.provider import FeatureProvider, dataset_root_of

    img = next((tiny_dataset / "envs").rglob("*.png"))
    assert dataset_root_of(img.resolve().parent) == tiny_dataset.resolve()
    outside = tmp_path / "loose" / "frame.png"
    outside.parent.mkdir()
    shutil.copy(img, outside)
    assert dataset_root_of(outside.parent) is None
    rgb = read_dataset_rgb(img)
    p = FeatureProvider(FeatureSpec(layers=("block4",), image_size=32))
    live = p.extractor.forward(p.extractor.resize(rgb)[None])
    assert np.array_equal(p.for_frame(rgb, None), live)
    assert np.array_equal(p.for_frame(rgb, outside), live)
    assert not (tiny_dataset / ".topocli-cache").exists()
    cached = p.for_frame(rgb, img)
    assert cached.shape == live.shape and not np.array_equal(cached, live)
    assert np.array_equal(cached, live.astype(np.float16).astype(np.float32))
    (cache,) = p._caches.values()
    assert cache.computed == 1 and cache.root == tiny_dataset.resolve()
    uncached = FeatureProvider(FeatureSpec(layers=("block4",), image_size=32), use_cache=False)
    assert np.array_equal(uncached.for_frame(rgb, img), live)
    assert np.array_equal(uncached.for_paths([img]), live) and not uncached._caches


def test_a_stage_map_that_was_not_warmed_asks_the_provider_with_its_path(tiny_dataset, monkeypatch):
    from topocli.data.native import load_dataset
    from topocli.methods.retrieval import NetVLADConfig, NetVLADDescriptor

    seq = load_dataset(tiny_dataset).sequences(["test"])[0]
    d = NetVLADDescriptor(NetVLADConfig(train=False, image_size=64, clusters=8))
    d.use_images_of(seq.records[0].rgb)
    frame = next(iter(seq.frames()))
    calls = []
    monkeypatch.setattr(
        d.provider, "for_frame", lambda rgb, path: calls.append(path) or np.ones((1, 3))
    )
    assert np.array_equal(d.query_map(frame), np.ones((1, 3)))  # no warm-up at all
    assert calls == [frame.path]


def test_a_backbone_without_a_head_says_so():
    from topocli.features.backbones import Backbone

    b = Backbone()
    b.name = "headless"
    with pytest.raises(NotImplementedError, match="^headless has no classification head$"):
        b.classify(torch.zeros(1))
    with pytest.raises(NotImplementedError):
        b.block_stages()


def test_the_scene_graph_histogram_defaults_to_the_189_brs_codes():
    from topocli.features.scene_graph import SceneGraph, histogram

    g = SceneGraph(
        category=np.array([0, 4, 4]),
        range_bin=np.array([2, 0, 0]),
        bearing=np.array([1, 7, 7]),
        area=np.array([5, 50, 60]),
        edges=np.array([[0, 1]]),
    )
    h = histogram(g)
    assert h.shape == (189,) and h.sum() == 3
    assert (
        h[0 * 27 + 2 * 9 + 1] == 1 and h[4 * 27 + 0 * 9 + 7] == 2
    )  # category × 27 + range × 9 + bearing
    s = histogram(g, "s")
    assert s.tolist() == [1, 0, 0, 0, 2, 0, 0]


def test_pca_to_exactly_as_many_dimensions_as_the_features_is_a_rotation():
    x = np.random.default_rng(5).standard_normal((12, 4)).astype(np.float32)
    p = PCAProjection.fit(x, dim=4)
    assert p.components.shape == (4, 4)
    assert np.allclose(p.components @ p.components.T, np.eye(4), atol=1e-5)
    y = p.transform(x)
    assert np.allclose(np.linalg.norm(y, axis=1), np.linalg.norm(x - x.mean(0), axis=1), atol=1e-4)


def test_pca_fits_in_float32_whatever_the_input_dtype():
    """MLF vectors are 242,688 values each: a float64 copy would double the fit's memory."""
    x = np.random.default_rng(6).standard_normal((40, 30)).astype(np.float32)
    a = PCAProjection.fit(x.astype(np.float64), dim=5)
    b = PCAProjection.fit(x, dim=5)
    assert np.array_equal(a.components, b.components) and np.array_equal(a.mean, b.mean)


@pytest.mark.parametrize(
    ("name", "blocks"), [("resnet18", (2, 2, 2, 2)), ("resnet50", (3, 4, 6, 3))]
)
def test_a_resnet_layer_is_the_output_of_its_last_block(name, blocks):
    import warnings

    from topocli.features.backbones import create_backbone

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = create_backbone(name)
    x = model.preprocess(np.random.default_rng(0).integers(0, 256, (1, 40, 40, 3), np.uint8))
    wanted = ["layer1", "layer2", "layer4", "layer3.0"]
    with torch.no_grad():
        got = model.forward_stages(x, wanted)
        ends = model.forward_stages(x, [f"layer{k}.{n - 1}" for k, n in enumerate(blocks, 1)])
        firsts = model.forward_stages(x, [f"layer{k}.0" for k in range(1, 5)])
    assert list(got) == wanted
    for k in (1, 2, 4):
        assert torch.equal(got[f"layer{k}"], ends[f"layer{k}.{blocks[k - 1] - 1}"]), k
        assert not torch.equal(got[f"layer{k}"], firsts[f"layer{k}.0"]), k
    assert "layer4" in model.stage_names and "layer3.0" in model.stage_names


def test_the_scene_graph_topologies_and_their_refusal():
    from topocli.features.scene_graph import SceneGraph, graph_arrays

    g = SceneGraph(
        category=np.array([0, 4]),
        range_bin=np.array([2, 0]),
        bearing=np.array([1, 7]),
        area=np.array([5, 50]),
        edges=np.array([[0, 1]]),
    )
    x, e = graph_arrays(g, "s", "image")
    assert x.tolist() == [[1, 0, 0, 0, 1, 0, 0]] and e.shape == (0, 2) and e.dtype == np.int64
    x, e = graph_arrays(g, "s")
    assert x.shape == (2, 7) and e.tolist() == [[0, 1]]
    with pytest.raises(ValueError, match=r"^unknown topology 'grid' \(known: regions, image\)$"):
        graph_arrays(g, "s", "grid")


def test_a_provider_passes_its_batch_size_and_nothing_gives_an_empty_array():
    from topocli.features.extract import FeatureSpec
    from topocli.features.provider import FeatureProvider

    p = FeatureProvider(FeatureSpec(layers=("block4",)), batch_size=5)
    assert p.extractor.batch_size == 5 and p.use_cache is True
    got = p.for_paths([])
    assert got.shape == (0, 0) and got.dtype == np.float32


def test_stage_maps_carry_backbone_and_weights_and_name_an_unreadable_image(tmp_path):
    import warnings

    from topocli.core.errors import BackendError
    from topocli.features.backbones import create_backbone
    from topocli.features.stage_maps import StageMaps

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        state = create_backbone("resnet18").state_dict()
    weights = tmp_path / "r18.pth"
    torch.save(state, weights)
    m = StageMaps()
    m.setup_stage_maps("resnet18", str(weights), "layer3", 64)
    spec = m.provider.extractor.spec
    assert (spec.backbone, spec.weights, spec.layers) == ("resnet18", str(weights), ("layer3",))
    assert m.map_shape == (256, 4, 4) and m.input_hw == (64, 64) and m.cell_px == 16.0
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not an image")
    with pytest.raises(BackendError, match=r"broken\.png: cannot read the image size \("):
        m.use_images_of(bad)


@pytest.mark.parametrize("name", ["efficientnet-lite0", "resnet18", "vgg16"])
def test_stage_channels_say_what_each_stage_returns(name):
    import warnings

    from topocli.features.backbones import create_backbone

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = create_backbone(name)
    stages = [s for s in model.stage_names if s in model.stage_channels]
    assert set(model.stage_channels) == set(model.stage_names)
    with torch.no_grad():
        out = model.forward_stages(model.preprocess(np.zeros((1, 32, 32, 3), np.uint8)), stages)
    assert {s: int(v.shape[1]) for s, v in out.items()} == model.stage_channels


def test_mixed_image_sizes_keep_the_asked_dtype_and_name_both_sizes(tmp_path, lite0):
    from topocli.core.errors import DatasetError
    from topocli.features.extract import FeatureExtractor, FeatureSpec

    rng = np.random.default_rng(4)
    imgs = [rng.integers(0, 256, s, np.uint8) for s in [(32, 40, 3), (24, 24, 3), (32, 40, 3)]]
    paths = [tmp_path / f"{k}.png" for k in range(3)]
    mlf = FeatureExtractor(FeatureSpec(layers=("last",)), backbone=lite0)
    assert mlf.forward_images(paths, imgs).dtype == np.float32
    half = mlf.forward_images(paths, imgs, "float16")
    assert half.dtype == np.float16 and half.shape == (3, 320 * 16)
    assert mlf.forward_images(paths[:1], imgs[:1], "float16").dtype == np.float16  # one size
    maps = FeatureExtractor(FeatureSpec(layers=("block2", "block4")), backbone=lite0)
    with pytest.raises(DatasetError) as err:
        maps.forward_images(paths, imgs)
    assert str(err.value) == (
        f"{paths[1]}: image is 24 × 24, 0.png 40 × 32: feature maps of block2, block4 differ in size"
    )
    assert err.value.hint == "give the dataset one image size, or the backend a fixed image_size"


@pytest.mark.parametrize("prefetch", [0, 1, 2, None])
def test_decoding_runs_exactly_prefetch_batches_ahead(tmp_path, lite0, monkeypatch, prefetch):
    """When batch j is handed out, the images of batches up to j + prefetch have been given to
    the decoding threads, no more (memory) and no fewer (the network would wait)."""
    from concurrent.futures import ThreadPoolExecutor

    from topocli.features import extract as extract_mod
    from topocli.features.extract import FeatureExtractor, FeatureSpec

    submitted = []

    class Counting(ThreadPoolExecutor):
        def submit(self, fn, *args, **kwargs):
            submitted.append(args[0])
            return super().submit(fn, *args, **kwargs)

    monkeypatch.setattr(extract_mod, "ThreadPoolExecutor", Counting)
    paths, _ = _png_files(tmp_path, 9, hw=(8, 8))
    ex = FeatureExtractor(FeatureSpec(layers=("block4",)), batch_size=2, backbone=lite0)
    if prefetch is None:  # the default: two batches ahead
        seen, prefetch = [len(submitted) for _ in ex.batches(paths)], 2
    else:
        seen = [len(submitted) for _ in ex.batches(paths, prefetch=prefetch)]
    assert seen == [min(2 * (prefetch + 1 + j), 9) for j in range(5)]


def test_extracting_nothing_gives_an_empty_float32_array(lite0):
    from topocli.features.extract import FeatureExtractor, FeatureSpec

    got = FeatureExtractor(FeatureSpec(layers=("block4",)), backbone=lite0).extract([])
    assert got.shape == (0, 0) and got.dtype == np.float32


def test_scene_graph_settings_at_their_limits():
    from topocli.features.scene_graph import SceneGraphConfig, category_lookup

    SceneGraphConfig(min_area=0.0, merge_area=0.0)  # nothing dropped: allowed
    SceneGraphConfig(medium_area=0.5, short_area=1.0)
    areas = "^min_area and merge_area are fractions of the image in \\[0, 1\\)$"
    ranges = "^range thresholds need 0 < medium_area < short_area <= 1$"
    for bad, msg in [
        (dict(min_area=1.0), areas), (dict(min_area=-0.1), areas), (dict(merge_area=1.0), areas),
        (dict(merge_area=-0.1), areas), (dict(min_area=1.5), areas),
        (dict(medium_area=0.0), ranges), (dict(medium_area=0.2, short_area=0.2), ranges),
        (dict(short_area=1.01), ranges),
    ]:  # fmt: skip
        with pytest.raises(ValueError, match=msg):
            SceneGraphConfig(**bad)
    with pytest.raises(
        ValueError, match=r"^unknown category table 'ade' \(known: indoor, cityscapes\)$"
    ):
        category_lookup("ade")


def test_scene_graph_storage_and_node_features_by_hand():
    from topocli.features.scene_graph import SceneGraph, node_features

    g = SceneGraph(
        category=np.array([6, 0, 2, 2, 5]),
        range_bin=np.array([0, 1, 2, 2, 0]),
        bearing=np.array([8, 0, 4, 3, 1]),
        area=np.ones(5, int),
        edges=np.zeros((0, 2), int),
    )
    bits = g.bits()
    assert bits == (40, 10) and all(type(b) is int for b in bits)
    brs = node_features(g)
    assert brs.shape == (5, 189) and brs.dtype == np.float32
    assert np.flatnonzero(brs[0]).tolist() == [6 * 27 + 0 * 9 + 8]
    s = node_features(g, "s")
    assert s[2].tolist() == [0, 0, 1, 0, 0, 0, 0] and s.sum() == 5
    brs3 = node_features(g, "b-r-s")
    assert np.flatnonzero(brs3[3]).tolist() == [3, 9 + 2, 12 + 2] and brs3.max() == 1
    with pytest.raises(ValueError, match=r"^unknown descriptor 'BRS' \(known: brs, s, b-r-s\)$"):
        node_features(g, "BRS")


# -- building a scene graph, by hand -------------------------------------------------------
IDENTITY = np.arange(7)  # class id k is category k


def _sg(img, lookup=IDENTITY, **cfg):
    from topocli.features.scene_graph import SceneGraphConfig, build_scene_graph

    cfg = {"min_area": 0.0, "merge": False, **cfg}
    return build_scene_graph(np.array(img), lookup, SceneGraphConfig(**cfg))


def test_regions_are_4_connected_and_edges_join_4_neighbours():
    """[[1, 0], [0, 1]]: the two 1s (and the two 0s) touch only diagonally, so four regions,
    numbered in reading order, each touching the two of the other class: edges (0, 1), (0, 2),
    (1, 3), (2, 3). Centroids on the 3 × 3 bearing grid of a 2 × 2 image: row/column 0 → cell 0,
    1 → ⌊1 · 3 / 2⌋ = 1."""
    g = _sg([[1, 0], [0, 1]])
    assert g.category.tolist() == [1, 0, 0, 1]
    assert g.area.tolist() == [1, 1, 1, 1]
    assert g.edges.tolist() == [[0, 1], [0, 2], [1, 3], [2, 3]]
    assert g.bearing.tolist() == [0, 1, 3, 4]
    for a in (g.category, g.range_bin, g.bearing, g.area, g.edges):
        assert a.dtype == np.int64


def test_bearing_cells_reach_the_last_third_of_the_image():
    g = _sg([[0, 1, 2], [3, 4, 5], [6, 6, 6]])
    assert g.bearing.tolist() == [0, 1, 2, 3, 4, 5, 7]  # the bottom row's centroid is column 1


def test_range_bins_at_their_thresholds_are_the_farther_bin():
    """Areas 4, 2 and 2 of an 8-pixel image: shares 0.5, 0.25, 0.25. A share equal to
    short_area is "medium", equal to medium_area "long"; above them "short" and "medium"."""
    img = [[0, 0, 1, 1], [0, 0, 2, 2]]
    assert _sg(img, short_area=0.5, medium_area=0.25).range_bin.tolist() == [1, 2, 2]
    assert _sg(img, short_area=0.49, medium_area=0.24).range_bin.tolist() == [0, 1, 1]


def test_a_region_exactly_at_the_minimum_area_is_kept_and_dropped_ones_leave_no_edges():
    """2 × 4, regions of 4, 2, 1 and 1 pixels; min_area 0.25 keeps the 2-pixel region (2 =
    0.25 · 8) and drops the 1-pixel ones, whose pixels belong to no node: the 4-pixel region's
    edge to the dropped pixel is gone, its edge to the kept 2-pixel region stays."""
    img = [[0, 0, 1, 1], [0, 0, 2, 3]]
    g = _sg(img, min_area=0.25)
    assert g.category.tolist() == [0, 1] and g.area.tolist() == [4, 2]
    assert g.edges.tolist() == [[0, 1]]
    merged = _sg(img, min_area=0.0, merge=True, merge_area=0.25)
    assert merged.category.tolist() == [0, 1]  # with RM the merge area decides


def test_class_ids_beyond_the_table_are_its_last_entry_and_negative_ones_its_first():
    g = _sg([[99, -3]], lookup=np.array([5, 1, 2, 3]))
    assert g.category.tolist() == [3, 5]


def test_one_region_is_a_graph_of_one_node_and_none_an_empty_one():
    one = _sg([[4]])
    assert one.n_nodes == 1 and one.category.tolist() == [4]
    assert one.edges.shape == (0, 2) and one.edges.dtype == np.int64
    none = _sg([[0, 1], [2, 3]], min_area=0.5)
    assert none.n_nodes == 0
    for a in (none.category, none.range_bin, none.bearing, none.area):
        assert a.shape == (0,) and a.dtype == np.int64
    assert none.edges.shape == (0, 2) and none.edges.dtype == np.int64


@pytest.mark.parametrize("bad", [np.zeros(4, int), np.zeros((0, 3), int), np.zeros((2, 2, 1), int)])
def test_a_class_image_must_be_a_non_empty_matrix(bad):
    from topocli.features.scene_graph import build_scene_graph

    with pytest.raises(ValueError, match="^a class image is a non-empty H × W array$"):
        build_scene_graph(bad, IDENTITY)


# -- weights files ---------------------------------------------------------------------------
def test_weights_load_from_safetensors_or_torch_files_nested_or_from_data_parallel(tmp_path):
    from safetensors.torch import save_file

    from topocli.features.backbones import load_state_file

    state = {"conv.weight": torch.arange(6.0).reshape(2, 3), "fc.bias": torch.ones(2)}
    save_file(state, str(tmp_path / "w.safetensors"))
    torch.save({"state_dict": {f"module.{k}": v for k, v in state.items()}, "epoch": 3},
               tmp_path / "nested.pth")  # fmt: skip
    torch.save({"module.conv.weight": state["conv.weight"], "head.module.x": torch.zeros(1)},
               tmp_path / "dp.pt")  # fmt: skip
    for name in ("w.safetensors", "nested.pth"):
        got = load_state_file(tmp_path / name)
        assert sorted(got) == ["conv.weight", "fc.bias"], name
        assert torch.equal(got["conv.weight"], state["conv.weight"]), name
    assert sorted(load_state_file(tmp_path / "dp.pt")) == ["conv.weight", "head.module.x"]


def test_weights_files_that_are_not_state_dicts_are_refused_without_running_their_code(tmp_path):
    import pickle

    from topocli.features.backbones import load_state_file

    with pytest.raises(InputError, match=r"missing\.pth: weights file not found$"):
        load_state_file(tmp_path / "missing.pth")
    torch.save([torch.zeros(1)], tmp_path / "list.pth")
    with pytest.raises(InputError, match=r"list\.pth: not a state dict$"):
        load_state_file(tmp_path / "list.pth")
    (tmp_path / "evil.pth").write_bytes(pickle.dumps(Exception("runs on load"), protocol=2))
    with pytest.raises(InputError, match=r"evil\.pth: cannot read weights \(UnpicklingError: "):
        load_state_file(tmp_path / "evil.pth")
    (tmp_path / "bad.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{}")
    with pytest.raises(InputError, match=r"bad\.safetensors: cannot read weights \("):
        load_state_file(tmp_path / "bad.safetensors")


def test_a_weights_file_is_named_by_a_12_digit_fingerprint_of_its_path_size_and_time(tmp_path):
    import warnings

    from topocli.features.backbones import create_backbone

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.save(create_backbone("resnet18").state_dict(), tmp_path / "r18.pth")
    a = create_backbone("resnet18", tmp_path / "r18.pth").weights_id
    assert len(a) == 12 and int(a, 16) >= 0
    st = (tmp_path / "r18.pth").stat()
    os.utime(tmp_path / "r18.pth", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    b = create_backbone("resnet18", tmp_path / "r18.pth").weights_id
    assert len(b) == 12 and b != a


def test_enabling_determinism_switches_torch_to_deterministic_kernels_that_warn():
    from topocli.features.runtime import enable_determinism

    before = (torch.are_deterministic_algorithms_enabled(),
              torch.is_deterministic_algorithms_warn_only_enabled())  # fmt: skip
    try:
        torch.use_deterministic_algorithms(False)
        enable_determinism()
        assert torch.are_deterministic_algorithms_enabled()
        assert torch.is_deterministic_algorithms_warn_only_enabled()
        enable_determinism()  # again: unchanged
        assert torch.is_deterministic_algorithms_warn_only_enabled()
    finally:
        torch.use_deterministic_algorithms(before[0], warn_only=before[1])


def test_an_extractor_folds_a_copy_and_leaves_the_given_backbone_alone(lite0):
    from topocli.features.extract import FeatureExtractor, FeatureSpec

    x = lite0.preprocess(np.random.default_rng(2).integers(0, 256, (1, 32, 32, 3), np.uint8))
    with torch.no_grad():
        want = lite0.forward_stages(x, ["block4"])["block4"]
    ex = FeatureExtractor(FeatureSpec(layers=("block4",)), backbone=lite0)
    assert ex.model is not lite0
    assert not any(getattr(m, "folded", False) for m in lite0.modules())
    with torch.no_grad():
        assert torch.equal(lite0.forward_stages(x, ["block4"])["block4"], want)
    assert lite0.name == "efficientnet-lite0"


def test_resnets_are_named_by_depth():
    import warnings

    from topocli.features.backbones import ResNet

    with warnings.catch_warnings(), torch.device("meta"):
        warnings.simplefilter("ignore")
        assert (ResNet(18).name, ResNet(50).name) == ("resnet18", "resnet50")


@pytest.mark.parametrize("omp", ["1", "2"])
def test_stage_maps_of_two_sizes_name_the_odd_file_on_either_pipeline(
    monkeypatch, tmp_path, lite0, omp
):
    from topocli.core.errors import DatasetError
    from topocli.core.images import write_rgb
    from topocli.features.extract import FeatureExtractor, FeatureSpec

    rng = np.random.default_rng(8)
    paths = []
    for k, hw in enumerate([(16, 16), (16, 16), (24, 16)]):
        paths.append(tmp_path / f"{k}.png")
        write_rgb(paths[-1], rng.integers(0, 256, (*hw, 3), np.uint8))
    monkeypatch.setenv("OMP_NUM_THREADS", omp)
    before = torch.get_num_threads()
    try:
        ex = FeatureExtractor(FeatureSpec(layers=("block4",)), batch_size=8, backbone=lite0)
        with pytest.raises(DatasetError, match=r"2\.png: image is 16 × 24, 0\.png 16 × 16: "):
            ex.extract(paths)
    finally:
        torch.set_num_threads(before)


def test_random_backbones_are_seed_0_networks_and_say_so_from_the_callers_line():
    import warnings

    from topocli.features.backbones import ResNet, create_backbone

    rng_before = torch.random.get_rng_state()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        a = create_backbone("resnet18")
        b = create_backbone("resnet18")
    assert torch.equal(torch.random.get_rng_state(), rng_before)  # the caller's RNG untouched
    (w, _) = caught
    assert str(w.message) == (
        "backbone resnet18: no weights given, using RANDOM initialisation; results will not be "
        "comparable to the papers (pass --weights FILE with a torchvision checkpoint)"
    )
    # attributed to the caller, not to topocli (where mutmut mutated create_backbone, its
    # trampoline is the caller)
    tool = sys.modules.get("mutmut.mutation.trampoline")
    module = sys.modules[create_backbone.__module__]
    mutated = tool is not None and any("create_backbone__mutmut" in k for k in vars(module))
    assert w.filename == (tool.__file__ if mutated else __file__)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        want = ResNet(18).state_dict()
    for k, v in a.state_dict().items():
        assert torch.equal(v, want[k]) and torch.equal(v, b.state_dict()[k]), k
    assert a.weights_id == "random-seed0" and not a.training


def test_backbone_and_stage_errors_list_what_exists(tmp_path, lite0):
    from topocli.features.backbones import create_backbone

    with pytest.raises(InputError) as err:
        create_backbone("resnet34")
    assert err.value.message == (
        "unknown backbone 'resnet34' (one of efficientnet-lite0, resnet18, resnet50, vgg16)"
    )
    with pytest.raises(InputError) as err:
        lite0.forward_stages(torch.zeros(1, 3, 8, 8), ["block2", "block99"])
    names = ", ".join(lite0.stage_names)
    assert (
        err.value.message
        == f"backbone efficientnet-lite0: unknown stage(s) ['block99'] (has: {names})"
    )
    torch.save({"nope.weight": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(InputError) as err:
        create_backbone("resnet18", tmp_path / "bad.pth")
    assert err.value.message.startswith(
        f"{tmp_path / 'bad.pth'}: does not match resnet18 (Error(s) in loading state_dict for ResNet:"
    )
    assert "\n" not in err.value.message


def test_an_extractor_loads_the_weights_its_spec_names(tmp_path):
    import warnings

    from topocli.features.backbones import create_backbone
    from topocli.features.extract import FeatureExtractor, FeatureSpec

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        state = create_backbone("resnet18").state_dict()
    state = {k: v + 0.5 if v.is_floating_point() else v for k, v in state.items()}
    torch.save(state, tmp_path / "r18.pth")
    ex = FeatureExtractor(FeatureSpec(backbone="resnet18", weights=str(tmp_path / "r18.pth"),
                                      layers=("layer1",)))  # fmt: skip
    loaded = create_backbone("resnet18", tmp_path / "r18.pth")
    assert ex.weights_id == loaded.weights_id != "random-seed0"
    x = np.random.default_rng(1).integers(0, 256, (1, 32, 32, 3), np.uint8)
    with torch.no_grad():
        want = loaded.forward_stages(loaded.preprocess(x), ["layer1"])["layer1"].flatten(1)
    assert np.allclose(ex.forward(x), want.numpy(), rtol=1e-4, atol=1e-4)
