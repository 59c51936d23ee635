"""Geometric-consistency re-ranking: patch descriptors, mutual nearest neighbours, RANSAC (GC)
and rapid spatial scoring (s-GC), multi-scale fusion; and the patchnetvlad backend."""

import json

import numpy as np
import pytest
import torch

from topocli.methods.layers.netvlad import NetVLAD, kmeans_centroids
from topocli.methods.layers.patches import patch_descriptors, patch_grid
from topocli.methods.rerank.scoring import (
    fuse_scales,
    mutual_nearest_neighbours,
    rapid_spatial_score,
)
from topocli.methods.rerank.verifier import GeometricVerifier, RerankConfig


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


def test_ransac_fits_on_threads_give_the_serial_scores(monkeypatch):
    """The RANSAC fits run on a pool of torch's threads: every candidate's per-scale score is the
    one a fit in place gives (OpenCV's RANSAC has a fixed random state per call), in order."""
    from topocli.methods.rerank import verifier as verifier_module

    base, shifted, unrelated = _maps()
    layer = NetVLAD(num_clusters=8, dim=16, alpha=10.0)
    local = np.concatenate([m.reshape(16, -1).T for m in (base, unrelated)])
    layer.init_from_centroids(kmeans_centroids(local, 8))
    cfg = RerankConfig(patch_sizes=(2, 3, 5), patch_weights=(0.4, 0.3, 0.3))
    v = GeometricVerifier(layer, (16, 20, 20), cell_px=16.0, cfg=cfg)
    rng = np.random.default_rng(4)
    noisy = [m + rng.normal(scale=0.3, size=m.shape).astype(np.float32) for m in (base,) * 4]
    v.prepare(np.stack([shifted, unrelated, *noisy]))
    q = v.describe(base)
    cand = np.array([5, 0, 3, 1, 2, 4])
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert verifier_module._ransac_pool() is None
        serial = v.per_scale(q, cand)
        torch.set_num_threads(2)
        pool = verifier_module._ransac_pool()
        submitted = []
        monkeypatch.setattr(
            pool, "submit", lambda f, *a: (submitted.append(a), type(pool).submit(pool, f, *a))[1]
        )
        pooled = v.per_scale(q, cand)
    finally:
        torch.set_num_threads(threads)
    assert len(submitted) == len(cand) * 3  # every fit went to the pool
    assert np.array_equal(pooled, serial) and len(np.unique(serial)) > 6
    assert serial[1, 0] > serial[3, 0]  # the translated copy above the unrelated image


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
        min_map_side=0,  # the tiny map's 4 × 4 cells re-ranked all the same
    )
    b = PatchNetVLADLocalizer(cfg)
    b.prepare(g)
    frame = ds.sets["test"][0].frame(0)
    pred = b.step(frame)
    assert set(pred.timings) == {"extract", "localize", "rerank"}
    assert b.search_info()["rerank"] == "on"
    from topocli.api import StageTimer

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


def test_patchnetvlad_keeps_the_retrieval_order_on_maps_below_min_map_side(tiny_dataset):
    """Below ``min_map_side`` cells on the map's shorter side (the default 24; the tiny maps
    have 4 × 4) no patch descriptor is computed and every prediction is the retrieval's own,
    timings without a re-ranking stage; the results row's search entry says why. At the
    threshold itself the map is re-ranked."""
    from topocli_patchnetvlad import PatchNetVLADConfig, PatchNetVLADLocalizer

    from topocli.api import StageTimer
    from topocli.data.native import load_dataset

    ds = load_dataset(tiny_dataset)
    g = ds.environments["test-000"].graph
    small = {"image_size": 64, "stage": "block10", "clusters": 8, "train": False, "pca_dim": 0}
    assert PatchNetVLADConfig().min_map_side == 24
    b = PatchNetVLADLocalizer(PatchNetVLADConfig(**small, rerank_top=5))
    b.prepare(g)
    assert b.map_shape[1:] == (4, 4) and b.verifier is None
    assert b.search_info()["rerank"] == "off: 4 × 4 cells, below min_map_side 24"
    seq = ds.sets["test"][0]
    for k in range(3):
        pred = b.step(seq.frame(k))
        _, ids, sims = b.retrieve(seq.frame(k), StageTimer())
        assert set(pred.timings) == {"extract", "localize"}
        order = ids[np.argsort(-sims, kind="stable")]
        assert pred.ranking.tolist() == order[: len(pred.ranking)].tolist()
    at = PatchNetVLADLocalizer(PatchNetVLADConfig(**small, rerank_top=5, min_map_side=4))
    at.prepare(g)
    assert at.verifier is not None and at.search_info()["rerank"] == "on"
    assert "rerank" in at.step(seq.frame(0)).timings
    with pytest.raises(ValueError, match="min_map_side must be >= 0"):
        PatchNetVLADConfig(min_map_side=-1)


