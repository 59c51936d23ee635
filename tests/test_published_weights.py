"""The authors' published NetVLAD / Patch-NetVLAD models, read from their own file layouts
(topocli.features.published), against the authors' code.

The reference (tests/data/published_reference.json, where it came from in its "source") is the
output of the authors' model classes and matchers, run once outside the repository, on crops
of scikit-image's sample pictures and on seeded weights saved in each layout: Patch-NetVLAD's
checkpoint (encoder, NetVLAD, WPCA), pytorch-NetVlad's (no WPCA) and the MATLAB ``net`` struct
hloc reads. The test rebuilds the same three files bit for bit from the seeded generator (the
sha256 of the weights and of the images is checked first), loads each through topocli and
checks the global descriptors, the patch descriptors, the NetVLAD shortlist, both re-rankers'
per-scale scores and the re-ranked orders. A wrong key mapping, a transposed WPCA, the MATLAB
centres' sign, a missing assignment-bias zero, another input normalisation or keypoint grid moves
them far beyond the tolerances, which only absorb float32 summation order."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import seeded_state_dict

from topocli.core.errors import BackendError, InputError
from topocli.features.backbones import create_backbone
from topocli.features.published import read_published_netvlad
from topocli.methods.rerank.scoring import fuse_scales
from topocli.methods.rerank.verifier import GeometricVerifier, RerankConfig
from topocli.methods.retrieval import NetVLADConfig, NetVLADDescriptor

REF = json.loads((Path(__file__).parent / "data" / "published_reference.json").read_text())
H, W = REF["images"]["size"]
K, PCS = REF["clusters"], REF["num_pcs"]
CONVS = (0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28)


def _weights() -> dict[str, np.ndarray]:
    sd = seeded_state_dict({k: tuple(v) for k, v in REF["weights"]["shapes"].items()})
    c = sd["pool.centroids"]  # the v1 assignment 30 c / |c| and a small WPCA bias (see "generator")
    sd["pool.conv.weight"] = (30.0 * c / np.linalg.norm(c, axis=1, keepdims=True))[
        :, :, None, None
    ].astype(np.float32)
    sd["WPCA.0.bias"] = (0.1 * sd["WPCA.0.bias"]).astype(np.float32)
    return sd


def _cell(*items) -> np.ndarray:
    out = np.empty(len(items), dtype=object)
    for i, v in enumerate(items):
        out[i] = v
    return out


def _write_mat(path: Path, sd: dict[str, np.ndarray]) -> None:
    """The MATLAB NetVLAD ``net`` struct hloc reads: VGG16's 29 layers (convolutions S × S × IN ×
    OUT), ``vlad:core`` at 30 (assignment D × K, negated centres D × K), the WPCA at 33
    (1 × 1 × K·D × OUT over the D-major descriptor)."""
    from scipy.io import savemat

    layers = []
    for i in range(34):
        if i in CONVS:
            w = sd[f"encoder.{i}.weight"].transpose(2, 3, 1, 0)
            layers.append({"type": "conv", "weights": _cell(w, sd[f"encoder.{i}.bias"])})
        elif i == 30:
            assign = sd["pool.conv.weight"][:, :, 0, 0].T
            layers.append({"type": "vlad", "weights": _cell(assign, -sd["pool.centroids"].T)})
        elif i == 33:
            wp = sd["WPCA.0.weight"][:, :, 0, 0].reshape(PCS, K, 512).transpose(0, 2, 1)
            w = wp.reshape(PCS, 512 * K).T.reshape(1, 1, 512 * K, PCS)
            layers.append({"type": "conv", "weights": _cell(w, sd["WPCA.0.bias"])})
        else:
            layers.append({"type": "relu", "weights": np.array([], dtype=object)})
    avg = np.tile(np.array([123.68, 116.779, 103.939], np.float32), (2, 2, 1))
    net = {"layers": _cell(*layers), "meta": {"normalization": {"averageImage": avg}}}
    savemat(str(path), {"net": net})


@pytest.fixture(scope="module")
def published(tmp_path_factory) -> dict[str, Path]:
    """The three checkpoint files of the reference, rebuilt in their authors' layouts."""
    sd = _weights()
    digest = hashlib.sha256(b"".join(sd[k].tobytes() for k in sorted(sd))).hexdigest()
    assert digest == REF["weights"]["sha256"], "the seeded weights are not the reference's"
    d = tmp_path_factory.mktemp("published")
    t = {k: torch.from_numpy(v) for k, v in sd.items()}
    extras = {"epoch": 3, "best_score": np.float64(0.5), "recalls": {1: np.float64(0.25)}}
    torch.save({**extras, "state_dict": t}, d / "patchnetvlad.pth.tar")
    no_pca = {k: v for k, v in t.items() if not k.startswith("WPCA")}
    torch.save({**extras, "state_dict": no_pca, "parallel": False}, d / "pytorch-netvlad.pth.tar")
    _write_mat(d / "hloc.mat", sd)
    return {
        "patchnetvlad": d / "patchnetvlad.pth.tar",
        "pytorch-netvlad": d / "pytorch-netvlad.pth.tar",
        "hloc": d / "hloc.mat",
    }


