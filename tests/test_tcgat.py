"""The TC-GAT paper's blocks ("Enhancing Visual Place Recognition with Multi-modal Features and
Time-constrained Graph Attention Aggregation"): the noise filter module, deformable
cross-attention, the shared fusion block and time-constrained graph attention."""

import math

import numpy as np
import pytest
import torch
from helpers import assert_checkpoint_reproduces, assert_history_matters, clear_depth, spy_calls
from topocli_tcgat.model import DeformableCrossAttention, NoiseFilter, SharedFusionBlock, tc_gat
from torch.nn import functional as F


def test_noise_filter_weights_lie_in_0_1_and_scale_the_depth_features():
    torch.manual_seed(0)
    nfm = NoiseFilter()
    fd = torch.randn(2, 16, 9, 11) * 5
    w = nfm.weights(fd)
    assert w.shape == (2, 1, 9, 11) and (w > 0).all() and (w < 1).all()
    assert torch.allclose(nfm(fd), w * fd)
    assert nfm.conv.kernel_size == (7, 7)
    # Eq. (1) by hand, with a 7 × 7 kernel whose centre taps alone are set: 1 on
    # max − min, −2 on mean − min, bias 0.5. Channels (3, −1, 1) at one pixel: max − min = 4,
    # mean − min = 2, σ(4 − 4 + 0.5) = 0.6225; channels (0, 0, 6): σ(6 − 4 + 0.5) = 0.9241.
    with torch.no_grad():
        nfm.conv.weight.zero_()
        nfm.conv.weight[0, 0, 3, 3] = 1.0
        nfm.conv.weight[0, 1, 3, 3] = -2.0
        nfm.conv.bias.fill_(0.5)
        x = torch.tensor([[3.0, 0.0], [-1.0, 0.0], [1.0, 6.0]]).reshape(1, 3, 1, 2)
        got = nfm(x).numpy()[0, :, 0]
    s1, s2 = 1 / (1 + math.exp(-0.5)), 1 / (1 + math.exp(-2.5))
    assert s1 == pytest.approx(0.6225, abs=1e-4) and s2 == pytest.approx(0.9241, abs=1e-4)
    assert got == pytest.approx(np.array([[3 * s1, 0.0], [-s1, 0.0], [s1, 6 * s2]]), abs=1e-6)


def test_deformable_sampling_at_zero_offsets_is_plain_grid_sampling():
    torch.manual_seed(1)
    att = DeformableCrossAttention(dim=32, heads=4, ratio=4)
    with torch.no_grad():
        att.offset[2].weight.zero_()
        att.offset[2].bias.zero_()
    zr, zd = torch.randn(2, 50, 32), torch.randn(2, 50, 32)
    assert torch.count_nonzero(att.offsets(att.q(zr))) == 0
    ref = att.reference_points(50)
    assert len(ref) == 13 and -1 < float(ref[0]) < float(ref[-1]) < 1
    sampled = att.sample(zd, ref[None].expand(2, -1))
    plain = F.interpolate(zd.transpose(1, 2), size=13, mode="linear", align_corners=False)
    assert torch.allclose(sampled, plain.transpose(1, 2), atol=1e-5)
    one = DeformableCrossAttention(dim=32, heads=4, ratio=1)
    assert torch.allclose(
        one.sample(zd, one.reference_points(50)[None].expand(2, -1)), zd, atol=1e-5
    )
    # Eq. (3): sigmoid attention over the sampled keys, m heads of d = C' / m
    z = att(zr, zd)
    assert z.shape == zr.shape
    # the offsets move the samples: a non-zero offset network changes what is read
    with torch.no_grad():
        att.offset[2].bias.fill_(3.0)
    moved = att.sample(zd, (ref[None] + att.offsets(att.q(zr))).clamp(-1, 1))
    assert not torch.allclose(moved, sampled)