def test_batched_patch_descriptors_equal_one_map_at_a_time():
    import torch

    from topocli.methods.layers.netvlad import NetVLAD
    from topocli.methods.layers.patches import patch_descriptors, patch_descriptors_batch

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
    from topocli.methods.rerank.verifier import PatchStore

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

    from topocli.methods.layers.netvlad import NetVLAD
    from topocli.methods.layers.patches import patch_descriptors

    torch.manual_seed(0)
    patch_descriptors(NetVLAD(4, 8), torch.randn(8, 5, 5), (2,))
    tiny = np.float64(5e-324)
    assert tiny * 1.0 > 0 and float(torch.tensor([1e-40], dtype=torch.float32) * 1.0) > 0


# -- the re-ranking module's contracts, each worked out by hand ------------------------------
def test_patch_grid_steps_by_the_stride_and_centres_each_window():
    idx, centres = patch_grid(5, 6, 2, 2, cell_px=10.0)
    # rows 0, 2 (4 would overhang a 5-cell map); columns 0, 2, 4
    assert idx.tolist() == [[0, 0], [2, 0], [4, 0], [0, 2], [2, 2], [4, 2]]
    assert centres[0].tolist() == [10.0, 10.0] and centres[-1].tolist() == [50.0, 30.0]


def test_reciprocal_rank_fusion_by_hand_with_the_papers_k_60():
    from topocli.methods.rerank.fusion import fuse_orders, reciprocal_rank_fusion

    # 10 is ranked (1, 4), 11 (2, 2), 12 (3, 1), 13 (4, 3): 10 beats 11 when
    # 1/(k+1) + 1/(k+4) > 2/(k+2), i.e. only for k < 2; 12 (1/(k+3) + 1/(k+1)) beats both
    first, second = np.array([10, 11, 12, 13]), np.array([12, 11, 13, 10])
    assert reciprocal_rank_fusion([first, second]).tolist() == [12, 11, 10, 13]
    assert reciprocal_rank_fusion([first, second], k=1.0).tolist() == [12, 10, 11, 13]
    assert fuse_orders(first, second, "rrf").tolist() == [12, 11, 10, 13]
    assert fuse_orders(first, second, "rrf", k=1.0).tolist() == [12, 10, 11, 13]
    assert fuse_orders(first, second, "replace").tolist() == second.tolist()
    # ranks counted from 1 with k = 60 exactly: over 200 ids in two orders some pair's order
    # flips between k = 59, 60 and 61, so a reference with k = 60 is matched only by it
    rng = np.random.default_rng(0)
    a, b = rng.permutation(200), rng.permutation(200)
    ra, rb = np.empty(200), np.empty(200)
    ra[a], rb[b] = np.arange(1, 201), np.arange(1, 201)
    for k in (59.0, 60.0, 61.0):
        fused = 1 / (k + ra[a]) + 1 / (k + rb[a])
        expect = a[np.argsort(-fused, kind="stable")]
        assert np.array_equal(reciprocal_rank_fusion([a, b], k=k), expect)
        if k == 60.0:
            assert np.array_equal(reciprocal_rank_fusion([a, b]), expect)
            assert np.array_equal(fuse_orders(a, b, "rrf"), expect)
        else:
            assert not np.array_equal(reciprocal_rank_fusion([a, b]), expect)
    # exact ties (swapped neighbours) keep the first order, on more ids than a small-array sort
    swapped = np.arange(64).reshape(32, 2)[:, ::-1].ravel()
    assert reciprocal_rank_fusion([np.arange(64), swapped]).tolist() == list(range(64))
    with pytest.raises(ValueError, match=r"^fusion must be one of \('replace', 'rrf'\)$"):
        fuse_orders(first, second, "borda")


