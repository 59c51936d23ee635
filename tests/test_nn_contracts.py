"""Small contracts of the shared neural modules, worked out by hand: a user's local network
(TorchScript or torch.export) and the segmenter's output forms."""

import numpy as np
import pytest
import torch

from topocli.core.errors import BackendError, InputError
from topocli.methods.layers.local_model import LocalModel, Segmenter


class _Scores(torch.nn.Module):
    """Class scores whose argmax is the pixel's red value modulo 3."""

    def forward(self, x):
        r = (x[:, :1] * 255).round().long() % 3
        return torch.cat([(r == k).float() for k in range(3)], dim=1)


class _Ids(torch.nn.Module):
    """Class ids N × H × W (the red value modulo 5)."""

    def forward(self, x):
        return ((x[:, 0] * 255).round() % 5).long()


class _IdsChannel(torch.nn.Module):
    def forward(self, x):
        return ((x[:, :1] * 255).round() % 5).long()


class _IdsFloat(torch.nn.Module):
    def forward(self, x):
        return (x[:, 0] * 255).round() % 5 + 0.4


class _IdsFloatChannel(torch.nn.Module):
    """Float ids N × 1 × H × W, 0.6 above the red value modulo 5: rounded up, not truncated."""

    def forward(self, x):
        return (x[:, :1] * 255).round() % 5 + 0.6


class _TwoScores(torch.nn.Module):
    """Scores of two classes: the red value's parity."""

    def forward(self, x):
        r = (x[:, :1] * 255).round().long() % 2
        return torch.cat([(r == k).float() for k in range(2)], dim=1)


class _Pair(torch.nn.Module):
    def forward(self, x):
        return ((x[:, 0] * 255).round() % 5).long(), x


def _script(tmp_path, module, name="m.pt"):
    """A TorchScript file, the format users still have (deprecated in favour of torch.export)."""
    import warnings

    path = tmp_path / name
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.save(torch.jit.script(module), str(path))
    return path


def _rgb(n=2, h=3, w=4):
    return np.random.default_rng(0).integers(0, 256, (n, h, w, 3), np.uint8)


def test_a_segmenter_reads_scores_ids_with_or_without_a_channel_and_floats(tmp_path):
    rgb = _rgb()
    red = rgb[..., 0].astype(np.int64)
    got = Segmenter(_script(tmp_path, _Scores(), "scores.pt"))(rgb)
    assert got.dtype == np.int32 and np.array_equal(got, red % 3)
    for k, module in enumerate([_Ids(), _IdsChannel(), _IdsFloat()]):
        out = Segmenter(_script(tmp_path, module, f"ids{k}.pt"))(rgb)
        assert out.dtype == np.int32 and np.array_equal(out, red % 5), k
    # a float id map with a channel is rounded (not an argmax over its one channel)
    out = Segmenter(_script(tmp_path, _IdsFloatChannel(), "idsf.pt"))(rgb)
    assert np.array_equal(out, red % 5 + 1)
    # two classes' scores are scores too
    out = Segmenter(_script(tmp_path, _TwoScores(), "two.pt"))(rgb)
    assert np.array_equal(out, red % 2)


def test_a_model_returning_several_outputs_gives_its_first(tmp_path):
    m = LocalModel(_script(tmp_path, _Pair()), "depth model")
    out = m.run(_rgb())
    assert out.shape == (2, 3, 4) and torch.equal(out, torch.from_numpy(_rgb()[..., 0] % 5))


def test_the_input_is_rgb_in_0_1_channels_first(tmp_path):
    class Echo(torch.nn.Module):
        def forward(self, x):
            return x

    out = LocalModel(_script(tmp_path, Echo()), "depth model").run(_rgb(1, 2, 2))
    want = torch.from_numpy(_rgb(1, 2, 2)).permute(0, 3, 1, 2).float() / 255.0
    assert out.dtype == torch.float32 and torch.equal(out, want)


def test_an_exported_program_loads_too(tmp_path):
    prog = torch.export.export(_Scores(), (torch.rand(2, 3, 3, 4),),
                               dynamic_shapes=({0: torch.export.Dim("n", max=64)},))  # fmt: skip
    torch.export.save(prog, str(tmp_path / "scores.pt2"))
    got = Segmenter(tmp_path / "scores.pt2")(_rgb())
    assert np.array_equal(got, _rgb()[..., 0].astype(np.int64) % 3)


