"""Geometric-consistency re-ranking: patch descriptors, mutual nearest neighbours, RANSAC (GC)
and rapid spatial scoring (s-GC), multi-scale fusion; and the patchnetvlad backend."""

import numpy as np
import pytest
import torch

from topocli.nn.netvlad import NetVLAD, kmeans_centroids
from topocli.rerank.patches import patch_descriptors, patch_grid
from topocli.rerank.scoring import fuse_scales, mutual_nearest_neighbours, rapid_spatial_score
from topocli.rerank.verifier import GeometricVerifier, RerankConfig


def _maps():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(16, 20, 20)).astype(np.float32)
    # A smooth-ish scene so that neighbouring windows differ: random blobs.
    from scipy.ndimage import gaussian_filter

    base = gaussian_filter(base, sigma=(0, 1.0, 1.0))
    shifted = np.zeros_like(base)
    shifted[:, :, 3:] = base[:, :, :-3]  # the same scene, moved 3 cells to the right
    shifted[:, :, :3] = base[:, :, -3:]
    unrelated = gaussian_filter(rng.normal(size=base.shape).astype(np.float32), sigma=(0, 1.0, 1.0))
    return base, shifted, unrelated


@pytest.mark.parametrize("scorer", ["ransac", "rapid"])
def test_translated_copy_ranks_above_an_unrelated_image(scorer):
    base, shifted, unrelated = _maps()
    layer = NetVLAD(num_clusters=8, dim=16, alpha=10.0)
    local = np.concatenate([m.reshape(16, -1).T for m in (base, unrelated)])
    layer.init_from_centroids(kmeans_centroids(local, 8))
    cfg = RerankConfig(patch_sizes=(2, 3), patch_weights=(0.5, 0.5), scorer=scorer)
    v = GeometricVerifier(layer, (16, 20, 20), cell_px=16.0, cfg=cfg)
    v.prepare(np.stack([shifted, unrelated]))
    per_scale = []
    for s in range(len(v.grids)):
        q = v.describe(base)[s]
        i, j = mutual_nearest_neighbours(q, v.db[0][s])
        per_scale.append(len(i))
    fused = v.score(v.describe(base), np.array([0, 1]))
    assert fused[0] > fused[1], (scorer, fused)
    assert min(per_scale) >= 20  # the translated copy keeps many mutual matches


def test_patch_descriptors_shapes_and_norms():
    layer = NetVLAD(num_clusters=4, dim=8)
    layer.init_from_centroids(np.random.default_rng(1).normal(size=(4, 8)))
    fmap = torch.randn(8, 6, 7)
    out = patch_descriptors(layer, fmap, (2, 5, 8))
    assert [o.shape for o in out] == [(5 * 6, 32), (2 * 3, 32), (1 * 2, 32)]  # 8 is clipped to 6
    assert all(np.allclose(np.linalg.norm(o, axis=1), 1) for o in out)
    # A window covering the whole (square) map is the global NetVLAD descriptor.
    square = fmap[:, :, :6]
    whole = patch_descriptors(layer, square, (6,))[0]
    with torch.no_grad():
        glob = layer(square[None]).numpy()
    assert whole.shape == (1, 32) and np.allclose(whole[0], glob[0], atol=1e-5)


def test_rapid_spatial_score_prefers_coherent_motion():
    q = np.array([[0, 0], [1, 0], [2, 1], [3, 3]])
    coherent = q + np.array([2, 1])
    scattered = np.array([[3, 0], [0, 3], [3, 3], [0, 0]])
    assert rapid_spatial_score(q, coherent, 4, (3, 3)) > rapid_spatial_score(
        q, scattered, 4, (3, 3)
    )
    assert rapid_spatial_score(q, coherent, 4, (3, 3)) == pytest.approx(4 * (9 + 9) / 4)


def test_grid_and_fusion():
    idx, centres = patch_grid(4, 5, 2, 1, cell_px=10.0)
    assert idx.shape == (12, 2) and centres[0].tolist() == [10.0, 10.0]
    fused = fuse_scales(np.array([[1.0, 5.0], [3.0, 5.0]]), (0.5, 0.5))
    assert fused[1] > fused[0] and np.isfinite(fused).all()  # a constant scale contributes nothing


def test_patchnetvlad_backend_reranks_only_its_top_candidates(tiny_dataset):
    from topocli_patchnetvlad import PatchNetVLADConfig, PatchNetVLADLocalizer

    from topocli.data.native import load_dataset

    ds = load_dataset(tiny_dataset)
    g = ds.environments["test-000"].graph
    cfg = PatchNetVLADConfig(
        image_size=64,
        stage="block10",
        clusters=8,
        train=False,
        pca_dim=0,
        rerank_top=5,
        patch_sizes=(2, 3),
        patch_weights=(0.5, 0.5),
    )
    b = PatchNetVLADLocalizer(cfg)
    b.prepare(g)
    frame = ds.sets["test"][0].frame(0)
    pred = b.step(frame)
    assert set(pred.timings) == {"extract", "localize", "rerank"}
    from topocli.backend import StageTimer

    _, ids, glob = b.retrieve(frame, StageTimer())
    assert ids.tolist() == list(range(g.n_micro))  # a small map: every micro node searched
    top5 = set(np.argsort(-glob, kind="stable")[:5].tolist())
    assert set(pred.ranking[:5].tolist()) == top5  # re-ranking permutes the NetVLAD top-5 only
    idx = sorted(top5)
    # the scores stay similarities: the top-5's own values, permuted into the re-ranked order
    assert np.allclose(np.sort(pred.scores[idx]), np.sort(glob[idx]))
    assert (
        pred.ranking[5:].tolist()
        == [i for i in np.argsort(-glob, kind="stable") if i not in top5][: len(pred.ranking) - 5]
    )


