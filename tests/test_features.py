"""Backbones, multi-level features, PCA, the feature cache and the diagnostics."""

import os

import numpy as np
import pytest
import torch

from topocli.core.errors import InputError
from topocli.features.backbones import create_backbone, fold_batchnorm
from topocli.features.cache import FeatureCache
from topocli.features.diagnostics import flip_difference, imagenet_top5
from topocli.features.extract import FeatureExtractor, FeatureSpec
from topocli.features.pca import PCAProjection


def test_pretrained_efficientnet_lite0_recognises_sample_photos(lite0):
    import skimage.data

    cat = imagenet_top5(lite0, skimage.data.chelsea())
    assert cat[0][0] in range(281, 286), cat  # tabby / tiger / Persian / Siamese / Egyptian cat
    coffee = imagenet_top5(lite0, skimage.data.coffee())
    assert coffee[0][0] in (967, 968, 504), coffee  # espresso, cup, coffee mug
    assert coffee[0][2] > 0.5
    assert sum(p.numel() for p in lite0.parameters()) == 4_652_008


@pytest.mark.parametrize(
    "name, n_params, keys",
    [
        (
            "resnet18",
            11_689_512,
            [
                "conv1.weight",
                "layer1.0.conv2.weight",
                "layer2.0.downsample.1.running_var",
                "fc.bias",
            ],
        ),
        (
            "resnet50",
            25_557_032,
            ["layer1.0.conv3.weight", "layer4.2.bn3.weight", "layer1.0.downsample.0.weight"],
        ),
        ("vgg16", 138_357_544, ["features.0.weight", "features.28.bias", "classifier.6.weight"]),
    ],
)
def test_torchvision_key_names_round_trip(tmp_path, name, n_params, keys):
    with pytest.warns(UserWarning, match="RANDOM initialisation"):
        model = create_backbone(name)
    state = model.state_dict()
    assert all(k in state for k in keys)
    assert sum(p.numel() for p in model.parameters()) == n_params  # torchvision's published counts
    torch.save(state, tmp_path / "w.pth")
    again = create_backbone(name, tmp_path / "w.pth")
    assert all(torch.equal(again.state_dict()[k], v) for k, v in state.items())
    assert again.weights_id != "random-seed0"


def test_wrong_checkpoint_is_a_clear_error(tmp_path):
    torch.save({"nope.weight": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(InputError, match="does not match resnet18"):
        create_backbone("resnet18", tmp_path / "bad.pth")
    with pytest.raises(InputError, match="weights file not found"):
        create_backbone("vgg16", tmp_path / "missing.pth")


def test_stage_shapes_and_mlf_dimensions(lite0):
    ex = FeatureExtractor(FeatureSpec(), backbone=lite0)
    shapes = ex.stage_shapes(224)
    assert shapes["block2"] == (24, 56, 56) and shapes["block4"] == (40, 28, 28)
    assert shapes["block10"] == (112, 14, 14) and shapes["block15"] == (320, 7, 7)
    feats = ex.forward(np.zeros((2, 128, 128, 3), np.uint8))
    assert feats.shape == (
        2,
        16 * sum(c for c, _, _ in shapes.values()),
    )  # stem + 16 blocks at 4 x 4
    with pytest.warns(UserWarning):
        r50 = create_backbone("resnet50")
    assert len(r50.block_stages()) == 17  # the 17 blocks of §III-B1
    mlf = FeatureExtractor(FeatureSpec(backbone="resnet50"), backbone=r50).forward(
        np.zeros((1, 64, 64, 3), np.uint8)
    )
    assert mlf.shape == (1, 242_688)  # the paper's vector length


@pytest.mark.parametrize("name", ["efficientnet-lite0", "resnet18", "resnet50", "vgg16"])
def test_folding_batchnorm_into_convolutions_keeps_every_stage_output(name):
    import copy
    import warnings

    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = create_backbone(name).eval()
    n_bn = 0
    for m in model.modules():  # non-trivial statistics, so a wrong fold cannot pass
        if isinstance(m, torch.nn.BatchNorm2d):
            n_bn += 1
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.5, 2)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.5, 0.5)
    x = model.preprocess(np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3), np.uint8))
    stages = model.block_stages()
    folded = fold_batchnorm(copy.deepcopy(model))
    assert sum(getattr(m, "folded", False) for m in folded.modules()) == n_bn
    with torch.no_grad():
        a, b = model.forward_stages(x, stages), folded.forward_stages(x, stages)
    for s in stages:
        assert torch.allclose(a[s], b[s], rtol=1e-4, atol=1e-4 * float(a[s].abs().max())), s
    assert set(model.state_dict()) <= set(folded.state_dict())  # folding adds conv biases


