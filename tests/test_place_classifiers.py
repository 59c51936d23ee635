"""The thesis's place classifiers (bovw, transfer, geocnn) and their shared base: the network
of §6.2.1 to the weight, the lightness augmentation of §5.1.1, dense SIFT, fitting on a map."""

from __future__ import annotations

import math
import time

import cv2
import numpy as np
import pytest
import torch

from topocli.backends import create_backend
from topocli.core.images import write_rgb
from topocli.data.model import Frame
from topocli.graph.io import save_graph
from topocli.graph.model import Edge, MacroNode, MicroNode, TopoGraph
from topocli.methods.place_classifier import (
    PlaceClassifier,
    PlaceClassifierConfig,
    lightness_copies,
    random_crops,
)


def rgb_map(root, n_places=4, views=4, size=64, seed=0) -> TopoGraph:
    """Places whose views are distinct pictures (blobs and bars of their own colours)."""
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True)
    macros = []
    for i in range(n_places):
        vs = []
        for k in range(views):
            img = cv2.resize(
                rng.uniform(0, 255, (8, 8, 3)).astype(np.uint8), (size, size), cv2.INTER_CUBIC
            )
            for _ in range(6):
                x, y = rng.integers(0, size - 12, 2)
                img[y : y + 12, x : x + int(rng.integers(3, 12))] = rng.integers(0, 255, 3)
            rel = f"images/{i}_{k}.png"
            write_rgb(root / rel, img)
            vs.append(MicroNode(id=views * i + k, macro=i, yaw=k * 2 * math.pi / views, image=rel))
        macros.append(MacroNode(id=i, position=(float(i), 0.0, 0.0), kind="keyframe", views=vs))
    g = TopoGraph(macros, [Edge(i, i + 1, 1.0) for i in range(n_places - 1)], root=root)
    save_graph(g, root)
    return g


def test_geocnn_is_the_thesis_network_to_the_weight():
    from topocli_geocnn.localizer import GeoCNN

    net = GeoCNN(10)
    counts = [sum(p.numel() for p in m.parameters()) for m in net.convs]
    assert counts == [7104, 124448, 92952, 185872]  # §6.2.1's weights column
    inception = sum(p.numel() for p in [*net.left.parameters(), *net.right.parameters()])
    assert inception == 4912
    assert sum(p.numel() for p in net.fc.parameters()) == 627400
    assert sum(p.numel() for p in net.out.parameters()) == 2010
    x = torch.zeros(1, 3, 300, 300)
    sizes = []
    for conv in net.convs:
        x = conv(x)
        sizes.append(tuple(x.shape[1:]))
    assert sizes == [(48, 98, 98), (32, 45, 45), (24, 35, 35), (16, 14, 14)]
    assert not any(isinstance(m, torch.nn.modules.pooling._MaxPoolNd) for m in net.modules())
    assert net(torch.zeros(2, 3, 300, 300)).shape == (2, 10)


def test_lightness_copies_scale_the_value_channel_and_clip():
    img = np.full((4, 4, 3), (200, 100, 50), np.uint8)
    copies = lightness_copies(img)
    v = [cv2.cvtColor(c, cv2.COLOR_RGB2HSV)[0, 0, 2] for c in copies]
    assert v == pytest.approx([40, 80, 255, 255], abs=2)  # 200 × 0.2, 0.4, 1.4 → clipped, 1.6
    h0 = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)[0, 0, 0]
    assert all(abs(int(cv2.cvtColor(c, cv2.COLOR_RGB2HSV)[0, 0, 0]) - int(h0)) <= 2 for c in copies)


