"""The `sad` backend: patch-normalised thumbnails and SAD ranking."""

import numpy as np
import pytest
from topocli_sad import SadConfig, thumbnail

from topocli.backends import create_backend
from topocli.data.model import Frame
from topocli.data.native import load_dataset
from topocli.eval.compare import compare


def test_patch_normalisation_gives_zero_mean_unit_std_blocks():
    rgb = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    t = thumbnail(rgb, SadConfig(width=32, height=32, patch=8)).reshape(32, 32)
    blocks = t.reshape(4, 8, 4, 8)
    assert np.allclose(blocks.mean(axis=(1, 3)), 0, atol=1e-4)
    assert np.allclose(blocks.std(axis=(1, 3)), 1, atol=1e-3)


def test_patch_normalisation_ignores_brightness_and_contrast():
    rgb = np.random.default_rng(0).integers(40, 200, (64, 64, 3)).astype(np.float64)
    cfg = SadConfig()
    a = thumbnail(rgb.astype(np.uint8), cfg)
    b = thumbnail(np.clip(rgb * 0.6 + 30, 0, 255).astype(np.uint8), cfg)
    assert np.abs(a - b).mean() < 0.05
    nonorm = SadConfig(patch=0)
    assert (
        np.abs(
            thumbnail(rgb.astype(np.uint8), nonorm)
            - thumbnail(np.clip(rgb * 0.6 + 30, 0, 255).astype(np.uint8), nonorm)
        ).mean()
        > 10
    )


def test_node_images_retrieve_themselves_under_noise(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    g = ds.environments["test-000"].graph
    b = create_backend("sad")
    b.prepare(g)
    rng = np.random.default_rng(0)
    hits = 0
    for i in range(g.n_micro):
        noisy = np.clip(
            g.load_view(i).astype(int) + rng.integers(-8, 9, (32, 32, 3)), 0, 255
        ).astype(np.uint8)
        pred = b.step(Frame(rgb=noisy))
        hits += int(pred.ranking[0] == i)
        assert set(pred.timings) == {"extract", "localize"}
        assert pred.scores.shape == (g.n_micro,)
    assert hits == g.n_micro


def test_sad_beats_chance_on_toy_flights(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    sets = ["tr-t", "tr-a", "test", "test-shift"]
    res = compare(ds, ["sad"], sets)
    for split in sets:
        s = res["backends"][0]["sets"][split]
        n_macro = np.mean(
            [ds.environments[e].graph.n_macro for e in s["metrics"]["mna"]["per_env"]]
        )
        assert s["metrics"]["oha"]["mean"] >= s["metrics"]["mna"]["mean"]
        assert s["metrics"]["r@10"]["mean"] >= s["metrics"]["r@1"]["mean"]
        # Chance MNA is 1 / n_macro; SAD must do clearly better.
        assert s["metrics"]["mna"]["mean"] > 1.5 / n_macro, (split, s["metrics"]["mna"])


def test_sad_is_deterministic(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    a = compare(ds, ["sad"], ["test"])["backends"][0]["sets"]
    b = compare(ds, ["sad"], ["test"])["backends"][0]["sets"]
    assert a == b


@pytest.mark.parametrize("bad", [{"width": 0}, {"patch": -1}])
def test_config_validation(bad):
    with pytest.raises(ValueError):
        SadConfig(**bad)