def test_shared_fusion_block_keeps_each_levels_shape_and_reads_the_depth():
    torch.manual_seed(2)
    block = SharedFusionBlock(
        level_channels=(16, 32),
        level_tokens=(64, 16),
        patch=(2, 2),
        dim=32,
        heads=4,
        ratio=2,
        depth_channels=(8, 24),  # the depth branch (ResNet-18) has its own widths
    )
    fr1, fd1 = torch.randn(1, 16, 16, 16), torch.randn(1, 8, 16, 16, requires_grad=True)
    fr2, fd2 = torch.randn(1, 32, 8, 8), torch.randn(1, 24, 8, 8)
    out1 = block(0, fr1, fd1)
    assert out1.shape == fr1.shape and block(1, fr2, fd2).shape == fr2.shape
    out1.sum().backward()
    assert fd1.grad is not None and fd1.grad.abs().sum() > 0  # the depth reaches the fusion
    shared = {
        n for n, _ in block.named_parameters() if not n.startswith(("embed", "unembed", "pos"))
    }
    assert {"cross.q.weight", "mhsa.in_proj_weight", "mlp.0.weight"} <= shared


def test_tc_gat_is_the_identity_at_theta_zero_and_time_uniform_gat_for_equal_gaps():
    torch.manual_seed(3)
    v = torch.randn(5, 8)
    t = torch.tensor([0.0, 1.0, 2.5, 3.0, 7.0])
    assert torch.equal(tc_gat(v, t, theta=0.0), v)
    # equal time gaps leave the plain GAT of Eq. (6) without 1 / t_ij, written here with numpy
    vn = v.numpy().astype(np.float64)
    w = np.exp(-((vn[:, None] - vn[None]) ** 2).sum(-1) / 20.0) * (1 - np.eye(5))
    gat = 0.2 * vn + 0.8 * (w / w.sum(1, keepdims=True)) @ vn
    equal = torch.ones(5, 5) - torch.eye(5)
    assert tc_gat(v, None, gaps=equal).numpy() == pytest.approx(gat, abs=1e-5)
    assert tc_gat(v, t, use_time=False).numpy() == pytest.approx(gat, abs=1e-5)
    assert not np.allclose(tc_gat(v, t).numpy(), gat, atol=1e-3)  # unequal gaps do count
    # by hand, three nodes: α_0k ∝ exp(−e_0k² / η) / t_0k over k = 1, 2
    v3, t3 = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]]), torch.tensor([0.0, 1.0, 3.0])
    w1 = math.exp(-1.0 / 20) / (1 / 4)
    w2 = math.exp(-4.0 / 20) / (3 / 4)
    a1, a2 = w1 / (w1 + w2), w2 / (w1 + w2)
    expect = 0.2 * v3[0] + 0.8 * (a1 * v3[1] + a2 * v3[2])
    assert torch.allclose(tc_gat(v3, t3)[0], expect, atol=1e-6)
    # the time term: of two equally similar neighbours, the nearer in time weighs more
    va = torch.tensor([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0]])
    out = tc_gat(va, torch.tensor([0.0, 1.0, 10.0]), theta=1.0)
    assert out[0, 0] > 0.5  # pulled towards node 1 (1 s away), not node 2 (10 s)
    assert tc_gat(va, torch.tensor([0.0, 1.0, 10.0]), theta=1.0, use_time=False)[
        0, 0
    ] == pytest.approx(0.0)
    assert torch.equal(tc_gat(v[:1], t[:1]), v[:1])


def test_triplet_ranking_loss_matches_a_hand_computation():
    """NetVLAD's ranking loss, which TC-GAT trains with: Σ_j l(min_i d(q, p_i) + m − d(q, n_j)),
    d the squared L2 distance, l(x) = max(x, 0), averaged over the batch; m = 0.1. Query (0, 0),
    positives (1, 0), (0, 2): d = 1; negatives (1, 1), (3, 0): l(1.1 − 2) + l(1.1 − 9) = 0,
    negative (0.5, 0.5): l(1.1 − 0.5) = 0.6. Second query (1, 1), positive (1, 1): 0;
    negatives (1, 1.2), (4, 4), (9, 9): l(0.1 − 0.04) = 0.06, 0, 0. Mean (0.6 + 0.06) / 2 =
    0.33."""
    from topocli.methods.layers.netvlad import triplet_ranking_loss

    q = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    pos = torch.tensor([[[1.0, 0.0], [0.0, 2.0]], [[1.0, 1.0], [1.0, 1.0]]])
    negs = torch.tensor([[[1.0, 1.0], [3.0, 0.0], [0.5, 0.5]], [[1.0, 1.2], [4.0, 4.0], [9, 9]]])
    assert triplet_ranking_loss(q, pos, negs, 0.1).item() == pytest.approx(0.33, abs=1e-6)