def test_batched_patch_descriptors_equal_one_map_at_a_time():
    import torch

    from topocli.nn.netvlad import NetVLAD
    from topocli.rerank.patches import patch_descriptors, patch_descriptors_batch

    torch.manual_seed(0)
    layer = NetVLAD(4, 8)
    maps = torch.randn(3, 8, 6, 6)
    rng = np.random.default_rng(0)
    mean = rng.normal(size=32).astype(np.float32)
    proj = rng.normal(size=(32, 5)).astype(np.float32)
    batched = patch_descriptors_batch(layer, maps, (2, 5), 1, mean, proj)
    for i in range(3):
        single = patch_descriptors(layer, maps[i], (2, 5), 1, mean, proj)
        for a, b in zip(single, batched[i], strict=True):
            assert a.shape == b.shape and np.allclose(a, b, atol=1e-5)
    assert batched[0][0].shape == (25, 5) and batched[0][1].shape == (4, 5)


def test_every_patch_descriptor_is_netvlad_of_its_window():
    torch.manual_seed(3)
    layer = NetVLAD(num_clusters=4, dim=8)
    layer.init_from_centroids(np.random.default_rng(2).normal(size=(4, 8)))
    fmap = torch.randn(8, 5, 6)
    for p, got in zip((2, 3), patch_descriptors(layer, fmap, (2, 3)), strict=True):
        idx, _ = patch_grid(5, 6, p, 1, 1.0)
        with torch.no_grad():
            want = np.stack([layer(fmap[None, :, y : y + p, x : x + p])[0].numpy() for x, y in idx])
        assert np.allclose(got, want, atol=1e-5)


def test_patch_store_reuses_descriptors_of_the_same_model_and_maps_only():
    from topocli.rerank.verifier import PatchStore

    base, shifted, unrelated = _maps()
    maps = np.stack([base, shifted, unrelated])
    layer = NetVLAD(num_clusters=8, dim=16, alpha=10.0)
    layer.init_from_centroids(
        kmeans_centroids(maps.reshape(3, 16, -1).transpose(0, 2, 1).reshape(-1, 16), 8)
    )
    cfg = RerankConfig(patch_sizes=(2, 3), patch_weights=(0.5, 0.5))
    store = PatchStore(budget_bytes=2**30)
    first = GeometricVerifier(layer, (16, 20, 20), cell_px=16.0, cfg=cfg)
    first.prepare(maps, store=store)
    fresh = GeometricVerifier(layer, (16, 20, 20), cell_px=16.0, cfg=cfg)
    fresh.prepare(maps, store=None)
    again = GeometricVerifier(layer, (16, 20, 20), cell_px=16.0, cfg=cfg)
    again.prepare(maps, store=store)
    assert (store.hits, store.misses) == (1, 1)
    assert again.db is first.db
    for a, b in zip(again.db, fresh.db, strict=True):
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    # Other weights, other maps or other patch sizes never hit the entry.
    with torch.no_grad():
        layer.conv.weight.add_(0.01)
    GeometricVerifier(layer, (16, 20, 20), cell_px=16.0, cfg=cfg).prepare(maps, store=store)
    GeometricVerifier(layer, (16, 20, 20), cell_px=16.0, cfg=cfg).prepare(maps[:2], store=store)
    cfg3 = RerankConfig(patch_sizes=(3,), patch_weights=(1.0,))
    GeometricVerifier(layer, (16, 20, 20), cell_px=16.0, cfg=cfg3).prepare(maps, store=store)
    assert (store.hits, store.misses) == (1, 4)
    # Over budget, the least recently used entries go; disabled, nothing hits.
    one = store.entries[next(reversed(store.entries))][1]
    small = PatchStore(budget_bytes=int(2.5 * one))
    for m in (maps, maps[::-1], maps[[1, 0, 2]]):
        GeometricVerifier(layer, (16, 20, 20), cell_px=16.0, cfg=cfg3).prepare(m, store=small)
    assert len(small.entries) == 2 and small.bytes <= small.budget
    with small.disabled():
        GeometricVerifier(layer, (16, 20, 20), cell_px=16.0, cfg=cfg3).prepare(
            maps[::-1], store=small
        )
    assert small.hits == 0


def test_flushing_denormals_does_not_leak_out_of_the_patch_path():
    import numpy as np

    from topocli.nn.netvlad import NetVLAD
    from topocli.rerank.patches import patch_descriptors

    torch.manual_seed(0)
    patch_descriptors(NetVLAD(4, 8), torch.randn(8, 5, 5), (2,))
    tiny = np.float64(5e-324)
    assert tiny * 1.0 > 0 and float(torch.tensor([1e-40], dtype=torch.float32) * 1.0) > 0
