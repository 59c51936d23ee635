"""CSMG's blocks ("A Scene Graph Encoding and Matching Network for UAV Visual Localization"):
the non-local block, the cluster-similarity-masking
encoder and its node sorting, the cosine triplet loss, and the model size of Table III."""

import time

import cv2
import numpy as np
import pytest
import torch
from topocli_csmg.model import CSMGEncoder, CSMGNet, cosine_triplet_loss, count_flops, csmg_loss
from topocli_csmg.nonlocal_block import NonLocalBlock
from torch.nn import functional as F


def _conv1x1(conv) -> tuple[np.ndarray, np.ndarray]:
    """A 1 × 1 convolution's (out × in) matrix and bias, as numpy."""
    return conv.weight.detach().numpy()[:, :, 0, 0], conv.bias.detach().numpy()


def test_nonlocal_block_keeps_the_shape_and_starts_as_the_identity():
    torch.manual_seed(0)
    block = NonLocalBlock(16).eval()
    x = torch.randn(2, 16, 7, 9)
    assert block(x).shape == x.shape
    assert torch.equal(block(x), x)  # W_z's batch norm starts at zero: z = x
    a = block.attention(x)
    assert a.shape == (2, 63, 4 * 5)  # keys on the 2 × 2 max-pooled grid (odd sides kept)
    assert torch.allclose(a.sum(-1), torch.ones(2, 63))
    with torch.no_grad():
        block.w_z[1].weight.fill_(1.0)
        z = block(x).numpy()
    # Eq. (1) with numpy on the block's own (random) weights: z = BN(W_z y) + x,
    # y = softmax(θ(x)ᵀ φ(x̂)) g(x̂), x̂ the 2 × 2 max pool (ceil mode: a 7 × 9 map → 4 × 5)
    xn = x.numpy()
    padded = np.pad(xn, ((0, 0), (0, 0), (0, 1), (0, 1)), constant_values=-np.inf)
    xh = padded.reshape(2, 16, 4, 2, 5, 2).max(axis=(3, 5)).reshape(2, 16, 20)
    (wt, bt), (wp, bp), (wg, bg), (wz, bz) = (
        _conv1x1(c) for c in (block.theta, block.phi, block.g, block.w_z[0])
    )
    eps = block.w_z[1].eps
    for b in range(2):
        feats = xn[b].reshape(16, 63)
        logits = (wt @ feats + bt[:, None]).T @ (wp @ xh[b] + bp[:, None])  # 63 × 20
        att = np.exp(logits - logits.max(axis=1, keepdims=True))
        att /= att.sum(axis=1, keepdims=True)
        y = att @ (wg @ xh[b] + bg[:, None]).T  # 63 × 8
        want = (wz @ y.T + bz[:, None]) / np.sqrt(1.0 + eps) + feats  # BN: mean 0, var 1
        assert z[b].reshape(16, 63) == pytest.approx(want, abs=1e-4)
    assert not np.allclose(z, xn)


def _explicit_nodes(enc: CSMGEncoder, x: torch.Tensor) -> np.ndarray:
    """Eq. (4)-(5) with numpy and the B × D × K × N tensor the paper builds: X*(k, i) =
    ReLU(c_kᵀ x_i) ⊙ x_i on the L2-normalised features, d_k = Σ_i X*(k, i); B × K × D."""
    xn = x.numpy().reshape(x.shape[0], x.shape[1], -1)  # B × D × N
    feats = xn / np.linalg.norm(xn, axis=1, keepdims=True)
    c = enc.centroids.detach().numpy()  # K × D
    s = np.maximum(np.einsum("kd,bdn->bkn", c, feats), 0.0)
    xstar = s[:, None, :, :] * feats[:, :, None, :]  # B × D × K × N
    return xstar.sum(axis=3).transpose(0, 2, 1)