def test_a_wrong_output_shape_says_what_was_expected(tmp_path):
    class Flat(torch.nn.Module):
        def forward(self, x):
            return x[:, 0, 0]

    seg = Segmenter(_script(tmp_path, Flat()))
    with pytest.raises(BackendError) as err:
        seg(_rgb())
    assert str(err.value) == (
        f"{tmp_path / 'm.pt'}: the segmenter returned (2, 4) for 2 images of 3 × 4; expected "
        "class scores N × C × H × W or class ids N × H × W"
    )


def test_unreadable_or_failing_models_are_named_with_their_cause(tmp_path):
    with pytest.raises(InputError, match=r"nope\.pt: depth model file not found$"):
        LocalModel(tmp_path / "nope.pt", "depth model")
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(InputError, match=r"junk\.pt: not a TorchScript segmenter \(.+\)$") as e:
        Segmenter(tmp_path / "junk.pt")
    import warnings

    try:  # the cause in brackets is torch's own first line
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.jit.load(str(tmp_path / "junk.pt"))
    except Exception as exc:  # noqa: BLE001 - whatever torch raises
        cause = str(exc).strip().splitlines()[0][:160]
    assert str(e.value.message).endswith(f"({cause})")
    (tmp_path / "junk.pt2").write_bytes(b"not a program")
    with pytest.raises(InputError, match=r"junk\.pt2: not a torch\.export program \(.+\)$"):
        LocalModel(tmp_path / "junk.pt2", "depth model")

    class Boom(torch.nn.Module):
        def forward(self, x):
            raise RuntimeError("bad input\nsecond line")

    m = LocalModel(_script(tmp_path, Boom()), "depth model")
    with pytest.raises(BackendError, match=r"m\.pt: the depth model failed \(.+\)$"):
        m.run(_rgb())
    assert str(m.fail("is odd")) == f"{tmp_path / 'm.pt'}: the depth model is odd"


def test_a_failure_is_named_by_the_first_line_of_its_message():
    from topocli.methods.layers.local_model import _first_line

    assert _first_line(RuntimeError("  bad input\nsecond line")) == "bad input"
    assert _first_line(ValueError("")) == "ValueError"  # no message: the exception's type
    assert _first_line(OSError("x" * 200)) == "x" * 160  # at most 160 characters


# -- the graph localizers' training settings -----------------------------------------------
def test_graph_training_settings_refuse_each_bad_value_and_allow_their_limits():
    from topocli.methods.graph_localizer import GraphTrainingConfig as C

    C(window=1, batch_sequences=1, epochs=1, lr_step=1, validation=0.0, patience=1,
      feature_norm="l2", subgraph_above=0, subgraph_hops=1, lost_below=0.0)  # fmt: skip
    C(validation=0.999, lost_below=0.999)
    cases = [
        ({"window": 0}, "window and batch_sequences must be >= 1"),
        ({"batch_sequences": 0}, "window and batch_sequences must be >= 1"),
        ({"epochs": 0}, "epochs and lr_step must be >= 1"),
        ({"lr_step": 0}, "epochs and lr_step must be >= 1"),
        ({"validation": 1.0}, r"validation must be a share in \[0, 1\)"),
        ({"validation": -0.1}, r"validation must be a share in \[0, 1\)"),
        ({"patience": 0}, "patience must be >= 1"),
        ({"feature_norm": "L2"}, "feature_norm must be 'none' or 'l2'"),
        ({"subgraph_above": -1}, "subgraph_above >= 0, subgraph_hops >= 1, 0 <= lost_below < 1"),
        ({"subgraph_hops": 0}, "subgraph_above >= 0, subgraph_hops >= 1, 0 <= lost_below < 1"),
        ({"lost_below": 1.0}, "subgraph_above >= 0, subgraph_hops >= 1, 0 <= lost_below < 1"),
        ({"lost_below": -0.01}, "subgraph_above >= 0, subgraph_hops >= 1, 0 <= lost_below < 1"),
    ]
    for bad, msg in cases:
        with pytest.raises(ValueError, match=f"^{msg}$"):
            C(**bad)