def test_a_few_adam_steps_on_a_tiny_batch_lower_the_fusion_training_loss(one_thread):
    """The shared fusion block and NetVLAD trained with the ranking loss on four tiny RGB / depth
    pairs (positives: the same depth, RGB with unit noise; negatives: the other pairs): 15 Adam
    steps at 1e-2 at least halve the loss."""
    from topocli.methods.layers.netvlad import NetVLAD, triplet_ranking_loss

    torch.manual_seed(0)
    block = SharedFusionBlock((4,), (4,), (1,), dim=8, heads=2, ratio=2)
    vlad = NetVLAD(2, 4, alpha=1.0)
    rgb, depth = torch.randn(4, 4, 2, 2), torch.randn(4, 4, 2, 2)
    rgb_p = rgb + torch.randn(4, 4, 2, 2)  # the positive: the same depth, noisy RGB
    others = torch.tensor([[j for j in range(4) if j != i] for i in range(4)])

    def loss() -> torch.Tensor:
        d = vlad(block(0, torch.cat([rgb, rgb_p]), torch.cat([depth, depth])))
        return triplet_ranking_loss(d[:4], d[4:, None], d[:4][others], 0.1)

    opt = torch.optim.Adam([*block.parameters(), *vlad.parameters()], lr=1e-2)
    first = loss().item()
    for _ in range(15):
        opt.zero_grad()
        loss().backward()
        opt.step()
    with torch.no_grad():
        last = loss().item()
    assert first > 0.1 and last < 0.5 * first, (first, last)


# -- the dual-branch network and the backend ------------------------------------------------
FAST = {
    "image_size": 32,  # the tiny renders' own size
    "pca_dim": 16,
    "pca_samples": 200,
    "epochs": 2,
    "envs_per_epoch": 2,
    "queries_per_epoch": 24,
    "clusters": 8,
    "dim": 32,
    "batch_size": 6,
    "window": 3,
}


def test_depth_encoder_is_a_truncated_resnet18_on_one_channel():
    from topocli_tcgat.model import DepthEncoder

    from topocli.features.backbones import ResNet

    torch.manual_seed(4)
    enc = DepthEncoder()
    levels = enc(torch.rand(2, 1, 64, 64))
    assert [tuple(x.shape[1:]) for x in levels] == [
        (64, 32, 32),
        (64, 16, 16),
        (128, 8, 8),
        (256, 4, 4),
    ]  # output strides 2, 4, 8, 16: the RGB levels' grids
    ref = ResNet(18)  # torchvision key names: its checkpoint loads, stem summed to one channel
    enc.load_resnet18(ref.state_dict())
    assert torch.allclose(enc.conv1.weight, ref.conv1.weight.sum(dim=1, keepdim=True))
    assert torch.equal(enc.layer3[1].conv2.weight, ref.layer3[1].conv2.weight)
    with pytest.raises(ValueError, match="not a ResNet-18"):
        enc.load_resnet18({"conv1.weight": ref.conv1.weight})