def test_csmg_nodes_are_eq_4_and_5_and_dissimilar_features_are_masked_out():
    torch.manual_seed(1)
    enc = CSMGEncoder(clusters=3, dim=8)
    x = torch.randn(2, 8, 5, 6)
    with torch.no_grad():
        g = enc(x)
    explicit = _explicit_nodes(enc, x)
    for b in range(2):
        assert g.phi[b].numpy() == pytest.approx(explicit[b, g.order[b].numpy()], abs=1e-5)
    # a feature anti-aligned with every centroid adds nothing to any node
    c = F.normalize(torch.randn(1, 8), dim=1)
    enc1 = CSMGEncoder(clusters=1, dim=8)
    enc1.init_from_centroids(c.numpy())
    x1 = torch.randn(1, 8, 4, 4)
    base = enc1(x1).phi
    x2 = x1.clone()
    x2[0, :, 0, 0] = -3.0 * c[0]  # cᵀx < 0 → ReLU → masked: it adds nothing
    x0 = F.normalize(x1[0, :, 0, 0], dim=0)
    assert float(c[0] @ x0) != 0.0
    assert torch.allclose(enc1(x2).phi[0, 0], base[0, 0] - F.relu(c[0] @ x0) * x0, atol=1e-5)
    assert torch.allclose(g.f.norm(dim=1), torch.ones(2))
    assert g.f.shape == (2, 3 * 8) and g.positions.shape == (2, 3, 2)


def _regions(h=8, w=8, d=6, seed=0) -> tuple[torch.Tensor, np.ndarray]:
    """A feature map of three regions of different sizes, each a noisy copy of one centroid."""
    rng = np.random.default_rng(seed)
    cents = np.eye(d, dtype=np.float32)[:3]
    lab = np.zeros((h, w), int)
    lab[:, 5:] = 1  # 24 positions
    lab[:2, :5] = 2  # 10 positions; label 0 keeps 30
    x = cents[lab] + 0.05 * rng.standard_normal((h, w, d)).astype(np.float32)
    return torch.from_numpy(x).permute(2, 0, 1)[None].contiguous(), cents


def test_nodes_are_sorted_by_their_share_and_the_sorting_survives_90_degree_rotations():
    x, cents = _regions()
    enc = CSMGEncoder(clusters=3, dim=6)
    enc.init_from_centroids(cents[[2, 0, 1]])  # centroid k ↔ region (2, 0, 1)
    g = enc(x)
    assert g.order[0].tolist() == [1, 2, 0]  # regions of 30, 24, 10 positions
    assert torch.allclose(g.share[0], torch.tensor([30, 24, 10]) / 64.0)
    for k in (1, 2, 3):
        r = enc(torch.rot90(x, k, dims=(2, 3)))
        assert torch.equal(r.order, g.order)
        assert torch.allclose(r.f, g.f, atol=1e-6)  # FS(Φ) is rotation invariant
        assert torch.allclose(r.phi, g.phi, atol=1e-5)
    # the node positions rotate with the image: 90° counter-clockwise maps (r, c) → (1 − c, r)
    r1 = enc(torch.rot90(x, 1, dims=(2, 3)))
    rotated = torch.stack([1.0 - g.positions[..., 1], g.positions[..., 0]], dim=-1)
    assert torch.allclose(r1.positions, rotated, atol=1e-6)
    # region 2 (rows 0-1, columns 0-4) sits at the top left
    assert g.positions[0, 2, 0] < 0.3 and g.positions[0, 2, 1] < 0.7


def test_cosine_triplet_loss_matches_a_hand_computation():
    a = torch.tensor([[1.0, 0.0]])
    pos = torch.tensor([[[1.0, 1.0], [0.0, 1.0]]])  # cosines 0.7071, 0 → best 0.7071
    negs = torch.tensor([[[1.0, -1.0], [-1.0, 0.0], [-1.0, 0.2]]])  # 0.7071, −1, −0.9806
    alpha = 0.1
    cp = 1 / np.sqrt(2)
    by_hand = sum(
        max(1 - cp + alpha + cn, 0.0) for cn in (1 / np.sqrt(2), -1.0, -1 / np.sqrt(1.04))
    )
    assert by_hand == pytest.approx(1.1)  # only the first negative is inside the margin
    got = cosine_triplet_loss(a, pos, negs, alpha).item()
    assert got == pytest.approx(by_hand, abs=1e-6)
    # Eq. (10): β L_Ω + (1 − β) L_f
    half = csmg_loss((a, pos, negs), (a, pos[:, :1], negs[:, 1:]), beta=0.5, margin=alpha)
    other = cosine_triplet_loss(a, pos[:, :1], negs[:, 1:], alpha).item()
    assert half.item() == pytest.approx(0.5 * got + 0.5 * other, abs=1e-6)