def test_graph_training_defaults_are_the_papers_and_the_schedule_records_them():
    from topocli.methods.graph_localizer import GraphTrainingConfig as C

    c = C()
    assert (c.backbone, c.weights, c.image_size, c.feature_dim, c.feature_norm) == (
        "efficientnet-lite0", None, None, 512, "none")  # fmt: skip
    assert (c.epochs, c.lr, c.lr_decay, c.lr_step, c.weight_decay) == (20, 1e-4, 0.7, None, 1e-3)
    assert (c.batch_sequences, c.window, c.validation, c.patience, c.keep_best) == (
        32, 8, 0.1, None, True)  # fmt: skip
    assert (c.subgraph_above, c.subgraph_hops, c.lost_below, c.lost_margin) == (
        2000, 4, 0.05, 0.1)  # fmt: skip
    assert [C(epochs=e).decay_step for e in (1, 2, 5, 6, 10, 80)] == [1, 1, 1, 2, 2, 20]
    assert C(epochs=9, lr=3e-4, batch_sequences=4, window=2, patience=3).schedule() == {
        "optimizer": "adam",
        "lr": 3e-4,
        "weight_decay": 1e-3,
        "lr_decay": 0.7,
        "decay_every_epochs": 2,
        "epochs": 9,
        "batch_sequences": 4,
        "window": 2,
        "validation": "held-out scenes",
        "validation_share": 0.1,
        "patience": 3,
        "keep_best": True,
        "paper": {"lr": 1e-4, "lr_decay": 0.7, "decay_every_epochs": 20, "epochs": 80},
    }


def test_validation_holds_out_a_rounded_share_of_scenes_at_least_one_never_all():
    from types import SimpleNamespace

    from topocli.methods.graph_localizer import validation_split

    def seqs(n_envs, per=2):
        return [SimpleNamespace(env_id=f"e{k}") for k in range(n_envs) for _ in range(per)]

    rng = np.random.default_rng
    for n, share, want in [(10, 0.1, 1), (10, 0.25, 2), (10, 0.35, 4), (2, 0.1, 1), (2, 0.9, 1),
                           (3, 0.9, 2), (20, 0.5, 10), (1, 0.5, 0), (5, 0.0, 0)]:  # fmt: skip
        val, train, held = validation_split(seqs(n), set(), share, rng(0))
        assert len(held) == want, (n, share)
        assert len(val) == 2 * want and len(train) == 2 * (n - want)
        assert sorted(val + train) == list(range(2 * n))
        assert held == [e for e in (f"e{k}" for k in range(n)) if e in set(held)]  # in scene order


# -- NetVLAD's triplet mining ----------------------------------------------------------------
def test_netvlad_mines_its_own_places_views_and_the_hardest_far_views_by_hand():
    """A path of five places 0–1–2–3–4, two views each (micro ids 2i, 2i + 1). With
    ``neg_min_hops`` 3, a query of place 0 has negatives at places 3 and 4 (views 6–9), of
    place 1 at place 4 (views 8, 9), of place 2 none (skipped). Similarities to the query
    descriptor (1, 0): view 6 → 0.1, 7 → 0.9, 8 → 0.5, 9 → 0.9, so the hardest three are 7, 9
    (the tie in index order), 8; asking for six repeats them in turn: 7, 9, 8, 6, 7, 9."""
    from dataclasses import replace

    from helpers import make_graph

    from topocli.methods.retrieval import NetVLADConfig, NetVLADDescriptor

    g = make_graph(5, [(0, 1), (1, 2), (2, 3), (3, 4)], views=2)
    sim = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.9, 0.5, 0.9])
    desc = {"e": np.stack([sim, np.sqrt(1 - sim**2)], axis=1)}
    feats = np.arange(10)[:, None] * np.ones((1, 4))
    db = {"e": (g, feats)}
    flat = [("e", 0, "q0"), ("e", 2, "q2"), ("e", 1, "q1")]
    qdesc = np.array([[1.0, 0.0]] * 3)
    d = NetVLADDescriptor(NetVLADConfig(train=False, image_size=64, clusters=8, negatives=3))
    assert (d.config.neg_min_hops, NetVLADConfig().negatives) == (3, 10)  # the paper's
    got = d.mine_triplets(db, flat, np.array([0, 1, 2]), desc, qdesc)
    assert [k for k, _, _ in got] == [0, 2]  # place 2 has no view 3 hops away
    (_, pos0, neg0), (_, pos1, neg1) = got
    assert pos0.tolist() == [0, 1] and neg0.tolist() == [7, 9, 8]
    assert pos1.tolist() == [2, 3] and neg1.tolist() == [9, 8, 9]
    d.config = replace(d.config, negatives=6)
    (_, _, neg0), _ = d.mine_triplets(db, flat, np.array([0, 1, 2]), desc, qdesc)
    assert neg0.tolist() == [7, 9, 8, 6, 7, 9]
    d.config = replace(d.config, neg_min_hops=4)
    ((k, _, neg),) = d.mine_triplets(db, flat, np.array([0, 1, 2]), desc, qdesc)
    assert k == 0 and neg.tolist() == [9, 8, 9, 8, 9, 8]  # only place 4 is 4 hops from 0