def test_extractor_runs_batches_in_order_and_restores_threads(tmp_path, lite0):
    from topocli.core.images import write_rgb

    rng = np.random.default_rng(1)
    imgs = rng.integers(0, 256, (70, 32, 32, 3), np.uint8)
    paths = []
    for k, im in enumerate(imgs):
        paths.append(tmp_path / f"{k}.png")
        write_rgb(paths[-1], im)
    ex = FeatureExtractor(FeatureSpec(layers=("block4",)), batch_size=16, backbone=lite0)
    threads = torch.get_num_threads()
    feats = ex.extract(paths)
    assert torch.get_num_threads() == threads
    assert feats.shape[0] == 70
    for k in (0, 17, 69):  # each row is its own image, whatever batch and thread ran it
        assert np.allclose(feats[k], ex.forward(imgs[k : k + 1])[0], rtol=1e-4, atol=1e-4)


def test_images_of_several_sizes_pool_alike_and_stage_maps_refuse(tmp_path, lite0):
    """MLF vectors of a batch mixing sizes equal each image's own; stage maps of two sizes are
    a clear error naming the odd image (it was an internal error)."""
    from topocli.core.errors import DatasetError
    from topocli.core.images import write_rgb

    rng = np.random.default_rng(2)
    shapes = [(32, 32), (48, 64), (32, 32), (40, 40), (48, 64)]
    imgs = [rng.integers(0, 256, (h, w, 3), np.uint8) for h, w in shapes]
    paths = []
    for k, im in enumerate(imgs):
        paths.append(tmp_path / f"{k}.png")
        write_rgb(paths[-1], im)
    ex = FeatureExtractor(FeatureSpec(layers=("mlf",)), batch_size=8, backbone=lite0)
    feats = ex.extract(paths)
    for k, im in enumerate(imgs):
        assert np.allclose(feats[k], ex.forward(im[None])[0], rtol=1e-4, atol=1e-4), k
    maps = FeatureExtractor(FeatureSpec(layers=("block4",)), batch_size=8, backbone=lite0)
    with pytest.raises(DatasetError, match=r"1\.png: image is 64 × 48, 0\.png 32 × 32"):
        maps.extract(paths)


def test_pca_projection_round_trip():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(600, 20)) @ rng.normal(size=(20, 700))  # rank 20
    pca = PCAProjection.fit(x, dim=32)
    y = pca.transform(x)
    assert y.shape == (600, 32)
    assert np.allclose(pca.components @ pca.components.T, np.eye(32), atol=1e-4)
    assert pca.explained_variance_ratio.sum() > 0.999  # 32 components hold all of a rank-20 set
    back = PCAProjection.from_state_dict(pca.state_dict())
    assert np.allclose(back.transform(x[:5]), y[:5], atol=1e-4)
    with pytest.raises(InputError, match="needs at least 512 training samples"):
        PCAProjection.fit(x[:100], dim=512)