def test_a_few_adam_steps_on_a_tiny_batch_lower_the_eq_10_loss(one_thread):
    """Eq. (10) trains the network: four 4 × 4 maps, each with a noisy copy as its positive and
    the other three as negatives; 15 Adam steps at 1e-2 at least halve β L_Ω + (1 − β) L_f."""
    torch.manual_seed(0)
    net = CSMGNet(4, dim=8, clusters=2, kernel=1, pool=1)
    anchors = torch.randn(4, 4, 4, 4)
    positives = anchors + 0.1 * torch.randn(4, 4, 4, 4)
    others = torch.tensor([[j for j in range(4) if j != i] for i in range(4)])

    def loss() -> torch.Tensor:
        omega, g = net(torch.cat([anchors, positives]))
        triple = lambda d: (d[:4], d[4:, None], d[:4][others])  # noqa: E731
        return csmg_loss(triple(omega), triple(g.f), beta=0.5, margin=0.1)

    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    first = loss()
    for _ in range(15):
        opt.zero_grad()
        value = loss()
        value.backward()
        opt.step()
    with torch.no_grad():
        last = loss().item()
    assert first.item() > 0.1 and last < 0.5 * first.item()


def test_model_size_and_flops_match_table_iii():
    """Table III (K = 4, VGG16): 8.9 M parameters and 15.0 G multiply-adds in all, 1.3 M and
    1.03 G without the backbone (conv1-conv4 of VGG16 at 224²)."""
    from topocli.features.backbones import VGG16

    head = CSMGNet(512, dim=256, clusters=4, pool=2)
    head_params = sum(p.numel() for p in head.parameters())
    head_macs = count_flops(head, torch.zeros(1, 512, 28, 28)) / 2
    assert head_params == pytest.approx(1.3e6, rel=0.02)
    assert head_macs == pytest.approx(1.03e9, rel=0.02)
    with torch.device("meta"):
        body = VGG16().features[:23]  # conv1 … conv4_3 + ReLU, no pool4
    body_params = sum(p.numel() for p in body.parameters())
    body_macs = count_flops(body, torch.zeros(1, 3, 224, 224, device="meta")) / 2
    assert body_params + head_params == pytest.approx(8.9e6, rel=0.01)
    assert body_macs + head_macs == pytest.approx(15.0e9, rel=0.01)
    omega, g = head(torch.randn(1, 512, 28, 28))
    assert omega.shape == (1, 256 * 14 * 14) and g.f.shape == (1, 4 * 256)  # Table IV
    # Table III's K = 4 and 256-d nodes are the modules' own defaults too
    assert (CSMGEncoder().clusters, CSMGEncoder().dim) == (4, 256)
    assert (CSMGNet(512).csmg.clusters, CSMGNet(512).csmg.dim) == (4, 256)


FAST = {"epochs": 2, "anchors_per_epoch": 24, "batch_size": 8, "image_size": 64}


@pytest.fixture(scope="module")
def trained_csmg(tiny_dataset_master, tmp_path_factory):
    import shutil

    from topocli.backends import create_backend
    from topocli.data.native import load_dataset

    root = tmp_path_factory.mktemp("csmg-data") / "ds"
    shutil.copytree(tiny_dataset_master, root)  # training writes a feature cache into it
    ds = load_dataset(root)
    b = create_backend("csmg", params={"csmg": FAST}, seed=0)
    report = b.fit(ds)
    out = tmp_path_factory.mktemp("csmg") / "ck"
    b.save(out)
    return ds, b, report, out