def test_tied_negatives_are_taken_in_index_order_on_a_large_map():
    """Forty-one views 3 or more hops from the query's place, their similarities 0.2, 0.9, 0.5,
    0.9, … by view id: the hardest ten are the first ten of the 0.9 ties in index order
    (numpy's default sort is not stable past 16 items)."""
    from helpers import make_graph

    from topocli.methods.retrieval import NetVLADConfig, NetVLADDescriptor

    g = make_graph(44, [(i, i + 1) for i in range(43)])
    sim = np.array([[0.2, 0.9, 0.5, 0.9][i % 4] for i in range(44)])
    desc = {"e": np.stack([sim, np.sqrt(1 - sim**2)], axis=1)}
    d = NetVLADDescriptor(NetVLADConfig(train=False, image_size=64, clusters=8))
    ((_, _, neg),) = d.mine_triplets({"e": (g, None)}, [("e", 0, None)], np.array([0]), desc,
                                     np.array([[1.0, 0.0]]))  # fmt: skip
    assert neg.tolist() == [3, 5, 7, 9, 11, 13, 15, 17, 19, 21]


def test_wpca_whitens_with_enough_samples_and_says_why_it_falls_back(monkeypatch, caplog):
    """Patch-NetVLAD's WPCA: the principal axes scaled by 1 / √variance, so the training
    samples' projections have unit variance on every axis. It needs pca_min_ratio samples per
    dimension (2 · 3 = 6 here) and no more dimensions than the descriptors have; either lack
    falls back to no PCA, named in the fit record and the log."""
    import logging

    from topocli.methods.retrieval import NetVLADConfig, NetVLADDescriptor

    rng = np.random.default_rng(3)
    d = NetVLADDescriptor(NetVLADConfig(train=False, image_size=64, clusters=8, pca_dim=3))
    assert d.config.pca_min_ratio == 2.0
    x = (rng.standard_normal((6, 5)) * [3.0, 2.0, 1.0, 0.5, 0.1]).astype(np.float32)
    monkeypatch.setattr(d, "pca_samples", lambda feats: x)
    d._fit_pca(None)
    assert d.pca_info == {"dim": 3, "samples": 6} and d.pca_proj.shape == (5, 3)
    proj = (x - d.pca_mean) @ d.pca_proj
    assert np.allclose(proj.var(axis=0), 1.0, atol=1e-4)
    monkeypatch.setattr(d, "pca_samples", lambda feats: x[:5])
    with caplog.at_level(logging.WARNING, logger="topocli"):
        d._fit_pca(None)
    assert d.pca_proj is None and d.pca_mean is None
    assert d.pca_info == {"dim": 0, "requested": 3, "samples": 5,
                          "fallback": "5 samples < 6 needed for 3 dimensions: no PCA"}  # fmt: skip
    (rec,) = [r for r in caplog.records if "WPCA" in r.getMessage()]
    assert rec.name == "topocli" and rec.levelno == logging.WARNING
    assert rec.getMessage() == f"{d.name}: WPCA to 3 dimensions: 5 samples < 6 needed; using no PCA"
    monkeypatch.setattr(d, "pca_samples", lambda feats: x[:, :2].repeat(4, axis=0))
    d._fit_pca(None)
    assert d.pca_info["fallback"] == (
        "the descriptors have only 2 dimensions for 3 dimensions: no PCA"
    )
    # as many dimensions as the descriptors have: a whitening rotation, not a fallback
    monkeypatch.setattr(d, "pca_samples", lambda feats: x[:, :3].repeat(2, axis=0))
    d._fit_pca(None)
    assert d.pca_info == {"dim": 3, "samples": 12} and d.pca_proj.shape == (3, 3)
    monkeypatch.setattr(d, "pca_samples", lambda feats: x[:5, :3])  # ... but too few samples
    d._fit_pca(None)
    assert d.pca_info["fallback"] == "5 samples < 6 needed for 3 dimensions: no PCA"