@pytest.fixture(autouse=True)
def _cold_reader():
    """Each test starts with no file held by the reader: one that reads a model directly keeps
    it as the last read, and a later test counting reads would otherwise find it there."""
    import topocli.features.published as pub

    pub.release()
    yield
    pub.release()


@pytest.fixture(scope="module")
def images(tmp_path_factory) -> list[Path]:
    import skimage.data
    from PIL import Image

    def crop(name, r, c):
        return np.ascontiguousarray(getattr(skimage.data, name)()[r : r + H, c : c + W, :3])

    arrays = [crop(*s) for s in REF["images"]["db"]] + [crop(*s) for s in REF["images"]["queries"]]
    digest = hashlib.sha256(b"".join(a.tobytes() for a in arrays)).hexdigest()
    assert digest == REF["images"]["sha256"], "the images are not the reference's"
    d = tmp_path_factory.mktemp("images")
    paths = []
    for i, a in enumerate(arrays):
        Image.fromarray(a).save(d / f"{i}.png")
        paths.append(d / f"{i}.png")
    return paths


def _refusal(path: Path) -> str:
    """The one-line error of reading ``path`` as a published model."""
    with pytest.raises(InputError) as e:
        read_published_netvlad(path)
    return str(e.value)


def _descriptor(path: Path, images: list[Path]) -> tuple[NetVLADDescriptor, np.ndarray]:
    nv = NetVLADDescriptor(NetVLADConfig(weights=str(path), image_size=f"{H}x{W}"))
    nv.use_images_of(images[0])
    return nv, nv.provider.for_paths(images)


def _summary(a: np.ndarray, n: int) -> np.ndarray:
    a = np.asarray(a, np.float64).ravel()
    return a[np.linspace(0, a.size - 1, n).round().astype(int)]


@pytest.mark.parametrize("layout", ["patchnetvlad", "pytorch-netvlad", "hloc"])
def test_each_layout_gives_the_authors_global_descriptors(published, images, layout):
    m = read_published_netvlad(published[layout])
    assert m.layout == layout and m.clusters == K
    assert m.pca_dim == (0 if layout == "pytorch-netvlad" else PCS)
    nv, feats = _descriptor(published[layout], images)
    c = nv.config  # the model's own backbone, cut, clusters and WPCA; nothing left to train
    assert (c.backbone, c.stage, c.clusters, c.pca_dim) == ("vgg16", "conv5_3", K, m.pca_dim)
    assert not nv.needs_training and nv.initialised
    g = nv.describe(feats)
    ref = REF[layout]
    if layout == "pytorch-netvlad":  # K·D = 8,192 dimensions: samples and the Gram matrix
        np.testing.assert_allclose(g @ g.T, np.array(ref["gram"]), atol=2e-6)
        for row, want in zip(g, ref["global"], strict=True):
            np.testing.assert_allclose(_summary(row, 24), want["samples"], atol=1e-6)
    else:
        np.testing.assert_allclose(g, np.array(ref["global"]), atol=2e-6)
    if layout == "hloc":  # MATLAB's input: 0–255 minus the average colour
        assert nv.provider.extractor.model.input_mode == "mean"
        np.testing.assert_allclose(nv.provider.extractor.model.pixel_mean, ref["pixel_mean"])