def test_csmg_trains_deterministically_and_its_checkpoint_predicts_the_same(trained_csmg):
    from topocli.backends import create_backend
    from topocli.eval.runner import run_backend

    ds, b, report, out = trained_csmg
    losses = [h["loss"] for h in report.history]
    # Eq. (9) on unit descriptors: each of the M hinges lies in [0, 2 + α + 1], and hard negatives
    # of an untrained network keep some inside the margin
    bound = b.config.negatives * (3.0 + b.config.margin)
    assert len(losses) == 2 and all(0.0 < x < bound for x in losses), losses
    again = create_backend("csmg", params={"csmg": FAST}, seed=0)
    assert [h["loss"] for h in again.fit(ds).history] == losses  # seeded
    assert b.train_info["schedule"]["paper"].startswith("Adam 1e-3")
    back = create_backend("csmg", checkpoint=out)
    seqs = ds.sequences(["test"])
    r1 = run_backend(b, ds, seqs)
    r2 = run_backend(back, ds, seqs)
    for s1, s2 in zip(r1.sequences, r2.sequences, strict=True):
        assert np.array_equal(s1.ranking, s2.ranking) and np.array_equal(s1.scores, s2.scores)


def test_csmg_training_records_its_samples_and_settings(trained_csmg):
    """Each epoch's record counts every anchor it stepped (in batches of 2 here, so several a
    epoch); the training record names the input size and the optimiser it ran with."""
    from topocli.backends import create_backend

    ds = trained_csmg[0]
    b = create_backend("csmg", params={"csmg": {**FAST, "batch_size": 2, "epochs": 1}})
    t0 = time.perf_counter()
    report = b.fit(ds)
    assert report.epochs == 1 and 0.0 < report.seconds <= time.perf_counter() - t0
    per_epoch = b.train_info["schedule"]["anchors_per_epoch"]
    assert per_epoch > 2 and [h["samples"] for h in report.history] == [per_epoch]
    info = b.train_info
    assert info["input_hw"] == list(b.input_hw) and len(info["input_hw"]) == 2
    assert info["schedule"]["optimizer"] == "adam" and info["schedule"]["epochs"] == 1


@pytest.mark.parametrize("clusters", [1, 3])
def test_csmg_centroids_start_at_k_means_of_the_map_features(clusters):
    """§III-B: the K centroids start at k-means of the encoder's x_g vectors (K = 1: their
    mean), normalised: K distinct rows, not the mean copied K times."""
    from topocli.backends import create_backend
    from topocli.methods.layers.netvlad import kmeans_centroids

    b = create_backend("csmg", params={"csmg": {"clusters": clusters, "dim": 8}})
    feats = np.random.default_rng(0).normal(size=(6, int(np.prod(b.map_shape))))
    feats = feats.astype(np.float32)
    b._init_centroids(feats, np.random.default_rng(1))
    got = b.net.csmg.centroids.detach().numpy()
    with torch.no_grad():
        x = b.net.encoder(b._maps(feats)).flatten(2).transpose(1, 2).reshape(-1, 8).numpy()
    n = min(len(x), b.config.kmeans_descriptors)
    x = x[np.random.default_rng(1).choice(len(x), size=n, replace=False)]
    want = x.mean(axis=0, keepdims=True) if clusters == 1 else kmeans_centroids(x, clusters, seed=0)
    want = want / np.linalg.norm(want, axis=1, keepdims=True)
    assert got.shape == (clusters, 8) and np.allclose(got, want, atol=1e-5)
    assert len(np.unique(got.round(5), axis=0)) == clusters


def test_csmg_retrieval_is_algorithm_1(trained_csmg):
    """``csmg`` re-orders only the global top-N (by the semi-global cosine) and keeps the global
    order below it; ``csmg:global`` is Ω alone; ``csmg:semi`` the semi-global cosine alone."""
    from topocli.backends import create_backend

    ds, _, _, out = trained_csmg
    env = ds.environments[ds.sequences(["test"])[0].env_id]
    frame = next(iter(ds.sequences(["test"])[0].frames({"rgb"})))
    rows = {}
    for spec in ("csmg", "csmg:global", "csmg:semi"):
        b = create_backend(spec, checkpoint=out, params={"csmg": {"top_n": 3}})
        b.prepare(env.graph)
        rows[spec] = (b, b.step(frame))
    b, full = rows["csmg"]
    q_omega, q_f = b.describe(b.query_map(frame))
    omega_order = np.argsort(-(b.db_omega @ q_omega[0]), kind="stable")
    top = omega_order[:3]
    assert np.array_equal(np.argsort(-rows["csmg:global"][1].scores, kind="stable"), omega_order)
    got = np.argsort(-full.scores, kind="stable")
    assert set(got[:3]) == set(top)
    assert np.array_equal(got[:3], top[np.argsort(-(b.db_f[top] @ q_f[0]), kind="stable")])
    assert np.array_equal(got[3:], omega_order[3:])
    semi = np.argsort(-rows["csmg:semi"][1].scores, kind="stable")
    assert np.array_equal(semi, np.argsort(-(b.db_f @ q_f[0]), kind="stable"))
    from topocli.methods.rerank.fusion import reciprocal_rank_fusion

    rrf = create_backend("csmg:rrf", checkpoint=out, params={"csmg": {"top_n": 3}})
    rrf.prepare(env.graph)
    fused = np.argsort(-rrf.step(frame).scores, kind="stable")
    resorted = top[np.argsort(-(b.db_f[top] @ q_f[0]), kind="stable")]
    assert np.array_equal(fused[:3], reciprocal_rank_fusion([top, resorted]))