def test_the_wpca_is_fitted_with_the_backend_s_seed(monkeypatch):
    """200 × 50 samples to 3 dimensions: scikit-learn's randomized SVD, whose result moves
    with its seed (by up to 0.02 per entry here); the backend's seed is the one used."""
    from topocli.features.pca import PCAProjection
    from topocli.methods.retrieval import NetVLADConfig, NetVLADDescriptor

    x = np.random.default_rng(3).standard_normal((200, 50)).astype(np.float32)
    d = NetVLADDescriptor(NetVLADConfig(train=False, image_size=64, clusters=8, pca_dim=3), seed=7)
    monkeypatch.setattr(d, "pca_samples", lambda feats: x)
    d._fit_pca(None)
    for seed, same in ((7, True), (0, False)):
        pca = PCAProjection.fit(x, 3, seed=seed)
        var = np.maximum(pca.explained_variance_ratio * x.var(axis=0).sum(), 1e-12)
        want = (pca.components.T / np.sqrt(var)[None, :]).astype(np.float32)
        assert np.array_equal(d.pca_proj, want) is same, seed


def test_the_depth_branch_takes_resnet18_weights_summing_the_rgb_stem():
    import warnings

    from topocli_tcgat.model import DepthEncoder

    from topocli.features.backbones import create_backbone

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        state = create_backbone("resnet18").state_dict()
    enc = DepthEncoder()
    enc.load_resnet18(state)
    assert torch.equal(enc.conv1.weight, state["conv1.weight"].sum(dim=1, keepdim=True))
    assert torch.equal(enc.layer3[1].conv2.weight, state["layer3.1.conv2.weight"])
    one = {**state, "conv1.weight": state["conv1.weight"][:, :1] * 2}  # already one channel
    enc.load_resnet18(one)
    assert torch.equal(enc.conv1.weight, one["conv1.weight"])
    partial = {k: v for k, v in state.items() if not k.startswith(("conv1.", "bn1."))}
    n_missing = 1 + sum(1 for k in enc.state_dict() if k.startswith("bn1."))
    with pytest.raises(ValueError) as err:
        DepthEncoder().load_resnet18(partial)
    assert str(err.value) == (
        f"not a ResNet-18 state dict (missing bn1.bias and {n_missing - 1} more)"
    )


def test_csmg_losses_default_to_the_papers_margin_and_pass_the_one_given():
    """CSMG's Eq. (9)–(10): α = 0.1 and β = 0.5 unless given; a margin given to the mix
    reaches both of its terms."""
    from topocli_csmg.model import cosine_triplet_loss, csmg_loss

    g = torch.Generator().manual_seed(0)
    a, pos, negs = (
        torch.randn(3, 4, generator=g),
        torch.randn(3, 2, 4, generator=g),
        torch.randn(3, 5, 4, generator=g),
    )
    b, pos2, negs2 = (
        torch.randn(3, 4, generator=g),
        torch.randn(3, 2, 4, generator=g),
        torch.randn(3, 5, 4, generator=g),
    )
    assert torch.equal(cosine_triplet_loss(a, pos, negs), cosine_triplet_loss(a, pos, negs, 0.1))
    assert torch.allclose(
        csmg_loss((a, pos, negs), (b, pos2, negs2)),
        0.5 * cosine_triplet_loss(a, pos, negs, 0.1)
        + 0.5 * cosine_triplet_loss(b, pos2, negs2, 0.1),
    )
    wide = csmg_loss((a, pos, negs), (b, pos2, negs2), beta=0.25, margin=0.7)
    want = 0.25 * cosine_triplet_loss(a, pos, negs, 0.7) + 0.75 * cosine_triplet_loss(
        b, pos2, negs2, 0.7
    )
    assert torch.allclose(wide, want) and not torch.allclose(
        wide, csmg_loss((a, pos, negs), (b, pos2, negs2), beta=0.25)
    )


