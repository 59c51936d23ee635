"""The backbones against independent implementations: torchvision's ResNet-18, ResNet-50 and
VGG16, and RangiLyu's EfficientNet-Lite (the PyTorch port of Google's EfficientNet-Lite), each
run once outside the repository on the same image with the same weights; their outputs are
stored in tests/data/backbone_reference.json (where it came from is recorded in the file).

Every named stage, the logits and one training-mode pass (the batch norms' running statistics,
which pin their momentum) must match: a changed stride, padding, kernel, activation, batch-norm
epsilon or momentum, residual rule or input normalisation moves them far beyond the tolerance,
which only absorbs float32 summation order between torch builds."""

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import seeded_state_dict

from topocli.features.backbones import create_backbone

REFERENCE = json.loads((Path(__file__).parent / "data" / "backbone_reference.json").read_text())
MODELS = REFERENCE["models"]


def _image() -> np.ndarray:
    import skimage.data

    return skimage.data.chelsea()[50:150, 100:200]


def _summary(t: torch.Tensor) -> dict:
    a = t.detach().double().flatten().numpy()
    idx = np.linspace(0, a.size - 1, 16).round().astype(int)
    return {"shape": list(t.shape), "mean": a.mean(), "std": a.std(), "samples": a[idx]}


def _assert_close(got: dict, want: dict, where: str) -> None:
    assert got["shape"] == want["shape"], where
    scale = max(want["std"], 1e-6)
    tol = dict(rtol=1e-3, atol=1e-3 * scale, err_msg=where)
    np.testing.assert_allclose(got["mean"], want["mean"], **tol)
    np.testing.assert_allclose(got["std"], want["std"], **tol)
    np.testing.assert_allclose(got["samples"], want["samples"], **tol)


def _model(name: str):
    if name == "efficientnet-lite0":
        return create_backbone(name)  # the packaged ImageNet weights, as the reference used
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no weights given": the seeded ones are loaded next
        model = create_backbone(name)
    shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    state = {k: torch.from_numpy(v) for k, v in seeded_state_dict(shapes).items()}
    model.load_state_dict(state, strict=True)
    return model.eval()


@pytest.mark.parametrize("name", sorted(MODELS))
def test_every_stage_and_the_logits_match_the_independent_implementation(name):
    want = MODELS[name]
    model = _model(name)
    x = model.preprocess(_image())
    with torch.no_grad():
        got = model.forward_stages(x, list(want["stages"]))
        logits = model(x)
    assert set(got) == set(want["stages"])
    for stage, ref in want["stages"].items():
        _assert_close(_summary(got[stage]), ref, f"{name} {stage}")
    _assert_close(_summary(logits), want["logits"], f"{name} logits")
    assert torch.topk(logits[0], 5).indices.tolist() == want["top5"]


@pytest.mark.parametrize("name", sorted(n for n in MODELS if "train_pass" in MODELS[n]))
def test_one_training_pass_updates_batch_norm_statistics_as_the_reference(name):
    want = MODELS[name]["train_pass"]
    model = _model(name).train()
    with torch.no_grad():
        model(model.preprocess(_image()))
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    got_mean = sum(float(b.running_mean.double().sum()) for b in bns)
    got_var = sum(float(b.running_var.double().sum()) for b in bns)
    np.testing.assert_allclose(got_mean, want["running_mean_sum"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(got_var, want["running_var_sum"], rtol=1e-4, atol=1e-4)