def test_patch_descriptors_shortlist_and_reranked_orders_are_the_authors(published, images):
    nv, feats = _descriptor(published["patchnetvlad"], images)
    ref = REF["patchnetvlad"]
    nd = len(REF["images"]["db"])
    maps = feats.reshape(-1, *nv.map_shape)
    g = nv.describe(feats)
    pred = np.argsort(-(g[nd:] @ g[:nd].T), axis=1, kind="stable")
    assert pred.tolist() == ref["predictions"]
    sizes, weights = tuple(REF["patch_sizes"]), tuple(REF["patch_weights"])
    for scorer, key in (("ransac", "RANSAC"), ("rapid", "spatialApproximator")):
        cfg = RerankConfig(sizes, weights, 1, scorer)
        v = GeometricVerifier(
            nv.layer, nv.map_shape, nv.cell_px, cfg, nv.pca_mean, nv.pca_proj, nv.pca_bias
        )
        v.prepare(maps[:nd], store=None)
        if scorer == "ransac":
            for i in range(len(images)):  # patch descriptors (P × PCS, the reference's PCS × P)
                for s, patches in enumerate(v.describe(maps[i])):
                    want = ref["local"][i][s]
                    assert patches.size == want["size"]
                    np.testing.assert_allclose(_summary(patches.T, 12), want["samples"], atol=2e-6)
        # rapid scores are divided by their largest value (x_max² + y_max²) to lie in [0, 1]
        top = np.array(
            [max(int(i[:, 0].max()) ** 2 + int(i[:, 1].max()) ** 2, 1) for i, _ in v.grids]
        )
        scale = top if scorer == "rapid" else np.ones(len(sizes))
        for q in range(len(pred)):
            per = v.per_scale(v.describe(maps[nd + q]), pred[q])
            np.testing.assert_allclose(
                per * scale, -np.array(ref[key]["per_scale"][q]), rtol=1e-6, atol=1e-9
            )
            order = pred[q][np.argsort(-fuse_scales(per, weights), kind="stable")]
            assert order.tolist() == ref[key]["reranked"][q], (scorer, q)


def test_a_published_assignment_bias_is_used_and_the_model_recorded_as_published(
    published, images, tmp_path
):
    """NetVLAD v2 checkpoints carry the soft-assignment's bias: it is the layer's bias (v1's
    absent one is zero), and the model is recorded as published, with its file and layout."""
    sd = {k: torch.from_numpy(v) for k, v in _weights().items()}
    bias = torch.linspace(-2.0, 2.0, K)
    path = tmp_path / "v2.pth.tar"
    torch.save({"state_dict": {**sd, "pool.conv.bias": bias}}, path)
    v2, feats = _descriptor(path, images)
    v1, _ = _descriptor(published["patchnetvlad"], images)
    assert torch.equal(v2.layer.conv.bias.cpu(), bias)
    assert torch.equal(v1.layer.conv.bias.cpu(), torch.zeros(K))
    assert not np.allclose(v2.describe(feats), v1.describe(feats), atol=1e-3)
    assert v2.pca_info == {"dim": PCS, "published": True}
    assert v2.train_info == {"mode": "published", "weights": str(path), "layout": "patchnetvlad"}


def test_a_checkpoint_of_another_layout_is_one_line(tmp_path):
    odd = tmp_path / "odd.pth"
    torch.save({"state_dict": {"fc.weight": torch.zeros(2, 2)}}, odd)
    assert read_published_netvlad(odd) is None  # not a NetVLAD checkpoint at all
    with pytest.raises(InputError, match=r"odd\.pth: does not match vgg16 .*NetVLAD checkpoint"):
        create_backbone("vgg16", odd)
    cut = tmp_path / "cut.pth"
    state = {f"encoder.{i}.weight": torch.zeros(1) for i in CONVS[:-1]}
    state |= {f"encoder.{i}.bias": torch.zeros(1) for i in CONVS[:-1]}
    torch.save({"state_dict": {**state, "pool.centroids": torch.zeros(K, 512),
                               "pool.conv.weight": torch.zeros(K, 512, 1, 1)}}, cut)  # fmt: skip
    assert _refusal(cut) == (
        f"{cut}: a NetVLAD checkpoint (pytorch-netvlad layout) without encoder.28.weight: its "
        "encoder is not VGG16 cut after conv5_3"
    )