def test_the_place_sharing_gcn_operator_by_hand():
    """Places 0–1 joined, two views each; place 2 alone with one view. Â = D̃^{−1/2}(A + I)D̃^{−1/2}
    is 1/2 everywhere between 0 and 1 and 1 on place 2's loop; each view of i receives
    Â[i, z] / |views of z| from every view of z: 1/4 among the four views of 0 and 1, and 1 from
    place 2's single view to itself."""
    from topocli.graph.model import Edge, MacroNode, MicroNode, TopoGraph
    from topocli.methods.layers.graph import gcn_place_operator_scipy

    macros = [
        MacroNode(0, (0.0, 0.0, 0.0), "keyframe", [MicroNode(0, 0, 0.0), MicroNode(1, 0, 3.14)]),
        MacroNode(1, (1.0, 0.0, 0.0), "keyframe", [MicroNode(2, 1, 0.0), MicroNode(3, 1, 3.14)]),
        MacroNode(2, (5.0, 0.0, 0.0), "keyframe", [MicroNode(4, 2, 0.0)]),
    ]
    m = gcn_place_operator_scipy(TopoGraph(macros, [Edge(0, 1, 1.0)]))
    want = np.zeros((5, 5), np.float32)
    want[:4, :4] = 0.25
    want[4, 4] = 1.0
    assert m.shape == (5, 5) and m.dtype == np.float32
    assert np.allclose(m.toarray(), want, rtol=1e-6, atol=0)


def test_wpca_samples_are_every_global_descriptor_then_a_seeded_share_of_each_maps_windows():
    from dataclasses import replace

    from topocli.methods.layers.patches import patch_descriptors_batch
    from topocli.methods.retrieval import NetVLADConfig, NetVLADDescriptor

    cfg = NetVLADConfig(train=False, image_size=64, clusters=4, pca_dim=8, pca_patch=2,
                        pca_samples=23)  # fmt: skip
    d = NetVLADDescriptor(cfg, seed=5)
    c, h, w = d.map_shape
    feats = np.random.default_rng(0).standard_normal((20, c * h * w)).astype(np.float32)
    x = d.pca_samples(feats)
    glob = d.describe(feats)
    assert x.shape == (23, glob.shape[1])
    assert np.array_equal(x[:20], glob)  # every map image's global descriptor first
    # then (23 − 20) // 20 → at least one window per map, in map order, until 23 rows
    windows_of = [
        next(iter(patch_descriptors_batch(d.layer, d._maps(feats[k : k + 1]), (2,))))[0]
        for k in range(20)
    ]

    def of_map(row, k):
        return any(np.allclose(row, p, atol=1e-6) for p in windows_of[k])

    # one window of map 0, one of map 1, one of map 2
    assert [of_map(x[20 + k], k) for k in range(3)] == [True, True, True]
    assert np.array_equal(NetVLADDescriptor(cfg, seed=5).pca_samples(feats), x)  # seeded
    more = NetVLADDescriptor(replace(cfg, pca_samples=20 + 20 * 3), seed=5).pca_samples(feats)
    assert len(more) == 80  # (80 − 20) // 20 = 3 windows of each map, map after map
    for k in range(20):  # every map, past the batches of 16 maps
        rows = more[20 + 3 * k : 23 + 3 * k]
        assert all(of_map(row, k) for row in rows), k
        assert len({r.tobytes() for r in rows}) == 3, k  # drawn without replacement
    # asking for more windows than a map has: each map gives all of its windows once
    n_win = len(windows_of[0])
    every = NetVLADDescriptor(replace(cfg, pca_samples=10**6), seed=5).pca_samples(feats)
    assert len(every) == 20 + 20 * n_win
    # one map: all the budget past its global descriptor goes to its windows
    one = NetVLADDescriptor(replace(cfg, pca_samples=1 + n_win - 1), seed=5).pca_samples(feats[:1])
    assert len(one) == n_win and all(of_map(row, 0) for row in one[1:])