def test_random_crops_are_windows_of_the_image_resized_back():
    """A crop is a window of side share in [min_scale, 1] anywhere inside the image, resized
    back to the image's size. Cropping a label image whose pixel holds its own index (nearest
    neighbour) reveals each window; the RGB crops drawn with the same seed are those windows
    resized bilinearly."""
    h, w = 40, 48
    ids = np.arange(h * w, dtype=np.int32).reshape(h, w)
    label_crops = random_crops(ids, 6, 0.7, np.random.default_rng(0), nearest=True)
    rgb = np.random.default_rng(1).integers(0, 256, (h, w, 3), dtype=np.uint8)
    rgb_crops = random_crops(rgb, 6, 0.7, np.random.default_rng(0))
    sizes = set()
    for lab, crop in zip(label_crops, rgb_crops, strict=True):
        assert lab.shape == (h, w) and crop.shape == rgb.shape and crop.dtype == np.uint8
        y0, x0 = divmod(int(lab[0, 0]), w)
        y1, x1 = divmod(int(lab[-1, -1]), w)
        ch, cw = y1 - y0 + 1, x1 - x0 + 1
        assert 0.7 * h - 1 <= ch <= h and 0.7 * w - 1 <= cw <= w
        assert abs(ch / h - cw / w) < 0.05  # one side share for both sides
        window = ids[y0 : y0 + ch, x0 : x0 + cw]
        assert set(np.unique(lab)) <= set(window.ravel().tolist())  # nothing from outside
        want = cv2.resize(rgb[y0 : y0 + ch, x0 : x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR)
        assert np.array_equal(crop, want)
        sizes.add((ch, cw))
    assert len(sizes) > 1  # the share is drawn per crop


def test_augmentation_is_crops_then_lightness_copies_of_each_with_its_label():
    """§5.1.1 and the base class: every training image, ``augment`` random crops of it, and
    with ``hsv`` the four lightness copies of each of those, all with the image's label."""
    from topocli.methods.place_classifier import PlaceClassifierConfig, augmented

    imgs = [np.full((8, 8, 3), v, np.uint8) for v in (60, 120)]
    imgs[1][:4] = 10  # not flat, so crops differ from the image
    out, labels = augmented(
        imgs, [3, 1], PlaceClassifierConfig(augment=2, hsv=True), np.random.default_rng(0)
    )
    assert len(out) == 2 * (1 + 2) * 5 and labels.tolist() == [3] * 15 + [1] * 15
    assert np.array_equal(out[0], imgs[0]) and np.array_equal(out[15], imgs[1])
    base = out[15:18]  # the image and its two crops
    copies = [c for im in base for c in lightness_copies(im)]
    assert all(np.array_equal(a, b) for a, b in zip(out[18:30], copies, strict=True))
    plain, _ = augmented(imgs, [3, 1], PlaceClassifierConfig(augment=2), np.random.default_rng(0))
    assert len(plain) == 6 and all(
        np.array_equal(a, b) for a, b in zip(plain[3:], base, strict=True)
    )


def test_crops_of_the_whole_image_are_allowed_and_empty_or_larger_ones_refused():
    """crop_scale is a crop's smallest side share, in (0, 1]: at 1 every crop is the image."""
    from topocli.methods.place_classifier import PlaceClassifierConfig, augmented

    img = np.arange(8 * 8 * 3, dtype=np.uint8).reshape(8, 8, 3)
    cfg = PlaceClassifierConfig(augment=3, crop_scale=1.0)
    out, _ = augmented([img], [0], cfg, np.random.default_rng(0))
    assert len(out) == 4 and all(np.array_equal(o, img) for o in out)
    for bad in (0.0, 1.01, -0.5):
        with pytest.raises(ValueError, match=r"crop_scale in \(0, 1\] required"):
            PlaceClassifierConfig(crop_scale=bad)
    with pytest.raises(ValueError, match="augment >= 0"):
        PlaceClassifierConfig(augment=-1)


@pytest.mark.parametrize("spec", ["bovw", "transfer"])
def test_classifier_heads_learn_a_tiny_separable_problem(spec, one_thread):
    """The thesis's trained layers (BoVW's leaky-ReLU network, the transfer head) on encoded
    inputs: four classes around 3·e_k in R^4 are told apart, held-out points included."""
    params = {"bovw": {"hidden": [8], "lr": 0.05, "epochs": 40}}
    params["transfer"] = {"hidden": 8, "lr": 0.05, "epochs": 40}
    loc = create_backend(spec, params={spec: params[spec]})
    rng = np.random.default_rng(0)
    y = np.repeat(np.arange(4), 10)
    x = (3 * np.eye(4)[y] + 0.3 * rng.normal(size=(40, 4))).astype(np.float32)
    loc._fit_classes(x, y.astype(np.int64), 4)
    assert (loc.log_probs(x).argmax(1) == y).all()
    held = (3 * np.eye(4) + 0.3 * rng.normal(size=(4, 4))).astype(np.float32)
    assert loc.log_probs(held).argmax(1).tolist() == [0, 1, 2, 3]
    assert np.allclose(np.exp(loc.log_probs(held)).sum(1), 1.0, atol=1e-5)  # a softmax


class _ViewCoder(PlaceClassifier):
    """A stand-in classifier with a chosen encoder: ``mirror-blind`` reads the view's id from
    its (left-right symmetric) red level, as a flip-invariant network would see it;
    ``mirror-only`` sees the side of the green band and nothing else."""

    name = "flip-test"
    Config = PlaceClassifierConfig

    def __init__(self, encoder, config):
        super().__init__(config)
        self.encoder = encoder

    def encode(self, images):
        if self.encoder == "mirror-blind":
            ids = [int(round(img[..., 0].mean() / 10)) for img in images]
            return np.eye(16, dtype=np.float32)[ids] * 4
        side = [img[:, : img.shape[1] // 2, 1].mean() - img[:, img.shape[1] // 2 :, 1].mean()
                for img in images]  # fmt: skip
        return np.array(side, np.float32)[:, None] / 64

    def make_net(self, d_in, n_classes):
        return torch.nn.Linear(d_in, n_classes)


def _banded_map(root) -> TopoGraph:
    """4 places × 4 views, 16 × 16: view k's red level is 10 k, a green band on its left."""
    (root / "images").mkdir(parents=True)
    macros = []
    for i in range(4):
        vs = []
        for k in range(4):
            img = np.zeros((16, 16, 3), np.uint8)
            img[..., 0] = 10 * (4 * i + k)
            img[:, :4, 1] = 255
            rel = f"images/{i}_{k}.png"
            write_rgb(root / rel, img)
            vs.append(MicroNode(id=4 * i + k, macro=i, yaw=k * math.pi / 2, image=rel))
        macros.append(MacroNode(id=i, position=(float(i), 0.0, 0.0), kind="keyframe", views=vs))
    g = TopoGraph(macros, [Edge(i, i + 1, 1.0) for i in range(3)], root=root)
    save_graph(g, root)
    return g


def test_flip_experiment_counts_correct_tricked_and_missed_as_the_thesis(tmp_path, one_thread):
    """§5.5.2: training = every original image in its class plus half of the mirrored copies
    as a new class "flipped"; test = the other half of the mirrored copies; Correct = called
    flipped, Tricked = called the class of the image it was mirrored from, Missed = anything
    else. A flip-invariant encoder is tricked every time (the thesis's Inception network:
    97.43 %); an encoder that sees only the mirroring is always correct."""
    g = _banded_map(tmp_path)
    cfg = PlaceClassifierConfig(augment=0, epochs=100, lr=0.05, batch=32)
    blind = _ViewCoder("mirror-blind", cfg).flip_experiment(g)
    assert (blind["test_images"], blind["train_images"], blind["classes"]) == (8, 24, 5)
    assert (blind["correct"], blind["tricked"], blind["missed"]) == (0.0, 1.0, 0.0)
    only = _ViewCoder("mirror-only", cfg).flip_experiment(g)
    assert (only["correct"], only["tricked"], only["missed"]) == (1.0, 0.0, 0.0)
    keys = {"test_images", "train_images", "classes", "correct", "tricked", "missed", "seconds"}
    assert set(only) == keys
    # the wall time in seconds, to a tenth (a float, not a count or an absolute clock)
    assert isinstance(only["seconds"], float) and 0.0 <= only["seconds"] < 600
    assert round(only["seconds"], 1) == only["seconds"]


def test_the_flip_experiment_with_augmented_crops_follows_the_seed(tmp_path, one_thread):
    """With random crops the training views come from the classifier's seeded generator: two
    runs of one seed give the same counts (an unseeded draw would not be reproducible)."""
    g = _banded_map(tmp_path)
    cfg = PlaceClassifierConfig(augment=2, epochs=3, lr=0.05, batch=32)
    a, b = (_Recorder(cfg) for _ in range(2))
    ra, rb = a.flip_experiment(g), b.flip_experiment(g)
    assert ra["train_images"] == 16 * 3 + 16 * 3 // 2  # 16 views and 2 crops each, half mirrored
    assert {k: v for k, v in ra.items() if k != "seconds"} == {
        k: v for k, v in rb.items() if k != "seconds"
    }
    assert [len(x) for x in a.seen] == [len(x) for x in b.seen]
    for sa, sb in zip(a.seen, b.seen, strict=True):  # the same images encoded, batch by batch
        assert all(np.array_equal(x, y) for x, y in zip(sa, sb, strict=True))


class _Recorder(_ViewCoder):
    """Records every image it encodes; encodes each as the side of its green band."""

    def __init__(self, config):
        super().__init__("mirror-only", config)
        self.seen: list[list[np.ndarray]] = []

    def encode(self, images):
        self.seen.append([np.array(img) for img in images])
        return super().encode(images)


def test_the_flip_experiment_trains_on_mirror_images_of_a_seeded_half(tmp_path, one_thread):
    g = _banded_map(tmp_path)
    cfg = PlaceClassifierConfig(augment=0, epochs=5, lr=0.05, batch=32)
    runs = []
    for _ in range(2):
        rec = _Recorder(cfg)
        out = rec.flip_experiment(g)
        train, test = rec.seen[0], rec.seen[1]
        originals = train[:16]
        assert len(train) == 16 + 8 and len(test) == 8 and rec.n_classes == out["classes"] == 5
        for img in train[16:] + test:  # each a left-right mirror of one original view
            assert img[:, 12:, 1].min() == 255 and img[:, :4, 1].max() == 0  # the band moved
            assert any(np.array_equal(img, o[:, ::-1]) for o in originals)
        # the two halves are disjoint and make up every mirrored view
        keys = {img.tobytes() for img in train[16:]} | {img.tobytes() for img in test}
        assert len(keys) == 16
        runs.append([img.tobytes() for img in train[16:]])
    assert runs[0] == runs[1]  # the halves follow the seed


def test_lightness_copies_scale_the_value_channel_and_keep_black_black():
    from topocli.methods.place_classifier import HSV_FACTORS, lightness_copies

    img = np.zeros((2, 2, 3), np.uint8)
    img[0, 0] = (200, 100, 50)  # V = 200
    copies = lightness_copies(img)
    assert len(copies) == len(HSV_FACTORS) == 4
    for f, c in zip(HSV_FACTORS, copies, strict=True):
        assert c[1:, :].max() == 0 and c[0, 1].max() == 0  # black stays black
        assert abs(int(c[0, 0].max()) - min(255.0, 200 * f)) <= 1  # V' = min(255, V · f)


def test_fit_images_takes_labels_in_range_only(one_thread):
    cfg = PlaceClassifierConfig(augment=0, epochs=1)
    imgs = [np.full((8, 8, 3), 10 * k, np.uint8) for k in range(3)]
    loc = _ViewCoder("mirror-blind", cfg)
    t0 = time.perf_counter()
    loc.fit_images(imgs, [1, 1, 1], 3)  # one class used of three: fine
    assert loc.n_classes == 3 and 0 < loc.fit_seconds <= time.perf_counter() - t0
    with pytest.raises(ValueError, match=r"labels must lie in 0 … 2$"):
        loc.fit_images(imgs, [0, 1, 3], 3)


def test_with_micro_classes_every_view_is_its_own_class(tmp_path, one_thread):
    from topocli.data.model import Frame

    g = _banded_map(tmp_path)
    cfg = PlaceClassifierConfig(classes="micro", augment=0, epochs=150, lr=0.05, batch=32)
    loc = _ViewCoder("mirror-blind", cfg)
    loc.prepare(g)
    assert loc.n_classes == 16
    for k in range(16):
        pred = loc.step(Frame(rgb=g.load_view(k)))
        assert pred.scores.shape == (16,) and pred.ranking[0] == k, k
        assert set(pred.timings) == {"extract", "localize"}


def test_dense_sift_takes_a_fixed_grid_of_cells():
    from topocli_bovw.localizer import dense_sift

    grey = np.random.default_rng(0).integers(0, 255, (128, 96), dtype=np.uint8)
    d = dense_sift(grey, step=8, cell=16)
    assert d.shape == (15 * 11, 128)  # centres 8, 16, …, 120 by 8, …, 88: whole cells inside


@pytest.mark.parametrize(
    "spec, params, floor",
    [
        ("bovw", {"words": 64, "hidden": [64, 64], "epochs": 40}, 14),
        ("bovw:hist", {"words": 64, "hidden": [64], "epochs": 40}, 12),
        ("transfer", {"epochs": 40}, 14),
        ("geocnn", {"epochs": 15, "augment": 1, "batch": 16, "dropout": 0.0}, 12),
    ],
)
def test_classifiers_recognise_the_places_of_the_map_they_fitted_on(tmp_path, spec, params, floor):
    g = rgb_map(tmp_path)
    name = spec.split(":")[0]
    loc = create_backend(spec, params={name: params})
    loc.prepare(g)
    right = sum(
        int(g.macro_of[loc.step(Frame(rgb=g.load_view(i, "rgb"))).ranking[0]] == g.macro_of[i])
        for i in range(g.n_micro)
    )
    assert right >= floor, (spec, right)  # 16 views of 4 places; chance is 4
    expected = g.n_micro * (1 + loc.config.augment)
    assert loc.samples == expected


def test_classifier_is_deterministic_and_hsv_multiplies_the_training_set(tmp_path):
    g = rgb_map(tmp_path)
    frame = Frame(rgb=g.load_view(3, "rgb"))
    params = {"bovw": {"words": 32, "hidden": [32], "epochs": 5, "augment": 2}}
    a, b = create_backend("bovw", params=params), create_backend("bovw", params=params)
    a.prepare(g)
    b.prepare(g)
    assert np.array_equal(a.step(frame).scores, b.step(frame).scores)
    h = create_backend("bovw:hsv", params=params)
    h.prepare(g)
    assert h.samples == 5 * a.samples  # each image and its four lightness copies
    micro = create_backend("bovw:micro", params=params)
    micro.prepare(g)
    assert micro.step(frame).scores.shape == (g.n_micro,) and micro.n_classes == g.n_micro


def test_fit_images_learns_labelled_pictures_the_same_as_a_map(tmp_path):
    """The thesis's protocol (labelled frames, no map): fitting on the map's views as plain
    labelled images gives the classifier prepare() fits, and a wrong label is refused."""
    g = rgb_map(tmp_path)
    params = {"bovw": {"words": 64, "hidden": [64, 64], "epochs": 40, "augment": 2}}
    a, b = create_backend("bovw", params=params), create_backend("bovw", params=params)
    a.prepare(g)
    views = [g.load_view(i, "rgb") for i in range(g.n_micro)]
    b.fit_images(views, g.macro_of, g.n_macro)
    assert b.samples == a.samples == 3 * g.n_micro
    assert np.array_equal(a.class_scores(views[:5]), b.class_scores(views[:5]))
    assert (b.class_scores(views).argmax(1) == np.asarray(g.macro_of)).mean() >= 0.75
    with pytest.raises(ValueError, match="labels must lie in 0"):
        b.fit_images(views[:2], [0, g.n_macro], g.n_macro)


def test_thesis_split_holds_out_random_frames_or_whole_blocks():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "benchmarks" / "thesis_split.py"
    spec = importlib.util.spec_from_file_location("thesis_split", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    keys = [(s, k) for s in ("a", "b") for k in range(100)]
    tr, va, te = mod.split(keys, "random", 20, np.random.default_rng(0))
    assert (len(tr), len(va), len(te)) == (160, 20, 20)  # the thesis's 80 / 10 / 10
    assert len(np.intersect1d(tr, te)) == 0 and len(np.union1d(np.union1d(tr, va), te)) == 200
    tr, va, te = mod.split(keys, "blocks", 20, np.random.default_rng(0))
    assert (len(tr), len(va), len(te)) == (120, 40, 40)
    for s in (0, 100):  # each test block is 20 consecutive frames of one sequence
        block = te[(te >= s) & (te < s + 100)]
        assert len(block) == 20 and block.max() - block.min() == 19
    # no test frame is next to a training frame of its sequence
    near = {(keys[i][0], keys[i][1] + d) for i in tr for d in (-1, 1)}
    assert sum(keys[i] in near for i in te) <= 4  # only at the two edges of each test block


def test_classifiers_run_as_compare_rows(cli, tiny_dataset, tmp_path):
    out = tmp_path / "cmp"
    r = cli(
        "compare",
        tiny_dataset,
        "--set",
        "test",
        "--backends",
        "bovw,transfer",
        "--out",
        out,
        "--param",
        "bovw.words=32",
        "--param",
        "bovw.epochs=3",
        "--param",
        "transfer.epochs=3",
    )
    assert r.code == 0, r.err
    import json

    rows = {e["spec"]: e for e in json.loads((out / "results.json").read_text())["backends"]}
    for spec in ("bovw", "transfer"):
        row = rows[spec]
        assert row["status"] == "ok" and row["error"] is None, row
        test = row["sets"]["test"]
        assert test["n_frames"] > 0 and 0.0 <= test["metrics"]["mna"]["mean"] <= 1.0
        pred = (out / "predictions" / f"{spec}.csv").read_text().splitlines()
        assert len(pred) == 1 + test["n_frames"]  # a ranking for every test frame
    assert rows["bovw"]["sets"]["test"]["n_frames"] == rows["transfer"]["sets"]["test"]["n_frames"]


def test_lightness_copies_floor_the_exact_product():
    """V' = ⌊V · f⌋ exactly: at f = 1.4 the grey values 45, 85, 90, 165 … 180 are where a
    float64 product falls just below the integer (45 · 1.4 = 62.999…) and truncates a step
    low; the float32 arithmetic used gives the exact floor for every V and factor."""
    from fractions import Fraction

    from topocli.methods.place_classifier import HSV_FACTORS

    grey = np.repeat(np.arange(256, dtype=np.uint8)[None, :, None], 3, axis=2)  # 1 × 256
    for f, copy in zip(HSV_FACTORS, lightness_copies(grey), strict=True):
        want = [min(255, int(Fraction(v) * Fraction(str(f)))) for v in range(256)]
        assert copy[0, :, 0].tolist() == want, f  # grey stays grey: R = G = B = V


def test_a_batch_of_encodings_is_float32_whatever_the_encoder_returned():
    loc = _ViewCoder("mirror-blind", PlaceClassifierConfig())
    for x in (np.zeros((2, 3), np.float64), np.zeros((2, 3), np.uint8), np.zeros((2, 3))[:, ::2]):
        b = loc.batch(x)
        assert b.dtype == torch.float32 and b.shape == x.shape and b.device.type == "cpu"


def test_resize_images_by_the_size_each_resolves_to_and_leaves_the_right_size_alone():
    import cv2

    from topocli.features.input_size import InputSize
    from topocli.methods.place_classifier import resize_images

    rng = np.random.default_rng(0)
    wide, tall = (rng.integers(0, 256, s, np.uint8) for s in ((192, 256, 3), (256, 192, 3)))
    a, b = resize_images([wide, tall], InputSize.parse("long:128"))  # each by its own shape
    assert a.shape == (96, 128, 3) and b.shape == (128, 96, 3)
    assert np.array_equal(a, cv2.resize(wide, (128, 96), interpolation=cv2.INTER_LINEAR))
    (same,) = resize_images([wide], InputSize.parse("long:256"))  # already that size: itself
    assert same is wide
    (square,) = resize_images([wide], 16)
    assert square.shape == (16, 16, 3)