def test_csmg_untrained_or_misconfigured_fails_with_one_line(tiny_dataset):
    from topocli.backends import create_backend
    from topocli.core.errors import BackendError
    from topocli.data.native import load_dataset

    g = next(iter(load_dataset(tiny_dataset).environments.values())).graph
    with pytest.raises(BackendError, match="csmg: not trained"):
        create_backend("csmg").prepare(g)
    for bad, msg in (({"retrieval": "x"}, "retrieval must be"), ({"beta": 2.0}, "beta")):
        with pytest.raises(BackendError, match=msg):
            create_backend("csmg", params={"csmg": bad})


def test_the_explanation_places_each_node_at_its_position_sized_by_its_share():
    """``explain``'s layout by hand: 256-pixel images below a 40-pixel title band, the map view
    276 pixels right; node k of image b at (x0 + col·256, 40 + row·256), radius 4 + 18 √share,
    and the line between rank-k nodes labelled with the cosine of their normalised Φ rows."""
    from topocli_csmg.localizer import explanation_layout
    from topocli_csmg.model import SceneGraph

    phi = torch.tensor([[[3.0, 4.0], [1.0, 0.0]], [[4.0, 3.0], [0.0, 2.0]]])
    pos = torch.tensor([[[0.25, 0.5], [1.0, 0.0]], [[0.5, 0.75], [0.0, 1.0]]])
    share = torch.tensor([[0.64, 0.36], [1.0, 0.0]])
    z = torch.zeros(2, 2)
    g = SceneGraph(f=z, phi=phi, positions=pos, share=share, order=z, mask=z)
    centres, radii, cosines = explanation_layout(g, 256)
    assert centres == [[(128, 104), (0, 296)], [(276 + 192, 168), (276 + 256, 40)]]
    assert radii == [[4 + int(18 * 0.8), 4 + int(18 * 0.6)], [22, 4]]
    assert cosines == pytest.approx([24 / 25, 0.0])