def test_frozen_rgb_levels_compose_to_the_backbone_and_the_fusion_starts_as_rgb_only():
    from topocli_tcgat.model import TCGATNet

    from topocli.features.backbones import create_backbone

    levels = ("block0", "block2", "block4", "block10")
    x, d = torch.randn(2, 3, 64, 64), torch.rand(2, 1, 64, 64)
    ref = create_backbone("efficientnet-lite0").forward_stages(x, ["block10"])["block10"]
    torch.manual_seed(5)
    rgb = TCGATNet(create_backbone("efficientnet-lite0"), levels, (64, 64), "none", 8)
    nets = {}
    for fusion in ("add", "nfm", "sffm"):
        torch.manual_seed(5)
        nets[fusion] = TCGATNet(create_backbone("efficientnet-lite0"), levels, (64, 64), fusion, 8)
        nets[fusion].netvlad.load_state_dict(rgb.netvlad.state_dict())
    with torch.no_grad():
        assert torch.allclose(rgb.local_features(x, None), ref, atol=1e-4)  # BN folded
        assert rgb.level_shapes == [(16, 32, 32), (24, 16, 16), (40, 8, 8), (112, 4, 4)]
        for fusion, net in nets.items():  # zeroed depth paths: F_fusion = F_R at the start
            net.eval()
            assert torch.allclose(net(x, d), rgb(x, None), atol=1e-5), fusion
    net = nets["sffm"]
    assert net.sffm.patch == (8, 4, 2, 1)  # every level embedded on the last level's grid
    assert not any(p.requires_grad for p in net.rgb.parameters())
    trainable = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.Adam(trainable, lr=1e-2)
    net.train()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    for _ in range(2):
        opt.zero_grad()
        v = net(x, d)
        (v[0] @ v[1]).backward()  # pull the two descriptors together
        opt.step()
    after = net.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before if k.startswith("rgb."))
    assert not torch.equal(before["sffm.unembed.0.weight"], after["sffm.unembed.0.weight"])
    with torch.no_grad():
        net.eval()
        assert not torch.allclose(net(x, d), rgb(x, None), atol=1e-4)  # depth now counts
        d2 = torch.rand(2, 1, 64, 64)
        assert not torch.allclose(net(x, d), net(x, d2), atol=1e-5)


@pytest.fixture(scope="module")
def trained_tcgat(tiny_dataset_master, tmp_path_factory):
    from topocli.backends import create_backend
    from topocli.data.native import load_dataset

    ds = load_dataset(tiny_dataset_master)  # tcgat writes no feature cache into the dataset
    b = create_backend("tcgat", params={"tcgat": FAST}, seed=0)
    report = b.fit(ds)
    out = tmp_path_factory.mktemp("tcgat") / "ck"
    b.save(out)
    return ds, b, report, out


def test_tcgat_trains_deterministically_and_its_checkpoint_predicts_the_same(trained_tcgat):
    from topocli.backends import create_backend

    ds, b, report, out = trained_tcgat
    losses = [h["loss"] for h in report.history]
    # NetVLAD's ranking loss on unit descriptors: each of the M hinges lies in [0, 4 + margin]
    bound = b.config.negatives * (4.0 + b.config.margin)
    assert len(losses) == 2 and all(0.0 < x < bound for x in losses), losses
    assert report.history[0]["samples"] > 0
    again = create_backend("tcgat", params={"tcgat": FAST}, seed=0)
    assert [h["loss"] for h in again.fit(ds).history] == losses  # seeded
    info = b.train_info
    assert info["pca"]["dim"] == 16 and info["descriptor_dim"] == 8 * 112
    assert info["schedule"]["paper"].startswith("SGD momentum 0.9")
    assert b.state_dict()["pca.components"].shape == (16, 8 * 112)
    assert not any(k.startswith("net.rgb.") for k in b.state_dict())  # the frozen backbone
    assert_checkpoint_reproduces(b, ds, out.parent / "again")


def test_tc_gat_refines_each_query_over_the_frames_before_it(trained_tcgat):
    from topocli.backends import create_backend

    ds, b, _, out = trained_tcgat
    assert_history_matters(b, ds, temporal=True)
    for variant in ("sffm", "gat"):  # inference variants of the same training
        other = create_backend(f"tcgat:{variant}", checkpoint=out)
        assert_history_matters(other, ds, temporal=variant == "gat")
    # step 3 by hand: the PCA'd descriptors of frames 1-3 (window 3), Eq. (5)-(7) on them
    seq = ds.sequences(["test"])[0]
    b.prepare(ds.environments[seq.env_id].graph)
    frames = list(seq.frames(b.modalities))[:4]
    b.reset()
    got = [b.step(f).scores for f in frames][-1]
    v = b.describe_frames(frames[1:4]).astype(np.float64)
    t = np.array([f.t for f in frames[1:4]], dtype=np.float64)
    gap = np.abs(t[-1] - t[:-1])  # the last node's time gaps to the two frames before it
    w = np.exp(-((v[:-1] - v[-1]) ** 2).sum(-1) / 20.0) / (gap / gap.sum())
    q = 0.2 * v[-1] + 0.8 * (w / w.sum()) @ v[:-1]
    assert np.allclose(got, b.db @ q, atol=1e-5)