def test_another_backbone_asked_for_is_refused(published):
    with pytest.raises(BackendError, match=r"backbone=resnet50 cannot use it"):
        NetVLADDescriptor(NetVLADConfig(weights=str(published["hloc"]), backbone="resnet50"))
    with pytest.raises(InputError, match=r"a VGG16 NetVLAD checkpoint \(hloc layout\), not a"):
        create_backbone("resnet18", published["hloc"])


def _counting_loads(monkeypatch) -> list[str]:
    import topocli.features.published as pub

    seen: list[str] = []
    real = pub.load_torch_file

    def counted(path):
        seen.append(Path(path).name)
        return real(path)

    monkeypatch.setattr(pub, "load_torch_file", counted)
    return seen


def test_a_published_file_is_read_once_and_not_kept_after_set_up(published, images, monkeypatch):
    import topocli.features.published as pub

    seen = _counting_loads(monkeypatch)
    nv, _ = _descriptor(published["patchnetvlad"], images)  # the set-up size, then the images'
    nv.use_input_size((H + 32, W + 32))  # another map size: a copy of the built backbone
    assert seen == ["patchnetvlad.pth.tar"]
    assert pub._LAST == {}  # nothing of the 512 MB kind stays once the localizer is gone
    assert nv.published.backbone == {} and nv.pca_proj is not None  # the encoder is the model's


def test_a_plain_backbone_checkpoint_is_read_once(tmp_path, monkeypatch):
    import topocli.features.published as pub

    state = create_backbone("resnet18").state_dict()  # seeded random weights, a warning
    torch.save({"state_dict": state}, tmp_path / "r18.pth")
    seen = _counting_loads(monkeypatch)
    cfg = NetVLADConfig(backbone="resnet18", stage="layer3", weights=str(tmp_path / "r18.pth"))
    nv = NetVLADDescriptor(cfg)
    nv.use_input_size((96, 128))
    assert seen == ["r18.pth"] and pub._LAST == {} and nv.published is None
    # every size's extractor holds the file's weights (batch norm folded into the convolutions:
    # the classifier, which has none, is as stored)
    assert len(nv._providers) == 2
    for p in nv._providers.values():
        assert torch.equal(p.extractor.model.state_dict()["fc.weight"], state["fc.weight"])


def test_grnn_gc_module_uses_the_published_model_and_does_not_store_it(published, monkeypatch):
    from topocli.backends import create_backend
    from topocli.methods.graph_localizer import GraphLocalizer

    # the graph network's own weights do not matter here (untrained: none)
    monkeypatch.setattr(GraphLocalizer, "state_dict", lambda self: {"net.w": np.zeros(1)})

    grnn = create_backend("grnn", params={"grnn": {"gc_weights": str(published["patchnetvlad"])}})
    d = grnn.gc.descriptor
    assert d.published is not None and not grnn.gc.needs_training
    assert (d.config.backbone, d.config.pca_dim) == ("vgg16", PCS)
    assert not any(k.startswith("gc.") for k in grnn.state_dict())
    plain = create_backend("grnn")
    assert any(k.startswith("gc.") for k in plain.state_dict())


def test_localize_with_a_bad_weights_file_is_one_line(cli, tmp_path, tiny_dataset):
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a torch file")
    r = cli(
        "localize", "--backend", "netvlad", str(tiny_dataset), "--param",
        f"netvlad.weights={bad}", "--out", str(tmp_path / "out"),
    )  # fmt: skip
    assert r.code == 2, r.err
    assert "Traceback" not in r.err
    lines = [ln for ln in r.err.strip().splitlines() if "bad.pth" in ln]
    assert lines and "cannot read weights" in lines[0]
    assert not (tmp_path / "out").exists()


def test_a_model_describes_its_layout_clusters_and_wpca(published):
    assert read_published_netvlad(published["patchnetvlad"]).describe() == (
        f"patchnetvlad layout: VGG16 conv5_3, NetVLAD K={K}, WPCA to {PCS}"
    )
    assert read_published_netvlad(published["pytorch-netvlad"]).describe() == (
        f"pytorch-netvlad layout: VGG16 conv5_3, NetVLAD K={K}"
    )


