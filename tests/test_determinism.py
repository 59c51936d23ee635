"""Two trainings with one seed give bit-identical weights (the engineering rule: results are
deterministic for a given --seed)."""

import torch
from topocli_goln import GOLNConfig, GOLNLocalizer
from topocli_stgln import STGLNConfig, STGLNLocalizer

from topocli.data.native import load_dataset


def test_graph_localizer_training_is_bit_identical_for_one_seed(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    for make in (
        lambda: GOLNLocalizer(GOLNConfig(feature_dim=16, epochs=3, lr=3e-3, validation=0.0)),
        lambda: STGLNLocalizer(STGLNConfig(feature_dim=16, epochs=3, lr=3e-3, validation=0.0)),
    ):
        a, b = make(), make()
        ha, hb = a.fit(ds, ["train", "tr-a"]).history, b.fit(ds, ["train", "tr-a"]).history
        assert [h["loss"] for h in ha] == [h["loss"] for h in hb]
        for k, v in a.model.state_dict().items():
            assert torch.equal(v, b.model.state_dict()[k]), k
    assert torch.are_deterministic_algorithms_enabled()


def test_importing_changes_no_torch_setting_and_building_a_torch_backend_does(tmp_path):
    """Determinism is switched on by an explicit call when a torch backend is built, not as a
    side effect of importing a module (a library user's own torch code is left alone)."""
    import subprocess
    import sys

    torch_backends = ["grnn", "goln", "stgln", "netvlad", "patchnetvlad", "csmg", "tcgat", "s2g",
                      "transfer", "geocnn"]  # fmt: skip
    code = f"""
import importlib.metadata, warnings
import torch
import topocli.methods.layers, topocli.features.backbones, topocli.methods.place_classifier
for ep in importlib.metadata.entry_points(group="topocli.backends"):
    ep.load()
assert not torch.are_deterministic_algorithms_enabled(), "an import switched it on"
from topocli.backends import create_backend
for name in {torch_backends!r}:
    torch.use_deterministic_algorithms(False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        create_backend(name)
    assert torch.are_deterministic_algorithms_enabled(), name
print("ok")
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]