def test_reordered_scores_put_the_reranked_candidates_in_order_above_every_other_id():
    from topocli.methods.rerank.fusion import reordered_candidates, reordered_scores

    scores = np.array([0.9, 0.5, 0.7, 0.1, 0.6], np.float32)
    # candidates 0, 2, 1 (retrieval's top 3), re-ranked 1, 0, 2: they take 0.9, 0.7, 0.5 in
    # that order; id 4 (0.6) was above the last candidate and goes just below it; id 3 stays
    out = reordered_scores(scores, np.array([0, 2, 1]), np.array([1, 0, 2]))
    below = np.nextafter(np.float32(0.5), np.float32(-np.inf))
    assert out.dtype == np.float32
    assert out.tolist() == [np.float32(0.7), np.float32(0.9), np.float32(0.5), np.float32(0.1),
                            below]  # fmt: skip
    # one candidate: the others still go below it
    one = reordered_scores(scores, np.array([3]), np.array([3]))
    assert one[3] == np.float32(0.1) and (np.delete(one, 3) < np.float32(0.1)).all()
    assert np.array_equal(reordered_scores(scores, np.array([], int), np.array([], int)), scores)
    # float64 similarities come back as float32; a shortlist's ids come back sorted
    ids, sims = reordered_candidates([7, 3, 5], np.array([0.2, 0.8, 0.4]), [3, 5], [5, 3])
    assert ids.tolist() == [3, 5, 7] and sims.dtype == np.float32
    assert sims.tolist() == [np.float32(0.4), np.float32(0.8), np.float32(0.2)]


def test_ransac_score_by_hand():
    from topocli.methods.rerank.scoring import ransac_score

    # eight points moved by one homography (a translation) and one moved 2 px further: with a
    # 1-px threshold it is an outlier, with 5 px an inlier; integer pixel coordinates work
    q = np.array(
        [[0, 0], [40, 0], [0, 40], [40, 40], [20, 10], [10, 30], [30, 20], [5, 5], [25, 35]]
    )
    c = q + np.array([3, 7])
    c[-1] += np.array([2, 0])
    assert ransac_score(q, c, 9, threshold_px=1.0) == pytest.approx(8 / 9)
    assert ransac_score(q, c, 9, threshold_px=5.0) == 1.0
    assert ransac_score(q, c, 18, threshold_px=5.0) == 0.5  # over the query's patches
    # four matches determine a homography: all four are inliers; three are too few
    assert ransac_score(q[:4], c[:4], 10, threshold_px=1.0) == pytest.approx(0.4)
    assert ransac_score(q[:3], c[:3], 10, threshold_px=1.0) == 0.0


def test_rapid_spatial_score_of_one_match_and_of_none():
    # one match: no residual, so each axis scores its largest window index squared
    one = rapid_spatial_score(np.array([[1, 2]]), np.array([[3, 0]]), 4, (5, 3))
    assert one == pytest.approx((5**2 + 3**2) / 4)
    assert rapid_spatial_score(np.zeros((0, 2), int), np.zeros((0, 2), int), 4, (5, 3)) == 0.0


def _verifier_world(shape=(16, 20, 20), n=3, clusters=8):
    rng = np.random.default_rng(1)
    from scipy.ndimage import gaussian_filter

    maps = gaussian_filter(rng.normal(size=(n, *shape)), sigma=(0, 0, 1, 1)).astype(np.float32)
    layer = NetVLAD(num_clusters=clusters, dim=shape[0], alpha=10.0)
    layer.init_from_centroids(
        kmeans_centroids(
            maps.reshape(n, shape[0], -1).transpose(0, 2, 1).reshape(-1, shape[0]), clusters
        )  # fmt: skip
    )
    return layer, maps