def test_a_netvlad_epoch_reports_the_mean_loss_over_its_triplets(monkeypatch):
    """Five queries in batches of two: the batch losses (stubbed as the batch size, 2, 2, 1)
    weigh by their batch's size, (2·2 + 2·2 + 1·1) / 5 = 1.8; a query without negatives adds
    nothing."""
    from helpers import make_graph

    from topocli.methods import retrieval as nr

    d = nr.NetVLADDescriptor(
        nr.NetVLADConfig(
            train=False, image_size=64, clusters=4, negatives=2, batch_size=2, queries_per_epoch=6
        )  # fmt: skip
    )
    c, h, w = d.map_shape
    g = make_graph(5, [(0, 1), (1, 2), (2, 3), (3, 4)], views=2)
    feats = np.random.default_rng(0).standard_normal((10, c * h * w)).astype(np.float32)
    flat = [("e", m, feats[2 * m]) for m in (0, 1, 3, 4, 0, 2)]  # place 2: no negative
    seen = []

    batches = []

    def stub(qs, ps, ns, margin):
        seen.append((len(qs), ps.shape[1], ns.shape[1], margin))
        batches.append((qs.detach(), ps.detach(), ns.detach()))
        return qs.sum() * 0 + float(len(qs))

    monkeypatch.setattr(nr, "triplet_ranking_loss", stub)
    opt = torch.optim.SGD(d.layer.parameters(), lr=0.0)
    rec = d._epoch({"e": (g, feats)}, flat, np.random.default_rng(1), opt)
    assert sorted(b for b, *_ in seen) == [1, 2, 2] and rec["loss"] == pytest.approx(1.8)
    assert rec["samples"] == 5  # the query of place 2 makes no triplet
    assert all(p == 2 and n == 2 and m == d.config.margin for _, p, n, m in seen)
    # each query's positives are its own place's two views, its negatives views 3 or more hops
    # away (lr 0: the layer is what it was, so every descriptor can be recomputed)
    with torch.no_grad():
        views = d.layer(d._maps(feats))
    hops = g.hop_distances[:, g.macro_of]
    places = []
    for qs, ps, ns in batches:
        for q, p, n in zip(qs, ps, ns, strict=True):
            (m,) = [m for m in range(5) if torch.allclose(q, views[2 * m], atol=1e-6)]
            places.append(m)
            assert torch.allclose(p, views[2 * m : 2 * m + 2], atol=1e-6)
            for row in n:
                (v,) = [v for v in range(10) if torch.allclose(row, views[v], atol=1e-6)]
                assert hops[m, v] >= 3
    assert sorted(places) == [0, 0, 1, 3, 4]
    # one query: the epoch's loss is its batch's
    seen.clear()
    one = d._epoch({"e": (g, feats)}, flat[:1], np.random.default_rng(1), opt)
    assert seen == [(1, 2, 2, d.config.margin)] and one == {"loss": 1.0, "samples": 1}


@pytest.mark.parametrize("name", ["grnn", "goln", "stgln"])
def test_an_untrained_graph_localizer_has_no_checkpoint_to_write(name, tmp_path):
    from topocli.backends import create_backend

    with pytest.raises(BackendError) as e:
        create_backend(name).save(tmp_path / "ck")
    assert e.value.message == f"{name}: not trained (no PCA, no weights): run topocli train first"
    assert not (tmp_path / "ck").exists()


def test_ids_with_a_channel_on_one_row_images_and_integer_scores_refused(tmp_path):
    # images one pixel high: N × 1 × W ids (no channel) are ids, not a channel to drop
    rgb = _rgb(2, 1, 4)
    out = Segmenter(_script(tmp_path, _Ids(), "ids.pt"))(rgb)
    assert out.shape == (2, 1, 4) and np.array_equal(out, rgb[..., 0].astype(np.int64) % 5)

    class IntScores(torch.nn.Module):  # N × 2 × H × W integers: neither scores nor ids
        def forward(self, x):
            return torch.zeros(x.shape[0], 2, x.shape[2], x.shape[3], dtype=torch.long)

    with pytest.raises(BackendError, match=r"returned \(2, 2, 3, 4\) for 2 images of 3 × 4"):
        Segmenter(_script(tmp_path, IntScores(), "int.pt"))(_rgb())