def _strip_depth(root):
    """The dataset without depth: frames.csv depth columns emptied, graph views without it."""
    import json

    for p in root.glob("envs/*/sequences/*/frames.csv"):
        clear_depth(p)
    for p in root.glob("envs/*/graph/graph.json"):
        doc = json.loads(p.read_text())
        for m in doc["macro_nodes"]:
            for v in m.get("views", []):
                v.pop("depth", None)
        p.write_text(json.dumps(doc))


class _MeanDepth(torch.nn.Module):
    """A stand-in monocular depth network: 1 + 4 × the mean intensity, in metres."""

    def forward(self, x):
        return 1.0 + 4.0 * x.mean(dim=1, keepdim=True)


def test_tcgat_refuses_data_without_depth_unless_a_depth_model_gives_it(
    trained_tcgat, tiny_dataset, cli, tmp_path
):
    _, _, _, ck = trained_tcgat
    _strip_depth(tiny_dataset)
    r = cli("localize", "--backend", "tcgat", "--checkpoint", ck, tiny_dataset, "--set", "test",
            "--out", tmp_path / "p")  # fmt: skip
    assert r.code == 2 and "backend 'tcgat' needs depth, which dataset" in r.err
    assert len(r.err.strip().splitlines()) <= 2 and "Traceback" not in r.err
    r = cli("train", "--backend", "tcgat", tiny_dataset, "--out", tmp_path / "ck")
    assert r.code == 2 and "has no depth image" in r.err and "Traceback" not in r.err
    assert not (tmp_path / "ck").exists()
    model = tmp_path / "depth.pt2"  # a torch.export program with a dynamic batch size
    batch = torch.export.Dim("n", min=1)
    torch.export.save(
        torch.export.export(
            _MeanDepth(), (torch.rand(2, 3, 32, 32),), dynamic_shapes=({0: batch},)
        ),
        str(model),
    )
    r = cli("localize", "--backend", "tcgat", "--checkpoint", ck, tiny_dataset, "--set", "test",
            "--depth-model", model, "--out", tmp_path / "p")  # fmt: skip
    assert r.code == 0, r
    assert (tmp_path / "p" / "predictions.csv").is_file()
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")
    r = cli("localize", "--backend", "tcgat", "--checkpoint", ck, tiny_dataset, "--set", "test",
            "--depth-model", bad, "--out", tmp_path / "q")  # fmt: skip
    assert r.code == 2 and f"{bad}: not a TorchScript depth model" in r.err
    r = cli("localize", "--backend", "tcgat", "--checkpoint", ck, tiny_dataset, "--set", "test",
            "--depth-model", bad.with_suffix(".pt2"), "--out", tmp_path / "q")  # fmt: skip
    assert r.code == 2 and "depth model file not found" in r.err
    r = cli("localize", "--backend", "sad", tiny_dataset, "--depth-model", model,
            "--out", tmp_path / "r")  # fmt: skip
    assert r.code == 2 and "--depth-model: none of sad reads a depth model" in r.err
    # the RGB-only row of Table IV needs no depth at all
    r = cli("train", "--backend", "tcgat:rgb", tiny_dataset, "--out", tmp_path / "rgb",
            *[f"--set={k}={v}" for k, v in FAST.items()])  # fmt: skip
    assert r.code == 0, r


def test_a_map_without_depth_is_refused_naming_its_graph(trained_tcgat, tiny_dataset):
    """The library path (the CLI refuses such a dataset earlier): a map whose views lack
    depth is one error naming the graph."""
    from topocli.core.errors import BackendError
    from topocli.data.native import load_dataset

    _, b, _, _ = trained_tcgat
    _strip_depth(tiny_dataset)
    graph = next(iter(load_dataset(tiny_dataset).environments.values())).graph
    with pytest.raises(BackendError) as err:
        b.prepare(graph)
    assert str(err.value) == (
        f"tcgat: {graph.source}: its views have no depth; give a dataset with depth or "
        "--depth-model FILE"
    )