def test_a_matlab_model_in_double_precision_is_held_in_float32_and_keeps_its_path(
    published, tmp_path
):
    """MATLAB saves doubles by default: the model is held in float32 (the published WPCA is
    512 MB as such), with the same numbers as the single-precision file."""
    path = tmp_path / "double.mat"
    _write_mat(path, {k: v.astype(np.float64) for k, v in _weights().items()})
    m, ref = read_published_netvlad(path), read_published_netvlad(published["hloc"])
    assert m.path == path and m.layout == "hloc"
    for name in ("assign_weight", "centroids", "wpca_weight", "wpca_bias"):
        a = getattr(m, name)
        assert a.dtype == np.float32 and np.array_equal(a, getattr(ref, name)), name
    assert all(v.dtype == torch.float32 for v in m.backbone.values())


def test_a_matlab_file_that_is_not_the_hloc_net_says_what_it_lacks(tmp_path):
    from scipy.io import savemat

    other = tmp_path / "other.mat"
    savemat(str(other), {"x": np.zeros(3)})
    assert _refusal(other) == (
        f"{other}: not a MATLAB NetVLAD model (hloc layout: a 'net' struct with 'layers'; "
        "KeyError: 'net')"
    )
    short = tmp_path / "short.mat"
    relu = {"type": "relu", "weights": np.array([], dtype=object)}
    savemat(str(short), {"net": {"layers": _cell(*[relu] * 5)}})
    assert _refusal(short) == (
        f"{short}: a 'net' of 5 layers; the hloc layout has VGG16's 29, then the NetVLAD core "
        "at layer 30"
    )


def test_a_wpca_bias_of_another_length_is_refused_by_name(tmp_path):
    sd = {k: torch.from_numpy(v) for k, v in _weights().items()}
    path = tmp_path / "bias.pth.tar"
    torch.save({"state_dict": {**sd, "WPCA.0.bias": torch.zeros(PCS + 1)}}, path)
    assert _refusal(path) == (
        f"{path}: a NetVLAD checkpoint (patchnetvlad layout) with a WPCA bias of shape ({PCS + 1},)"
    )


@pytest.mark.parametrize("wrap", ["outer", "inner"])
def test_a_checkpoint_trained_under_data_parallel_reads_as_the_plain_one(published, tmp_path, wrap):
    """nn.DataParallel adds ``module.``: around the whole model, or (Patch-NetVLAD's training)
    around the encoder and the pool."""
    sd = {k: torch.from_numpy(v) for k, v in _weights().items()}
    if wrap == "outer":
        sd = {f"module.{k}": v for k, v in sd.items()}
    else:
        sd = {k.replace(".", ".module.", 1): v for k, v in sd.items()}
    path = tmp_path / f"{wrap}.pth.tar"
    torch.save({"state_dict": sd}, path)
    m, ref = read_published_netvlad(path), read_published_netvlad(published["patchnetvlad"])
    assert m is not None and m.layout == "patchnetvlad"
    assert m.backbone.keys() == ref.backbone.keys()
    assert all(torch.equal(m.backbone[k], ref.backbone[k]) for k in ref.backbone)
    for name in ("assign_weight", "centroids", "wpca_weight", "wpca_bias"):
        assert np.array_equal(getattr(m, name), getattr(ref, name)), name


def test_an_encoder_that_goes_past_conv5_3_is_refused_by_name(tmp_path):
    sd = {k: torch.from_numpy(v) for k, v in _weights().items()}
    path = tmp_path / "long.pth.tar"
    torch.save({"state_dict": {**sd, "encoder.30.weight": torch.zeros(1)}}, path)
    assert _refusal(path) == (
        f"{path}: a NetVLAD checkpoint (patchnetvlad layout) whose encoder goes past conv5_3 "
        "(encoder.30.weight); topocli reads VGG16 cut after conv5_3"
    )


def test_a_safetensors_file_is_a_backbone_and_not_opened_by_the_torch_loader(tmp_path, monkeypatch):
    """Published models come in their authors' layouts (.pth.tar, .mat); a .safetensors file is
    a backbone's weights, read by the backbone's safetensors loader only."""
    from safetensors.torch import save_file

    sd = {k: torch.from_numpy(v).contiguous() for k, v in _weights().items()}
    path = tmp_path / "netvlad.safetensors"
    save_file(sd, str(path))
    seen = _counting_loads(monkeypatch)
    assert read_published_netvlad(path) is None and seen == []