def test_a_map_s_input_size_is_resolved_against_its_first_view(tmp_path):
    """Views of several sizes in one map: the input size follows the first (a 4:3 one here),
    whatever the second is."""
    from helpers import make_graph

    from topocli.core.images import write_rgb
    from topocli.methods.retrieval import NetVLADConfig, NetVLADDescriptor

    g = make_graph(3, [(0, 1), (1, 2)], root=tmp_path)
    write_rgb(g.view_path(0), np.zeros((96, 128, 3), np.uint8))
    write_rgb(g.view_path(1), np.zeros((128, 96, 3), np.uint8))
    d = NetVLADDescriptor(NetVLADConfig(train=False, image_size="long:128", clusters=4))
    d.use_images_of(g.view_path(0))
    assert d.input_hw == (96, 128)
    from topocli_netvlad import NetVLADLocalizer

    loc = NetVLADLocalizer(NetVLADConfig(train=False, image_size="long:128", clusters=4))
    loc.prepare(g)
    assert loc.input_hw == (96, 128)


def _two_paths(views: int = 1) -> list:
    """A batch's two graphs: paths of three and of two places."""
    from helpers import make_graph

    return [make_graph(3, [(0, 1), (1, 2)], views=views), make_graph(2, [(0, 1)], views=views)]


@pytest.mark.parametrize("dtype", [torch.float64, torch.bfloat16])
def test_the_per_graph_log_softmax_keeps_the_logits_dtype_and_normalises_each_graph(dtype):
    """GOLN's and ST-GLN's output: a log-softmax over each graph's nodes, in the logits' own
    dtype (bf16 under mixed precision; float64 here by hand)."""
    from helpers import log_softmax_per_graph

    from topocli.methods.layers.graph import GraphBatch

    batch = GraphBatch.of(_two_paths(), ops=("adj",))
    logits = torch.linspace(-3.0, 4.0, batch.n_nodes, dtype=torch.float64) ** 2
    got = batch.log_softmax(logits.to(dtype))
    assert got.dtype == dtype
    seg = batch.segment.numpy()
    want = log_softmax_per_graph(logits.to(dtype).double().numpy(), seg)
    tol = 1e-12 if dtype == torch.float64 else 0.1
    np.testing.assert_allclose(got.double().numpy(), want, atol=tol)
    for g in range(batch.n_graphs):
        assert float(got[batch.segment == g].double().exp().sum()) == pytest.approx(1.0, abs=tol)


def test_the_per_graph_log_softmax_is_shifted_by_each_graphs_largest_logit():
    """exp() of float32 logits near 100 overflows: each graph's logits are shifted by their
    maximum first, so large logits give the same log-probabilities as small ones."""
    from topocli.methods.layers.graph import GraphBatch

    batch = GraphBatch.of(_two_paths(), ops=("adj",))
    small = torch.tensor([0.0, 1.0, 2.0, 0.5, -0.5])
    big = batch.log_softmax(small + 100.0 * (batch.segment + 1))  # +100 and +200 per graph
    assert torch.isfinite(big).all()
    assert torch.allclose(big, batch.log_softmax(small), atol=1e-5)


def test_a_batch_moved_to_another_device_keeps_every_operator_in_its_place():
    """``GraphBatch.to`` (a device index counts as another device): each operator, the node
    positions and headings moved as they are, a fresh memo; the same device returns itself."""
    from topocli.methods.layers.graph import GraphBatch

    batch = GraphBatch.of(_two_paths(views=2), ops=("mean", "gcn", "adj", "cheb"))
    batch.memo["x"] = 1
    assert batch.to("cpu") is batch
    moved = batch.to("cpu:0")
    assert moved is not batch and moved.memo == {}
    for name in ("mean_op", "gcn_op", "adj_op", "cheb_op"):
        a, b = getattr(batch, name), getattr(moved, name)
        assert torch.equal(a.to_dense(), b.to_dense()), name
    for name in ("segment", "position", "yaw"):
        assert torch.equal(getattr(batch, name), getattr(moved, name)), name
    assert np.array_equal(moved.offsets, batch.offsets)
    assert np.array_equal(moved.macro_of, batch.macro_of)
    # the operators differ from one another, so a field out of place would show
    assert not torch.equal(batch.mean_op.to_dense(), batch.gcn_op.to_dense())


def test_netvlad_settings_take_their_smallest_values():
    from topocli.methods.retrieval import NetVLADConfig

    NetVLADConfig(clusters=2, pca_patch=1, pca_dim=0)  # the smallest allowed
    with pytest.raises(ValueError, match="clusters must be >= 2"):
        NetVLADConfig(clusters=1)
    with pytest.raises(ValueError, match="pca_patch >= 1"):
        NetVLADConfig(pca_patch=0)
