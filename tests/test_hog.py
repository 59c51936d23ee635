"""The `hog` backend: whole-image HOG descriptors and cosine ranking."""

import cv2
import numpy as np
import pytest
from helpers import make_graph
from skimage.feature import hog
from topocli_hog import HogConfig, HogLocalizer, hog_descriptor

from topocli.backends import create_backend, installed_backends, register, unregister
from topocli.data.model import Frame

SMALL = HogConfig(width=32, height=32, pixels_per_cell=8, cells_per_block=2)


def test_descriptor_is_skimage_hog_of_the_resized_gray_image_l2_normalised():
    rgb = np.random.default_rng(0).integers(0, 256, (20, 24, 3), dtype=np.uint8)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    small = cv2.resize(gray, (32, 32), interpolation=cv2.INTER_LINEAR)
    ref = hog(small, orientations=9, pixels_per_cell=(8, 8), cells_per_block=(2, 2))
    ref = ref / np.linalg.norm(ref)
    got = hog_descriptor(rgb, SMALL)
    assert got.dtype == np.float32 and got.shape == (3 * 3 * 2 * 2 * 9,)
    assert np.allclose(got, ref, atol=1e-6)
    assert np.isclose(np.linalg.norm(got), 1.0, atol=1e-6)


def test_default_geometry_is_the_cv2_hog_descriptor_of_vpr_bench_size():
    # cv2.HOGDescriptor(win 512², block 32², stride 16², cell 16², 9 bins) has
    # ((win - block) / stride + 1)² blocks of (block / cell)² cells of 9 bins.
    cv2_size = ((512 - 32) // 16 + 1) ** 2 * (32 // 16) ** 2 * 9
    gray = np.random.default_rng(1).integers(0, 256, (60, 80), dtype=np.uint8)
    assert hog_descriptor(gray, HogConfig()).shape == (cv2_size,) == (34596,)


def test_flat_image_gives_a_zero_descriptor():
    assert not hog_descriptor(np.full((16, 16, 3), 90, np.uint8), SMALL).any()


def _prepared(tmp_path, config=SMALL):
    g = make_graph(4, [(0, 1), (1, 2), (2, 3)], views=2, root=tmp_path)
    b = HogLocalizer(config)
    b.prepare(g)
    return g, b


def test_a_map_view_retrieves_itself_first(tmp_path):
    g, b = _prepared(tmp_path)
    for k in range(g.n_micro):
        pred = b.step(Frame(rgb=g.load_view(k)))
        assert pred.ranking[0] == k
        assert np.isclose(pred.scores[k], 1.0, atol=1e-5)
        assert pred.scores.shape == (g.n_micro,) and pred.scores.dtype == np.float32
        assert set(pred.timings) == {"extract", "localize"}


def test_shifted_or_rotated_gradients_score_lower_than_the_identical_image(tmp_path):
    g, b = _prepared(tmp_path)
    view = g.load_view(3)
    same = b.step(Frame(rgb=view)).scores[3]
    shifted = b.step(Frame(rgb=np.roll(view, 4, axis=1))).scores[3]
    rotated = b.step(Frame(rgb=np.ascontiguousarray(view.transpose(1, 0, 2)))).scores[3]
    assert shifted < same - 0.05 and rotated < same - 0.05


def test_stripes_match_stripes_of_the_same_orientation():
    x = np.arange(32)
    vertical = np.repeat(np.repeat(((x // 4) % 2 * 255)[None, :], 32, 0)[..., None], 3, 2)
    vertical = vertical.astype(np.uint8)
    horizontal = np.ascontiguousarray(vertical.transpose(1, 0, 2))
    shifted = np.roll(vertical, 2, axis=1)  # same orientation, phase moved
    v, h, s = (hog_descriptor(im, SMALL) for im in (vertical, horizontal, shifted))
    assert float(v @ s) > 0.9 > float(v @ h)


def test_through_the_registry(tmp_path):
    register(HogLocalizer)
    try:
        where = installed_backends()["hog"]  # registered in-process: the defining module
        assert where == "topocli_hog.localizer:HogLocalizer", where
        b = create_backend("hog")
        assert b.config == HogConfig() and not b.trainable and not b.temporal
        small = type(b).config_for(None, {"width": 32, "height": 32, "pixels_per_cell": 8})
        g = make_graph(2, [(0, 1)], root=tmp_path)
        loc = HogLocalizer(small)
        loc.prepare(g)
        assert loc.step(Frame(rgb=g.load_view(1))).ranking.tolist() == [1, 0]
    finally:
        unregister("hog")


BLOCK = (
    "width and height must hold at least one block (32 pixels: pixels_per_cell × cells_per_block)"
)
POSITIVE = "pixels_per_cell and cells_per_block must be positive"


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ({"width": 31, "height": 32, "pixels_per_cell": 16, "cells_per_block": 2}, BLOCK),
        ({"height": 8}, BLOCK),
        ({"orientations": 0}, "orientations must be positive"),
        ({"pixels_per_cell": 0}, POSITIVE),
        ({"cells_per_block": 0}, POSITIVE),
        ({"block_norm": "L3"}, "block_norm must be one of L1, L1-sqrt, L2, L2-Hys"),
    ],
)
def test_config_validation(bad, message):
    with pytest.raises(ValueError) as e:
        HogConfig(**bad)
    assert str(e.value) == message