def test_verifier_checks_its_configuration_and_clips_windows_to_the_map():
    layer, _ = _verifier_world()
    with pytest.raises(ValueError, match=r"^one weight per patch size$"):
        GeometricVerifier(layer, (16, 20, 20), 16.0, RerankConfig(patch_sizes=(2, 5)))
    with pytest.raises(ValueError, match=r"^scorer must be 'ransac' or 'rapid'$"):
        GeometricVerifier(layer, (16, 20, 20), 16.0, RerankConfig(scorer="lowe"))
    cfg = RerankConfig(patch_sizes=(5,), patch_weights=(1.0,), stride=2)
    v = GeometricVerifier(layer, (16, 3, 7), 16.0, cfg)  # a 5-cell window on a 3 x 7 map
    idx, centres = v.grids[0]
    expect_idx, expect_centres = patch_grid(3, 7, 3, 2, 16.0)
    assert np.array_equal(idx, expect_idx) and np.array_equal(centres, expect_centres)
    assert idx.tolist() == [[0, 0], [2, 0], [4, 0]]
    tall = GeometricVerifier(layer, (16, 7, 3), 16.0, cfg)  # ... and on a 7 x 3 map
    assert tall.grids[0][0].tolist() == [[0, 0], [0, 2], [0, 4]]


def test_verifier_prepares_every_map_once_in_blocks_and_from_float64(monkeypatch):
    layer, maps = _verifier_world(shape=(16, 6, 6), n=40)
    cfg = RerankConfig(patch_sizes=(2,), patch_weights=(1.0,))
    v = GeometricVerifier(layer, (16, 6, 6), 16.0, cfg)
    v.prepare(maps, store=None)
    assert len(v.db) == 40  # two blocks of 32 and 8, no map twice, none left out
    for i in (0, 31, 32, 33, 39):  # the map at each block's edges is the one described there
        assert np.allclose(v.db[i][0], v.describe(maps[i])[0], atol=1e-5)
        assert not np.allclose(v.db[i][0], v.describe(maps[(i + 1) % 40])[0], atol=1e-3)
    # without a store, prepare takes no digest of the maps (bench times the cold cost)
    from topocli.methods.rerank.verifier import PatchStore

    def no_digest(*a):
        raise AssertionError("digest taken")

    monkeypatch.setattr(PatchStore, "key", staticmethod(no_digest))
    GeometricVerifier(layer, (16, 6, 6), 16.0, cfg).prepare(maps[:2], store=None)
    with PatchStore(budget_bytes=2**20).disabled() as off:
        GeometricVerifier(layer, (16, 6, 6), 16.0, cfg).prepare(maps[:2], store=off)
    monkeypatch.undo()
    wide = GeometricVerifier(layer, (16, 6, 6), 16.0, cfg)
    wide.prepare(maps.astype(np.float64)[:3], store=None)
    assert all(np.allclose(a[0], b[0], atol=1e-5) for a, b in zip(wide.db, v.db[:3], strict=False))


def test_verifier_passes_the_threshold_in_pixels_and_normalises_rapid_scores(monkeypatch):
    import topocli.methods.rerank.verifier as V

    layer, maps = _verifier_world()
    cfg = RerankConfig(patch_sizes=(2,), patch_weights=(1.0,), stride=2)
    v = GeometricVerifier(layer, (16, 20, 20), 16.0, cfg)
    v.prepare(maps, store=None)
    seen = []
    monkeypatch.setattr(V, "ransac_score", lambda q, c, n, thr: seen.append(thr) or 0.5)
    assert v.per_scale(v.describe(maps[0]), np.array([0, 1])).tolist() == [[0.5], [0.5]]
    assert seen == [1.5 * 2 * 16.0] * 2  # 1.5 stride-sized cells of 16 px
    # s-GC of a map against itself on a 2-window grid (largest index (1, 0)) is 1 at most
    rapid = RerankConfig(patch_sizes=(2,), patch_weights=(1.0,), scorer="rapid")
    layer2, small = _verifier_world(shape=(16, 2, 3), n=2, clusters=4)
    r = GeometricVerifier(layer2, (16, 2, 3), 16.0, rapid)
    r.prepare(small, store=None)
    assert r.consistency(r.describe(small[0]), np.array([0]))[0] == pytest.approx(1.0)