def test_the_explanation_draws_ranks_in_their_discs_cosines_over_their_lines_and_a_title():
    from topocli_csmg.localizer import draw_explanation

    canvas = np.full((296, 532, 3), 255, np.uint8)
    centres = [[(60, 100), (180, 220)], [(340, 100), (460, 220)]]  # level lines, far apart
    radii = [[20, 14], [20, 14]]
    colours = [(200, 30, 30), (30, 30, 200)]
    draw_explanation(canvas, centres, radii, [0.96, -0.12], colours, "query vs map view 3")
    ink = (canvas != 255).any(axis=2)
    assert ink[:30].any() and (canvas[:30] < 100).all(axis=2).any()  # a black title in its band
    assert not ink[30:40].any()  # nothing else above the images
    for b in (0, 1):
        for k, (x, y) in enumerate(centres[b]):
            box = canvas[y - 5 : y + 5, x - 5 : x + 5].reshape(-1, 3).astype(int)
            near = np.abs(box - colours[k]).sum(axis=1) < 200  # the rank, in its node's colour
            assert near.sum() >= 5, (b, k)
    for k, ((x0, y), (x1, _)) in enumerate(zip(centres[0], centres[1], strict=True)):
        label = canvas[y - 14 : y - 3, (x0 + x1) // 2 - 2 : (x0 + x1) // 2 + 32]
        inked = (label != 255).any(axis=2)
        assert inked.sum() >= 30, k  # the cosine's digits just above the line's midpoint
        # thin anti-aliased strokes: hardly a pixel of a label is the full colour
        assert (label == colours[k]).all(axis=2).sum() <= 4, k
        assert not (canvas[y + 2 : y + 12, x0 + 30 : x1 - 30] != 255).any()  # none below it


def test_localize_explain_draws_the_scene_graph_matches(trained_csmg, tiny_dataset, cli, tmp_path):
    from topocli.core.images import read_rgb

    _, _, _, ck = trained_csmg
    out = tmp_path / "run"
    r = cli(
        "localize", "--backend", "csmg", "--checkpoint", str(ck), str(tiny_dataset),
        "--set", "test", "--explain", "2", "--out", str(out),
    )  # fmt: skip
    assert r.code == 0, r.err
    pics = sorted((out / "explain").glob("*.png"))
    assert len(pics) == 2
    img = read_rgb(pics[0])
    assert img.shape == (296, 532, 3)
    assert (img[40:, :256] != 255).any() and (img[40:, 276:] != 255).any()  # both images drawn
    bad = cli(
        "localize",
        "--backend",
        "sad",
        str(tiny_dataset),
        "--explain",
        "1",
        "--out",
        str(tmp_path / "s"),
    )
    assert (
        bad.code == 2 and "draws no explanation pictures" in bad.err and "Traceback" not in bad.err
    )
    assert not (tmp_path / "s").exists()


def test_a_query_of_another_size_is_read_at_the_maps_input_size(trained_csmg):
    """Ω's length depends on the stage map's grid, so every query is resized to the input size
    the map was described at: the same picture at twice that size (each pixel a 2 × 2 block,
    which halving restores exactly) gets the same scores."""
    import dataclasses

    from topocli.core.images import read_rgb

    ds, b, _, _ = trained_csmg
    seq = ds.sequences(["test"])[0]
    b.prepare(ds.environments[seq.env_id].graph)
    frame, *_, last = list(seq.frames(b.modalities))
    side = b.config.image_size
    small = cv2.resize(read_rgb(frame.path), (side, side), interpolation=cv2.INTER_AREA)
    big = np.repeat(np.repeat(small, 2, axis=0), 2, axis=1)
    at_size = b.step(dataclasses.replace(frame, rgb=small, path=None)).scores
    twice = b.step(dataclasses.replace(frame, rgb=big, path=None)).scores
    assert len(at_size) == ds.environments[seq.env_id].graph.n_micro
    assert np.allclose(twice, at_size, atol=1e-5)
    assert not np.allclose(b.step(last).scores, at_size, atol=1e-3)  # another frame differs


def test_bench_reports_csmg_descriptor_throughput_at_its_input_size():
    """``topocli bench`` gives the images a second through backbone and head (the
    throughput figure) at CSMG's own 224² input, and the head's FLOPs per step."""
    from topocli.eval.bench import bench_backend

    doc = bench_backend("csmg", [4], repeats=1, frames=4, image_size=32)
    (size,) = doc["sizes"]
    assert size["descriptors"]["input_hw"] == [224, 224]
    assert size["descriptors"]["images_per_s"] > 0
    assert size["gflop_per_step"] > 0.05  # the 3 × 3 adapter alone: 2·196·112·256·9 FLOPs
    assert (
        "descriptors"
        not in bench_backend("sad", [4], repeats=1, frames=2, image_size=32)["sizes"][0]
    )


def test_with_vgg16_the_cut_is_conv4_pooled_to_stride_16():
    """Table IV: VGG16 conv4 without its pooling (stride 8, 512-d), x_g max-pooled to stride 16;
    after the default backbone's stride-16 stage no pooling."""
    import warnings

    from topocli.backends import create_backend

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # random VGG16 weights: shapes only
        vgg = create_backend("csmg", params={"csmg": {"backbone": "vgg16"}})
    assert vgg.pool == 2 and vgg.map_shape[0] == 512 and vgg._spec.layers == ("conv4",)
    lite = create_backend("csmg")
    assert lite.pool == 1 and lite.map_shape[0] == 112 and lite._spec.layers == ("block10",)