def test_a_depth_grid_of_another_size_is_resized_bilinearly_to_the_rgb_grid():
    """VGG16's pooling floors odd sizes where the depth branch's strided convolutions round up
    (40² at stride 16: 2 × 2 against 3 × 3): the late addition reads F_D⁴ resized bilinearly
    onto F_R⁴'s grid, and the per-level fusion runs on such a pair too."""
    from topocli_tcgat.model import TCGATNet

    from topocli.features.backbones import create_backbone

    levels = ("conv2", "conv3", "conv4", "conv5_3")
    x, d = torch.randn(1, 3, 40, 40), torch.rand(1, 1, 40, 40)
    torch.manual_seed(0)
    net = TCGATNet(create_backbone("vgg16"), levels, (40, 40), "add", 8).eval()
    torch.nn.init.normal_(net.late.weight)
    with torch.no_grad():
        fr = net.rgb.segment(3, net.rgb.segment(2, net.rgb.segment(1, net.rgb.segment(0, x))))
        fd = net.depth(d)[-1]
        assert fr.shape[2:] == (2, 2) and fd.shape[2:] == (3, 3)
        want = fr + net.late(F.interpolate(fd, size=(2, 2), mode="bilinear"))
        assert torch.allclose(net.local_features(x, d), want, atol=1e-5)
        sffm = TCGATNet(create_backbone("vgg16"), levels, (40, 40), "sffm", 8).eval()
        assert sffm.local_features(x, d).shape == fr.shape


def test_an_epoch_mines_distinct_environments_drawn_by_its_generator():
    from topocli_tcgat.localizer import epoch_environments

    assert epoch_environments(np.random.default_rng(0), 10, 10) == list(range(10))
    assert epoch_environments(np.random.default_rng(0), 4, 99) == [0, 1, 2, 3]  # all of fewer
    draws = [epoch_environments(np.random.default_rng(seed), 10, 3) for seed in range(20)]
    assert all(len(set(d)) == 3 and d == sorted(d) and set(d) <= set(range(10)) for d in draws)
    assert draws[0] == epoch_environments(np.random.default_rng(0), 10, 3)  # seeded
    assert len({tuple(d) for d in draws}) > 10  # and drawn, not fixed


def test_the_clusters_start_from_each_sampled_map_view_described_once(tiny_dataset, monkeypatch):
    """NetVLAD's initial clusters: the sampled map views go through the network once each, in
    batches of at most 32, and k-means reads their local features."""
    from topocli_tcgat.model import TCGATNet

    from topocli.backends import create_backend
    from topocli.data.native import load_dataset

    ds = load_dataset(tiny_dataset)
    envs = sorted(ds.environments)[:2]
    graphs = {e: ds.environments[e].graph for e in envs}
    views = sum(g.n_micro for g in graphs.values())
    b = create_backend("tcgat", params={"tcgat": FAST}, seed=0)
    sizes = spy_calls(monkeypatch, TCGATNet, "local_features", lambda _, rgb, d: len(rgb))
    b._init_clusters(graphs, envs, np.random.default_rng(0))
    assert views > 32 and sum(sizes) == views and max(sizes) == 32
    assert b.net.netvlad.centroids.shape[0] == FAST["clusters"]


def test_bench_reports_tcgat_latency_memory_and_throughput():
    from topocli.eval.bench import bench_backend

    res = bench_backend("tcgat", [4], repeats=1, frames=4, image_size=32)
    size = res["sizes"][0]
    assert {"extract", "aggregate", "localize"} <= set(size["step_ms"])
    mem = size["memory_bytes"]
    assert mem["activations_per_frame"] > 1e6 and mem["map_descriptors"] == 16 * 64 * 112 * 4
    assert mem["window"] == 4 * 64 * 112 * 4  # the default window of 5 frames holds 4 here
    assert size["descriptors"]["images_per_s"] > 0 and size["descriptors"]["input_hw"] == [224, 224]