def test_patch_store_budget_accounting_and_least_recently_used_eviction():
    from topocli.methods.rerank.verifier import PatchStore

    def entry(nbytes):
        return [[np.zeros(nbytes // 8)]]

    s = PatchStore(budget_bytes=160)
    s.put("a", entry(80))
    s.put("a", entry(80))  # the same key again: counted once
    assert s.bytes == 80
    s.put("b", entry(80))  # exactly the budget: both kept
    assert list(s.entries) == ["a", "b"] and s.bytes == 160
    assert s.get("a") is not None and s.get("a") is not None and s.hits == 2
    s.put("c", entry(80))  # over budget: the least recently used ("b") goes
    assert list(s.entries) == ["a", "c"] and s.bytes == 160
    s.put("huge", entry(240))  # larger than the whole budget: not stored
    assert "huge" not in s.entries and s.bytes == 160
    exact = PatchStore(budget_bytes=80)
    exact.put("x", entry(80))  # an entry of exactly the budget fits
    assert list(exact.entries) == ["x"]
    with s.disabled():
        assert s.get("a") is None
    assert s.misses == 1 and s.get("a") is not None


def test_patch_store_keys_follow_the_pca_too():
    from topocli.methods.rerank.verifier import PatchStore

    layer, maps = _verifier_world()
    cfg = RerankConfig()
    mean, proj = np.zeros(128, np.float32), np.eye(128, 8, dtype=np.float32)
    k = PatchStore.key(layer, (mean, proj), cfg, maps)
    assert k == PatchStore.key(layer, (mean.copy(), proj.copy()), cfg, maps)
    assert k != PatchStore.key(layer, (mean + 1, proj), cfg, maps)
    assert k != PatchStore.key(layer, (mean, proj * 2), cfg, maps)
    assert k != PatchStore.key(layer, (None, None), cfg, maps)


def test_a_large_read_only_pca_is_digested_once_and_its_layout_counts(monkeypatch):
    import topocli.methods.rerank.verifier as v

    layer, maps = _verifier_world()
    cfg = RerankConfig()
    big = np.random.default_rng(0).standard_normal((512, 1024)).astype(np.float32)  # 2 MB
    big.setflags(write=False)  # as a published WPCA is held
    proj = big.T  # a read-only, Fortran-ordered view, as the descriptor keeps it
    k = v.PatchStore.key(layer, (None, proj), cfg, maps)
    calls = []
    real = v.update_digest
    monkeypatch.setattr(v, "update_digest", lambda h, a: (calls.append(a.nbytes), real(h, a)))
    assert v.PatchStore.key(layer, (None, proj), cfg, maps) == k  # another map of one model
    assert big.nbytes not in calls  # the 2 MB projection was not digested again
    monkeypatch.undo()
    # a writeable copy in the same memory order is digested afresh, to the same key
    assert v.PatchStore.key(layer, (None, np.array(proj, order="F")), cfg, maps) == k
    assert v.PatchStore.key(layer, (None, big), cfg, maps) != k  # its transpose is not
    changed = np.array(proj, order="F")
    changed[0, 0] += 1
    assert v.PatchStore.key(layer, (None, changed), cfg, maps) != k
    key = id(proj)
    del proj
    assert key not in v._FROZEN  # the entry goes with its array


def test_patch_cache_budget_reads_megabytes_from_the_environment(monkeypatch):
    from topocli.core.errors import InputError
    from topocli.methods.rerank.verifier import patch_cache_budget

    monkeypatch.delenv("TOPOCLI_PATCH_CACHE_MB", raising=False)
    assert patch_cache_budget() == 3072 * 2**20
    for raw, expect in (("1", 2**20), ("0", 0), ("0.5", 2**19)):
        monkeypatch.setenv("TOPOCLI_PATCH_CACHE_MB", raw)
        assert patch_cache_budget() == expect
    for raw in ("lots", "-1", "nan"):
        monkeypatch.setenv("TOPOCLI_PATCH_CACHE_MB", raw)
        with pytest.raises(InputError) as e:
            patch_cache_budget()
        assert e.value.message == f"TOPOCLI_PATCH_CACHE_MB={raw!r}: expected a size in MB >= 0"
        assert e.value.hint == "e.g. TOPOCLI_PATCH_CACHE_MB=1024, or 0 to turn the patch store off"


def test_geometric_consistency_wires_its_descriptor_into_the_verifier(tiny_dataset):
    """The component GRNN owns, used on its own: its NetVLAD configuration and seed reach the
    descriptor, the descriptor's WPCA and cell size reach the verifier with the re-ranking
    configuration given, and its consistency equals the verifier's on the same query."""
    from topocli.data.native import load_dataset
    from topocli.methods.rerank.consistency import GeometricConsistency
    from topocli.methods.retrieval import NetVLADConfig

    ds = load_dataset(tiny_dataset)
    nv = NetVLADConfig(train=False, image_size=64, clusters=8, pca_dim=8, pca_min_ratio=0.1)
    cfg = RerankConfig(patch_sizes=(2, 3), patch_weights=(0.7, 0.3), scorer="rapid")
    gc = GeometricConsistency(nv, cfg)
    assert gc.descriptor.config is nv and not gc.needs_training
    same = {k: v for k, v in GeometricConsistency(nv, cfg, seed=0).state_dict().items()}
    other = GeometricConsistency(nv, cfg, seed=1).state_dict()
    for k, v in gc.state_dict().items():  # seed 0 by default
        assert np.array_equal(v, same[k])
    assert any(not np.array_equal(v, other[k]) for k, v in gc.state_dict().items())
    seq = ds.sequences(["test"])[0]
    graph = ds.environments[seq.env_id].graph
    gc.prepare(graph)
    d, v = gc.descriptor, gc.verifier
    assert v.cfg is cfg and v.cell_px == d.cell_px
    assert d.pca_proj is not None and v.pca[0] is d.pca_mean and v.pca[1] is d.pca_proj
    assert len(v.db) == graph.n_micro
    frame = next(iter(seq.frames()))
    cand = np.array([0, 3, 5])
    s = gc.consistency(frame, cand)
    qmap = d.query_map(frame)[0].reshape(d.map_shape)
    assert np.array_equal(s, v.consistency(v.describe(qmap), cand))
    assert ((s >= 0) & (s <= 1)).all() and s.std() > 0


def test_geometric_consistency_reports_training_progress(tiny_dataset):
    from topocli.data.native import load_dataset
    from topocli.methods.rerank.consistency import GeometricConsistency
    from topocli.methods.retrieval import NetVLADConfig

    nv = NetVLADConfig(image_size=64, clusters=8, epochs=1)
    gc = GeometricConsistency(nv, RerankConfig())
    lines: list[str] = []
    seconds = gc.fit(load_dataset(tiny_dataset), ["train"], lines.append)
    assert seconds > 0 and any(line.startswith("netvlad epoch 1/1") for line in lines)


def test_compare_says_under_its_tables_which_rows_kept_their_retrieval_order(
    cli, tiny_dataset, tmp_path
):
    """The tiny maps (4 × 4 cells) are below ``min_map_side``: the printed tables, tables.md
    and report.html each carry one note naming the row, how many maps and why."""
    out = tmp_path / "res"
    params = ["--param", "patchnetvlad.train=false", "--param", "patchnetvlad.image_size=64",
              "--param", "patchnetvlad.clusters=8", "--param", "patchnetvlad.pca_dim=0"]  # fmt: skip
    r = cli("compare", tiny_dataset, "--set", "test", "--backends", "sad,patchnetvlad:5",
            "--format", "md", "--html", "--out", out, *params)  # fmt: skip
    assert r.code == 0, r.err
    n = len(json.loads((out / "results.json").read_text())["backends"][1]["search"])
    note = (
        f"patchnetvlad:5: not re-ranked on {n} of {n} maps (4 × 4 cells, below min_map_side 24): "
        "its rows are its retrieval's"
    )
    assert n >= 1 and r.out.count(f"Note: {note}.") == 1
    assert (out / "tables.md").read_text().count(f"Note: {note}.") == 1
    assert "sad: not re-ranked" not in r.out
    import html

    assert f'<p class="note">Note: {html.escape(note)}.</p>' in (out / "report.html").read_text()
