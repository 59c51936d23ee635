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