def test_bench_runs_a_trained_backend_beside_its_baseline(trained_tcgat, cli):
    import json

    _, b, _, ck = trained_tcgat
    r = cli("bench", "--backend", "tcgat,sad", "--checkpoint", f"tcgat={ck}", "--nodes", "4",
            "--repeats", "1", "--frames", "2", "--format", "json")  # fmt: skip
    assert r.code == 0, r
    tc, sad = json.loads(r.out)["results"]
    assert tc["backend"] == "tcgat" and sad["backend"] == "sad"
    # the trained network: the PCA'd 16-d descriptors of the checkpoint, at its 32² input
    assert tc["sizes"][0]["memory_bytes"]["map_descriptors"] == 16 * 16 * 4
    assert tc["sizes"][0]["descriptors"]["input_hw"] == [32, 32]
    r = cli("bench", "--backend", "sad", "--checkpoint", "a", "--checkpoint", "b")
    assert r.code == 2 and "one DIR for every backend" in r.err


def test_two_frames_each_take_theta_of_the_other():
    """Eq. (5)-(7) with n = 2: each node's only neighbour gets α = 1, so v̄_0 = (1 − θ) v_0 + θ v_1
    and v̄_1 = (1 − θ) v_1 + θ v_0 whatever the distance and time labels."""
    from topocli_tcgat.model import tc_gat

    v = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    out = tc_gat(v, torch.tensor([0.0, 1.0]), theta=0.8)
    assert torch.allclose(out, torch.tensor([[0.2, 0.8], [0.8, 0.2]]), atol=1e-6)


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"depth_max": 0.0}, "depth_max must be > 0"),
        # its levels' shapes need one input size: the images' own (None) is refused too
        (
            {"image_size": "long:320"},
            r"image_size: tcgat takes a fixed input size \(N or 'HxW'\)\)$",
        ),
        ({"image_size": None}, r"image_size: tcgat takes a fixed input size \(N or 'HxW'\)\)$"),
    ],
)
def test_a_bad_tcgat_setting_is_one_line_naming_it(bad, message):
    from topocli.backends import create_backend
    from topocli.core.errors import BackendError

    with pytest.raises(BackendError, match=message):
        create_backend("tcgat", params={"tcgat": bad})


def test_named_levels_are_the_stages_the_backbone_is_cut_at():
    from topocli_tcgat.config import DEFAULT_LEVELS

    from topocli.backends import create_backend

    names = DEFAULT_LEVELS["efficientnet-lite0"]
    named = create_backend("tcgat", params={"tcgat": {"levels": ",".join(names)}})
    default = create_backend("tcgat")
    assert named.net.rgb.levels == default.net.rgb.levels == tuple(names)