def test_feature_cache_reuses_resumes_and_recomputes_changed_images(tiny_dataset, lite0):
    from topocli.data.native import load_dataset

    ds = load_dataset(tiny_dataset)
    g = ds.environments["test-000"].graph
    paths = [g.view_path(i) for i in range(g.n_micro)]
    ex = FeatureExtractor(FeatureSpec(layers=("block15",)), backbone=lite0)
    cache = FeatureCache(ds.root, ex)
    first = cache.get(paths)
    assert cache.computed == len(paths) and cache.reused == 0
    exact = ex.extract(paths)
    assert np.array_equal(first, exact.astype(np.float16).astype(np.float32))
    again = FeatureCache(ds.root, ex)
    assert (
        np.array_equal(again.get(paths), first)
        and again.computed == 0
        and again.reused == len(paths)
    )
    # A changed image is recomputed, nothing else.
    st = paths[3].stat()
    os.utime(paths[3], ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    third = FeatureCache(ds.root, ex)
    third.get(paths)
    assert third.computed == 1
    # A damaged shard (interrupted copy, disk error) is never trusted: its entries are recomputed.
    shard = next(cache.dir.glob("part-00000.safetensors"))
    shard.write_bytes(shard.read_bytes()[:100])
    fourth = FeatureCache(ds.root, ex)
    # Recomputed in a batch of another size: equal up to float16 rounding.
    assert np.allclose(fourth.get(paths), first, rtol=2e-3, atol=2e-3)
    assert fourth.computed == len(paths) - 1  # the changed image lives in the newer, intact shard


def test_two_caches_of_one_dataset_never_overwrite_each_others_shards(tiny_dataset, lite0):
    """Two writers (two backends sharing a feature spec in one run, or two processes) used to
    number shards from their own first look at the directory: the second overwrote the first's
    newer shard, and a fresh reader then got another image's features."""
    from topocli.data.native import load_dataset

    ds = load_dataset(tiny_dataset)
    g = ds.environments["test-000"].graph
    paths = [g.view_path(i) for i in range(g.n_micro)]
    ex = FeatureExtractor(FeatureSpec(layers=("block15",)), backbone=lite0)
    a, b = FeatureCache(ds.root, ex), FeatureCache(ds.root, ex)
    a.get(paths[:2])  # a: shard 0
    b.get(paths[2:4])  # b: shard 1
    a.get(paths[4:6])  # a again: must not take shard 1
    fresh = FeatureCache(ds.root, ex)
    got = fresh.get(paths[:6])
    assert fresh.computed == 0
    want = ex.extract(paths[:6]).astype(np.float16).astype(np.float32)
    assert np.allclose(got, want, rtol=2e-3, atol=2e-3)
    assert sorted(p.name for p in fresh.dir.glob("part-*.json")) == [
        "part-00000.json",
        "part-00001.json",
        "part-00002.json",
    ]
    assert not list(fresh.dir.glob("*.reserved"))


def test_flip_difference_is_zero_for_a_mirror_symmetric_image(lite0):
    rng = np.random.default_rng(0)
    half = rng.integers(0, 256, (96, 48, 3), dtype=np.uint8)
    sym = np.concatenate([half, half[:, ::-1]], axis=1)
    asym = rng.integers(0, 256, (96, 96, 3), dtype=np.uint8)
    res_sym = flip_difference(lite0, [sym])
    res_asym = flip_difference(lite0, [asym])
    assert res_sym["D_rel_norm"]["mean"] < 1e-3
    assert res_asym["D_rel_norm"]["mean"] > 0.01
    assert res_asym["dims"] == 1280 and res_asym["stage"] == "head"


def test_features_cli(cli, tiny_dataset):
    r = cli("features", "check")
    assert r.code == 0 and "Egyptian cat" in r.out and "espresso" in r.out
    r = cli("features", "extract", tiny_dataset, "--layers", "block15", "--set", "test")
    assert r.code == 0, r
    assert "0 reused" in r.err
    r = cli("features", "extract", tiny_dataset, "--layers", "block15", "--set", "test")
    assert "0 computed" in r.err
    r = cli("features", "flipcheck", "--dataset", tiny_dataset, "--limit", "4")
    assert r.code == 0 and "D_rel_norm" in r.out
    r = cli("features", "extract", tiny_dataset, "--layers", "block99")
    assert r.code == 2 and "unknown stage(s) ['block99']" in r.err


def test_thread_budget_follows_omp_num_threads(monkeypatch):
    from topocli.features.extract import set_threads, thread_budget

    before = torch.get_num_threads()
    try:
        monkeypatch.setenv("OMP_NUM_THREADS", "1")
        assert thread_budget() == 1
        set_threads()
        assert torch.get_num_threads() == 1
        monkeypatch.setenv("OMP_NUM_THREADS", "not-a-number")
        assert thread_budget() == (os.cpu_count() or 1)
        monkeypatch.delenv("OMP_NUM_THREADS")
        assert thread_budget() == (os.cpu_count() or 1)
    finally:
        torch.set_num_threads(before)