@pytest.mark.parametrize("optimizer", ["sgd", "adam"])
def test_tcgat_trains_with_the_optimiser_it_names_and_its_weight_decay(
    trained_tcgat, monkeypatch, optimizer
):
    """The chosen optimiser is the one stepped, once a batch, with the configured weight decay;
    the training record counts the environments it trained on."""
    from helpers import spy_calls

    from topocli.backends import create_backend

    ds = trained_tcgat[0]
    cls = torch.optim.SGD if optimizer == "sgd" else torch.optim.Adam
    made = spy_calls(monkeypatch, cls, "__init__", lambda self, params, **kw: kw)
    steps = spy_calls(monkeypatch, cls, "step", lambda self, *a, **kw: 1)
    b = create_backend("tcgat", params={"tcgat": {**FAST, "epochs": 1, "optimizer": optimizer}})
    report = b.fit(ds)
    assert len(made) == 1 and made[0]["weight_decay"] == b.config.weight_decay == 0.001
    # one step a batch: the epoch's samples in batches of batch_size, none seen twice
    assert len(steps) == -(-report.history[0]["samples"] // FAST["batch_size"]) > 1
    envs = {s.env_id for s in ds.sequences(["train"])}
    assert b.train_info["environments"] == len(envs)


class _Channels(torch.nn.Module):
    """A stand-in depth network returning ``c`` channels of 2 m (or N × H × W for c = 0)."""

    def __init__(self, c: int):
        super().__init__()
        self.c = c

    def forward(self, x):
        d = 2.0 + 0.0 * x[:, :1]
        return d[:, 0] if self.c == 0 else d.repeat(1, self.c, 1, 1)


def _exported(module: torch.nn.Module, path):
    torch.export.save(torch.export.export(module, (torch.rand(3, 3, 8, 10),)), str(path))
    return path


def test_a_depth_model_gives_one_channel_of_metres_and_any_other_output_is_named(tmp_path):
    from topocli_tcgat.depth import DepthModel

    from topocli.core.errors import BackendError

    rgb = np.zeros((3, 8, 10, 3), np.uint8)
    for c in (1, 0):  # N × 1 × H × W, and N × H × W as it is
        path = _exported(_Channels(c), tmp_path / f"d{c}.pt2")
        out = DepthModel(path)(rgb)
        assert out.shape == (3, 8, 10) and out.dtype == np.float32 and np.all(out == 2.0)
    path = _exported(_Channels(2), tmp_path / "d2.pt2")
    with pytest.raises(BackendError) as e:
        DepthModel(path)(rgb)
    assert str(e.value) == (
        f"{path}: the depth model returned (3, 2, 8, 10) for 3 images of 8 × 10; expected "
        "N × 1 × H × W metres"
    )


def test_a_checkpoint_lacking_a_trained_weight_is_refused_by_its_name(trained_tcgat):
    from topocli.backends import create_backend
    from topocli.core.errors import BackendError

    _, b, _, _ = trained_tcgat
    state = b.state_dict()
    first = sorted(k for k in state if k.startswith("net."))[0]
    fresh = create_backend("tcgat", params={"tcgat": FAST}, seed=0)
    with pytest.raises(BackendError) as e:
        fresh.load_state_dict({k: v for k, v in state.items() if k != first})
    assert str(e.value) == f"tcgat: the checkpoint lacks {first.removeprefix('net.')}"
    fresh.load_state_dict(state)  # the whole state loads
    assert fresh.initialised


def test_the_rate_decays_after_its_epoch_and_queries_without_negatives_are_skipped(
    tiny_dataset_master,
):
    """StepLR by ``lr_decay_at`` of the epochs (recorded as the schedule); a query with no view
    ``neg_min_hops`` away has no triplet (here every query: the training says so)."""
    from topocli.backends import create_backend
    from topocli.core.errors import BackendError
    from topocli.data.native import load_dataset

    ds = load_dataset(tiny_dataset_master)
    b = create_backend("tcgat", params={"tcgat": {**FAST, "lr_decay_at": 0.5}}, seed=0)
    report = b.fit(ds)
    lr, gamma = b.config.lr, b.config.lr_gamma
    assert [h["lr"] for h in report.history] == pytest.approx([lr, lr * gamma])
    assert b.train_info["schedule"]["decay"] == f"x{gamma} after epoch 1"
    assert all(h["samples"] > 0 for h in report.history)
    far = create_backend("tcgat", params={"tcgat": {**FAST, "neg_min_hops": 10_000}}, seed=0)
    with pytest.raises(BackendError) as e:
        far.fit(ds)
    assert str(e.value) == (
        "tcgat: no training query has both a view of its place and one 10000 or more hops away "
        "(neg_min_hops) in this epoch's maps"
    )


def test_frames_are_resized_to_height_by_width():
    from topocli.backends import create_backend

    b = create_backend("tcgat", params={"tcgat": {**FAST, "image_size": "32x48"}})
    img = np.zeros((20, 20, 3), np.uint8)
    assert b._rgb(img).shape == (32, 48, 3)
    big = np.zeros((64, 96, 3), np.uint8)
    assert b._rgb(big).shape == (32, 48, 3)


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ({"levels": "block2,block4"}, "levels must name four stages, comma-separated"),
        ({"backbone": "resnet18"}, "levels: no default for backbone resnet18; name four stages"),
        ({"aggregation": "max"}, "aggregation must be one of tcgat, gat, none"),
        ({"optimizer": "rmsprop"}, "optimizer must be one of adam, sgd"),
    ],
)
def test_settings_it_cannot_take_are_named(bad, message):
    from topocli_tcgat.config import TCGATConfig

    with pytest.raises(ValueError) as e:
        TCGATConfig(**bad)
    assert str(e.value) == message
