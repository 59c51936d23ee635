"""Retrieval-side paper blocks (Patch-NetVLAD's s-GC, the thesis's BoVW and transfer-learned
head, SAD, SeqSLAM) against references computed here by hand or with numpy alone on tiny
inputs — never with the module under test — so that each test fails when an equation changes."""

import math

import numpy as np
import pytest
import torch

# -- Patch-NetVLAD: rapid spatial scoring (s-GC) ---------------------------------------------

# 4 × 3 grid of windows (patch size 1), in the order (x, y) row-major over y.
GRID = np.array([[x, y] for y in range(3) for x in range(4)])


def _sgc_descriptors() -> tuple[np.ndarray, np.ndarray]:
    """Query and candidate patch descriptors (12 × 6, unit rows) made by formula: candidate
    window (x, y) shows the query window (x − 1, y) for x ≥ 1, except (3, 2), which shows (0, 0);
    the x = 0 windows show the query's x = 3 column upside down; a small perturbation on top."""
    k, d = np.arange(12)[:, None], np.arange(6)[None, :]
    q = np.sin(1.3 * k + 0.7 * d * d + 0.1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    src = [
        0 if (x, y) == (3, 2) else (4 * y + x - 1 if x >= 1 else 4 * (2 - y) + 3) for x, y in GRID
    ]
    c = q[src] + 0.05 * np.cos(2.1 * k + d)
    return q, c / np.linalg.norm(c, axis=1, keepdims=True)


# The authors' reference, QVPR/Patch-NetVLAD (commit 39ab4e4, 2024-03-13),
# patchnetvlad/tools/patch_matcher.py, PatchMatcher('spatialApproximator', [1], [1], [None],
# [GRID.T]).match([q], [c.T]) run in a scratch folder on _sgc_descriptors(): it returns
# [-5.4318181818181825] (negated so that smaller is better). Equal to 7887 / 1452 by hand below.
QVPR_SPATIAL_SCORE = 5.4318181818181825


def test_rapid_spatial_score_by_hand():
    """Patch-NetVLAD (Hausler et al., "Patch-NetVLAD: Multi-Scale Fusion of Locally-Global
    Descriptors for Place Recognition", CVPR 2021) §3.4, rapid spatial scoring: with
    d_i = c_i − q_i the grid displacement of match i and d̄ their mean,
    s = Σ_i [(x_max − |d_ix − d̄_x|)² + (y_max − |d_iy − d̄_y|)²] / n_query.
    Six matches on a 3 × 2 window grid (x_max = 2, y_max = 1): four move by (1, 0), two by
    (−2, 0): d̄ = (0, 0), residuals |d_x| = 1 (×4), 2 (×2), |d_y| = 0, so
    s = (4 · (1² + 1²) + 2 · (0² + 1²)) / 6 = 10 / 6. A y-residual case: displacements (0, 1),
    (0, 1), (0, −2), (3, 0) on x_max = 3, y_max = 2: d̄ = (3/4, 0), residuals x = (3/4, 3/4,
    3/4, 9/4), y = (1, 1, 2, 0): s = (2 · ((9/4)² + 1) + (9/4)² + (3/4)² + 4) / 8."""
    from topocli.methods.rerank.scoring import rapid_spatial_score

    q = np.array([[0, 0], [1, 0], [0, 1], [1, 1], [2, 0], [2, 1]])
    c = np.array([[1, 0], [2, 0], [1, 1], [2, 1], [0, 0], [0, 1]])
    assert rapid_spatial_score(q, c, 6, (2, 1)) == pytest.approx(10 / 6, abs=1e-12)
    assert rapid_spatial_score(c, q, 6, (2, 1)) == pytest.approx(10 / 6, abs=1e-12)  # symmetric
    assert rapid_spatial_score(q, q, 6, (2, 1)) == pytest.approx(5.0, abs=1e-12)  # all agree
    q2 = np.array([[0, 0], [1, 1], [2, 2], [0, 1]])
    c2 = q2 + np.array([[0, 1], [0, 1], [0, -2], [3, 0]])
    want = (2 * ((9 / 4) ** 2 + 1) + (9 / 4) ** 2 + (3 / 4) ** 2 + 4) / 8
    assert rapid_spatial_score(q2, c2, 8, (3, 2)) == pytest.approx(want, abs=1e-12)
    assert rapid_spatial_score(q[:0], c[:0], 6, (2, 1)) == 0.0  # no match, no evidence


def test_rapid_spatial_score_matches_the_authors_code_on_mutual_matches():
    """Patch-NetVLAD §3.3–3.4: mutual nearest neighbours of the patch descriptors, then s-GC.
    On _sgc_descriptors() 11 pairs are mutual: eight move by (1, 0), and (3, 0) → (0, 2),
    (3, 1) → (0, 1), (3, 2) → (0, 0); d̄ = (−1/11, 0); x_max = 3, y_max = 2:
    s = [8 ((21/11)² + 4) + (1/11)² + ((1/11)² + 4) + (1/11)²] / 12 = 7887 / 1452 ≈ 5.43182,
    which is also what the authors' code returns (QVPR_SPATIAL_SCORE)."""
    from topocli.methods.rerank.scoring import mutual_nearest_neighbours, rapid_spatial_score

    q, c = _sgc_descriptors()
    i, j = mutual_nearest_neighbours(q, c)
    pairs = {(int(a), int(b)) for a, b in zip(i, j, strict=True)}
    want_pairs = {(0, 1), (1, 2), (2, 3), (4, 5), (5, 6), (6, 7), (8, 9), (9, 10)}
    want_pairs |= {(3, 8), (7, 4), (11, 0)}
    assert pairs == want_pairs
    got = rapid_spatial_score(GRID[i], GRID[j], 12, (3, 2))
    assert got == pytest.approx(7887 / 1452, abs=1e-12)
    assert got == pytest.approx(QVPR_SPATIAL_SCORE, abs=1e-12)


def test_sgc_consistency_is_the_score_over_its_maximum_weighted_by_patch_size():
    """GRNN's re-ranking (the GRNN topological-localization paper, §III-B5, after
    Patch-NetVLAD) multiplies probabilities by s^g in [0, 1]: here each patch size's s-GC over
    its largest value x_max² + y_max² (every match on the mean displacement, every query patch
    matched), then weighted by the patch weights. Patch size 1 on a 4 × 3 map: 7887 / 1452 / 13
    for the _sgc_descriptors() candidate; patch size 2 (3 × 2 windows, maximum 5): 10 / 6 / 5 =
    1/3 for a candidate with the by-hand translation of the first test; a candidate equal to
    the query scores 1 on both. Weights (0.25, 0.75)."""
    from topocli.methods.rerank.verifier import GeometricVerifier, RerankConfig

    cfg = RerankConfig(patch_sizes=(1, 2), patch_weights=(0.25, 0.75), scorer="rapid")
    ver = GeometricVerifier(None, (6, 3, 4), 16.0, cfg)
    q1, c1 = _sgc_descriptors()
    q2 = np.eye(6)  # windows (0,0) (1,0) (2,0) (0,1) (1,1) (2,1): one-hot, matched one to one
    # candidate window k shows query window src[k]: (0,0)→(1,0), (1,0)→(2,0), (0,1)→(1,1),
    # (1,1)→(2,1), (2,0)→(0,0), (2,1)→(0,1): the first test's displacements
    c2 = q2[[2, 0, 1, 5, 3, 4]]
    f32 = np.float32
    ver.db = [[c1.astype(f32), c2.astype(f32)], [q1.astype(f32), q2.astype(f32)]]
    per = ver.per_scale([q1.astype(f32), q2.astype(f32)], np.array([0, 1]))
    s1 = 7887 / 1452 / 13
    assert per == pytest.approx(np.array([[s1, 1 / 3], [1.0, 1.0]]), abs=1e-6)
    cons = ver.consistency([q1.astype(f32), q2.astype(f32)], np.array([0, 1]))
    assert cons == pytest.approx([0.25 * s1 + 0.75 / 3, 1.0], abs=1e-6)


# -- the thesis's BoVW -----------------------------------------------------------------------


def _bovw(**kw):
    from topocli_bovw.localizer import BoVWConfig, BoVWLocalizer

    return BoVWLocalizer(BoVWConfig(**{"words": 2, "hidden": [3], **kw}))


def _set_vocabulary(loc, centroids: np.ndarray) -> None:
    import faiss

    loc.centroids = centroids.astype(np.float32)
    loc.index = faiss.IndexFlatL2(128)
    loc.index.add(loc.centroids)


# two words, A = 0 and B = 3 e0 + 4 e1 (|B| = 5), and descriptors 0, 3 e0, 4 e1
E = np.eye(128, dtype=np.float32)
WORD_B = 3 * E[0] + 4 * E[1]
DESCS = np.stack([0 * E[0], 3 * E[0], 4 * E[1]])


def test_bovw_encodes_an_image_by_its_mean_distance_to_each_word():
    """The indoor visual-navigation thesis (visual markers; BoVW, transfer-learned CNN and a
    pooling-free CNN for scene recognition), §5.2.2: the network's input is "an histogram of
    linear distances to those N cluster points" — here, per word, the mean Euclidean distance
    of the image's descriptors to it. Descriptors 0, 3 e0, 4 e1 against words A = 0 and
    B = 3 e0 + 4 e1: distances to A (0, 3, 4), to B (5, 4, 3): encoding (7/3, 4). The
    hard-assignment histogram (bovw:hist): nearest words A, A, B (3 < 4, 4 > 3): (2/3, 1/3)."""
    loc = _bovw()
    _set_vocabulary(loc, np.stack([0 * E[0], WORD_B]))
    assert loc._raw(DESCS) == pytest.approx([7 / 3, 4.0], abs=1e-5)
    hist = _bovw(encoding="hist")
    _set_vocabulary(hist, np.stack([0 * E[0], WORD_B]))
    assert hist._raw(DESCS) == pytest.approx([2 / 3, 1 / 3], abs=1e-6)


def test_bovw_vocabulary_and_standardisation_by_hand():
    """§5.2.2: the k-means vocabulary is fitted on all the training images' descriptors, every
    image is encoded against it; topocli then standardises each word's value over the training
    images (population standard deviation). Descriptors taking two values only, 0 and
    B = 3 e0 + 4 e1, so k-means with two words finds exactly {0, B}. Images (0, 0, B),
    (B, B, 0), (0, B, B): mean distances to 0: (5/3, 10/3, 10/3), to B: (10/3, 5/3, 5/3).
    Word 0: mean 25/9, deviations (−10/9, 5/9, 5/9), σ = √50 / 9: z = (−√2, 1/√2, 1/√2);
    word B the negation. A new image (0, B, B, B): mean distances (15/4, 5/4), standardised
    with the training mean and σ: ((15/4 − 25/9), (5/4 − 20/9)) · 9 / √50."""
    z, b = 0 * E[0], WORD_B
    images = [np.stack([z, z, b]), np.stack([b, b, z]), np.stack([z, b, b])]
    loc = _bovw(kmeans_iterations=10)
    loc._descriptors = lambda imgs: [images[int(i)] for i in imgs]  # image "i" → descriptors
    x = loc.fit_encode([0, 1, 2])
    order = np.argsort(np.linalg.norm(loc.centroids, axis=1))  # word 0 first, then word B
    assert loc.centroids[order] == pytest.approx(np.stack([z, b]), abs=1e-4)
    r = math.sqrt(2)
    want = np.array([[-r, r], [1 / r, -1 / r], [1 / r, -1 / r]])
    assert x[:, order] == pytest.approx(want, abs=1e-4)
    images.append(np.stack([z, b, b, b]))
    new = loc.encode([3])[0, order]
    sigma = math.sqrt(50) / 9
    assert new == pytest.approx([(15 / 4 - 25 / 9) / sigma, (5 / 4 - 20 / 9) / sigma], abs=1e-4)


def test_bovw_dense_sift_takes_cells_on_a_fixed_grid_8_pixels_apart():
    """§5.2.2: no detector; SIFT descriptors of 16 × 16 cells whose centres are 8 pixels
    apart. On a 32 × 40 image, whole cells inside: centres x = 8, 16, 24, 32 and y = 8, 16,
    24, row by row. A bright dot at (32, 24) shows in the last cell's descriptor and not in
    the first's, 24 pixels away (outside its 16 × 16 cell)."""
    from topocli_bovw.localizer import dense_sift

    grey = np.zeros((32, 40), np.uint8)
    grey[23:26, 31:34] = 255
    got = dense_sift(grey, step=8, cell=16)
    assert got.shape == (12, 128)
    assert np.abs(got[11]).sum() > 0 and np.abs(got[0]).sum() == 0
    assert np.abs(got[4]).sum() == 0 and np.abs(got[8]).sum() == 0  # (8, 16), (8, 24): 24 px left


def test_bovw_sift_describes_a_16_pixel_cell_not_a_wider_window():
    """The thesis's descriptor is a 16 × 16 cell ("each point is analyzed by a 16x16 cell
    grid": 4 × 4 cells of 4 pixels, 8 orientations): noise from 20 pixels out (beyond the cell,
    the pyramid's blur and the half-bin soft binning) leaves it unchanged; a pattern inside it
    changes it. An OpenCV key point of size 16 spans 96 pixels: the same noise changes that."""
    import cv2
    from topocli_bovw.localizer import dense_sift

    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.integers(0, 256, (161, 161), dtype=np.uint8), (0, 0), 2)

    def cell_80(im):  # centres 8, 80, 152 each way: the grid's middle cell is (80, 80)
        return dense_sift(im, step=72, cell=16)[4]

    far = img.copy()
    ring = np.ones(img.shape, bool)
    ring[60:101, 60:101] = False
    far[ring] = rng.integers(0, 256, img.shape, dtype=np.uint8)[ring]
    assert np.array_equal(cell_80(far), cell_80(img))
    near = img.copy()
    near[76:84, 76:84] = 255 - near[76:84, 76:84]
    assert not np.array_equal(cell_80(near), cell_80(img))
    sift = cv2.SIFT_create()
    wide = [sift.compute(im, [cv2.KeyPoint(80.0, 80.0, 16.0)])[1][0] for im in (img, far)]
    assert not np.array_equal(*wide)


def test_bovw_network_is_fully_connected_with_leaky_relu():
    """§5.2.3: inputs = the words, one or two fully connected hidden layers with the leaky ReLU
    f(x) = max(αx, x), one output per place (softmax). Two words, hidden (2), two places, hand
    weights W1 = [[1, 0], [0, −1]], b1 = 0, W2 = I, b2 = (0, 1): x = (3, 2) gives hidden
    (3, max(−0.02, −2)) = (3, −0.02), logits (3, 0.98); log-softmax subtracts
    log(e³ + e^0.98)."""
    loc = _bovw(hidden=[2], slope=0.01)
    net = loc.make_net(2, 2)
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(2, 2), (2, 2)]
    with torch.no_grad():
        linears[0].weight.copy_(torch.tensor([[1.0, 0.0], [0.0, -1.0]]))
        linears[0].bias.zero_()
        linears[1].weight.copy_(torch.eye(2))
        linears[1].bias.copy_(torch.tensor([0.0, 1.0]))
    loc.net = net.eval()
    logits = np.array([3.0, 0.98])
    want = logits - math.log(math.exp(3.0) + math.exp(0.98))
    assert loc.log_probs(np.array([[3.0, 2.0]], np.float32))[0] == pytest.approx(want, abs=1e-5)
    two = _bovw(hidden=[5, 4]).make_net(7, 3)
    sizes = [(m.in_features, m.out_features) for m in two if isinstance(m, torch.nn.Linear)]
    assert sizes == [(7, 5), (5, 4), (4, 3)]


# -- the thesis's transfer-learned head ------------------------------------------------------


class _FakeBackbone(torch.nn.Module):
    """Stands for the frozen pretrained CNN: its last stage ("head") is 2 · image / 255, so its
    pooled features are twice each channel's mean; one parameter that must not be trained."""

    stage_names = ["stem", "head"]

    def __init__(self):
        super().__init__()
        self.scale = torch.nn.Parameter(torch.tensor(2.0))

    def preprocess(self, images):
        return torch.as_tensor(np.asarray(images), dtype=torch.float32).permute(0, 3, 1, 2) / 255

    def forward_stages(self, x, stages):
        return {"head": self.scale * x}


def _transfer(**kw):
    from topocli_transfer.localizer import TransferConfig, TransferLocalizer

    loc = TransferLocalizer(TransferConfig(**kw))
    loc._model, loc._model_key = _FakeBackbone(), (loc.config.backbone, loc.config.weights)
    return loc


def test_transfer_head_is_250_relu_units_then_the_places():
    """The thesis §5.3.3: the pretrained CNN up to its last convolution, then "a hidden fully
    connected hidden layer, with 250 hidden units, and our output layer. The hidden layer uses
    the RELU activation function". 1,280 pooled features, 5 places: 1280·250 + 250 weights in
    the hidden layer, 250·5 + 5 in the output. Hand weights on 3 features, 2 hidden units,
    2 places: W1 = [[1, 1, 0], [0, −1, 0]], b1 = (0, 0.5), W2 = [[1, 2], [−1, 0]], b2 = 0;
    x = (1, 2, 9): hidden ReLU(3, −1.5) = (3, 0) (a leaky unit would give −0.015), logits
    (3, −3)."""
    loc = _transfer()
    net = loc.make_net(1280, 5)
    linears = [m for m in net.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(1280, 250), (250, 5)]
    assert sum(p.numel() for p in net.parameters()) == 1280 * 250 + 250 + 250 * 5 + 5
    small = _transfer(hidden=2)
    net = small.make_net(3, 2)
    first, second = [m for m in net.modules() if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        first.weight.copy_(torch.tensor([[1.0, 1.0, 0.0], [0.0, -1.0, 0.0]]))
        first.bias.copy_(torch.tensor([0.0, 0.5]))
        second.weight.copy_(torch.tensor([[1.0, 2.0], [-1.0, 0.0]]))
        second.bias.zero_()
    small.net = net.eval()
    want = np.array([3.0, -3.0]) - math.log(math.exp(3.0) + math.exp(-3.0))
    got = small.log_probs(np.array([[1.0, 2.0, 9.0]], np.float32))[0]
    assert got == pytest.approx(want, abs=1e-5)


def test_transfer_encodes_the_pooled_last_convolution_and_trains_only_the_head():
    """§5.3.3: the pretrained parameters are kept, "only train our final hidden and output
    layer's weight". The input of the head is the last convolution averaged over the image:
    with the stand-in backbone (2 · image / 255), an image whose red channel is 51 on the left
    half and 0 on the right, green 255, blue 0 encodes to (2 · 25.5, 2 · 255, 0) / 255 =
    (0.2, 2, 0). Fitting changes the head and leaves the backbone's parameter at 2."""
    loc = _transfer(hidden=4, epochs=3, augment=0)
    img = np.zeros((4, 6, 3), np.uint8)
    img[:, :3, 0] = 51
    img[:, :, 1] = 255
    assert loc.encode([img])[0] == pytest.approx([0.2, 2.0, 0.0], abs=1e-6)
    other = np.full((4, 6, 3), 200, np.uint8)
    loc.fit_images([img, other], [0, 1], 2)
    assert loc._model.scale.item() == 2.0
    assert {id(p) for p in loc.net.parameters()}.isdisjoint(id(p) for p in loc._model.parameters())
    with torch.random.fork_rng(devices=[]):  # the same seeded initial head
        torch.manual_seed(loc.seed)
        before = _transfer(hidden=4).make_net(3, 2)
    changed = [
        not torch.equal(a, b)
        for a, b in zip(before.parameters(), loc.net.parameters(), strict=True)
    ]
    assert all(changed)


# -- SAD (SeqSLAM's front end) ---------------------------------------------------------------


def _grey_rgb(v: np.ndarray) -> np.ndarray:
    """An RGB image with R = G = B = v (OpenCV's grey conversion then gives v exactly)."""
    return np.repeat(v.astype(np.uint8)[:, :, None], 3, axis=2)


def _thumb_ref(grey: np.ndarray, out_hw: tuple[int, int], patch: int) -> np.ndarray:
    """By numpy: area average over integer blocks, then each patch to zero mean and unit
    (population) standard deviation."""
    h, w = out_hw
    fy, fx = grey.shape[0] // h, grey.shape[1] // w
    small = grey.astype(np.float64).reshape(h, fy, w, fx).mean(axis=(1, 3))
    out = np.empty_like(small)
    for y in range(0, h, patch):
        for x in range(0, w, patch):
            b = small[y : y + patch, x : x + patch]
            out[y : y + patch, x : x + patch] = (b - b.mean()) / max(b.std(), 1e-6)
    return out.ravel()


def test_sad_thumbnail_is_area_downsampled_and_patch_normalised_by_hand():
    """SeqSLAM (Milford & Wyeth, ICRA 2012) §III-A: images are reduced to a low resolution and
    patch normalised. An 8 × 8 grey image whose 2 × 2 blocks hold constant values becomes a
    4 × 4 thumbnail of those values; the top-left 2 × 2 patch (0, 2; 4, 6) has mean 3 and
    population σ = √5: (−3, −1; 1, 3) / √5. A flat patch gives zeros (σ floored), not NaN."""
    from topocli_sad import SadConfig, thumbnail

    small = np.array([[0, 2, 10, 10], [4, 6, 10, 10], [1, 1, 9, 0], [1, 3, 0, 9]], float)
    grey = np.kron(small, np.ones((2, 2)))
    got = thumbnail(_grey_rgb(grey), SadConfig(width=4, height=4, patch=2)).reshape(4, 4)
    s5 = math.sqrt(5)
    assert got[:2, :2] == pytest.approx(np.array([[-3, -1], [1, 3]]) / s5, abs=1e-5)
    assert got[:2, 2:] == pytest.approx(np.zeros((2, 2)), abs=1e-6)
    # (1, 1; 1, 3): mean 1.5, σ = √0.75; (9, 0; 0, 9): mean 4.5, σ = 4.5
    s = math.sqrt(0.75)
    assert got[2:, :2] == pytest.approx(np.array([[-0.5, -0.5], [-0.5, 1.5]]) / s, abs=1e-5)
    assert got[2:, 2:] == pytest.approx(np.array([[1, -1], [-1, 1]]), abs=1e-5)
    rgb = np.random.default_rng(0).integers(0, 256, (16, 24), dtype=np.uint8)
    got = thumbnail(_grey_rgb(rgb), SadConfig(width=6, height=4, patch=2))
    assert got == pytest.approx(_thumb_ref(rgb, (4, 6), 2), abs=1e-4)


def test_sad_score_is_minus_the_mean_absolute_difference():
    """SeqSLAM Eq. (1): D = (1 / (R_x R_y)) Σ_x,y |p^q_xy − p^r_xy| between patch-normalised
    thumbnails; the backend scores −D (higher better). Three references; the query is
    reference 1 brightened and contrast-stretched (the patch normalisation removes it), so its
    SAD is 0; the others are compared with numpy's thumbnails."""
    from topocli_sad import SadConfig, SadLocalizer

    from topocli.data.model import Frame

    rng = np.random.default_rng(3)
    refs = [rng.integers(20, 120, (16, 16)) for _ in range(3)]

    class _Views:
        n_micro = 3

        def load_view(self, i, modality):
            assert modality == "rgb"
            return _grey_rgb(refs[i])

    loc = SadLocalizer(SadConfig(width=8, height=8, patch=4))
    loc.prepare(_Views())
    query = 2 * refs[1] + 10
    pred = loc.step(Frame(rgb=_grey_rgb(query)))
    tq = _thumb_ref(query, (8, 8), 4)
    want = [-np.abs(_thumb_ref(r, (8, 8), 4) - tq).mean() for r in refs]
    assert want[1] == pytest.approx(0.0, abs=1e-5)
    assert pred.scores == pytest.approx(want, abs=1e-4)
    assert pred.ranking[0] == 1


# -- SeqSLAM: contrast enhancement and the sequence search -----------------------------------


def _enhance_ref(d: np.ndarray, window: int) -> np.ndarray:
    """Eq. (3) by loops: (D_i − mean) / sample std over references i − window//2 … i +
    window//2, clipped at the ends; window 0 leaves D as it is."""
    if window == 0:
        return d.astype(np.float64)
    half = window // 2
    out = np.empty(len(d))
    for i in range(len(d)):
        w = d[max(0, i - half) : i + half + 1].astype(np.float64)
        out[i] = (d[i] - w.mean()) / max(w.std(ddof=1), 1e-12)
    return out


def _seq_ref(rows: np.ndarray, length, velocities, window) -> np.ndarray:
    """Sequence score of every reference at the last row: minus the smallest sum, over the
    velocities, of the enhanced differences on the line ending at (last frame, i) and reaching
    back min(frames, length) frames, m frames back at reference i − round(v m) (half away from
    zero), held at the ends of the references."""
    enhanced = [_enhance_ref(r, window) for r in rows]
    t, n = len(rows) - 1, rows.shape[1]
    out = np.empty(n)
    for i in range(n):
        sums = []
        for v in velocities:
            total = 0.0
            for m in range(min(t + 1, length)):
                back = int(math.copysign(math.floor(abs(v) * m + 0.5), v))
                total += enhanced[t - m][min(max(i - back, 0), n - 1)]
            sums.append(total)
        out[i] = -min(sums)
    return out


def test_seqslam_contrast_enhancement_and_search_by_hand():
    """SeqSLAM (Milford & Wyeth, "SeqSLAM: Visual route-based navigation for sunny summer days
    and stormy winter nights", ICRA 2012) Eq. (3): D̂_i = (D_i − D̄_l) / σ_l over a local window
    of references; Eqs. (4)–(5): a line's score S is the sum of D̂ along it, the best line the
    smallest S. Window 2 (i − 1 … i + 1), sample σ: (0, 1, 0, 1) enhances to (−a, b, −b, a),
    a = 1/√2, b = 2/√3; (1, 0, 1, 0) to its negation. Frames (0,1,0,1), (1,0,1,0), (0,1,0,1),
    velocity 1, length 3, lines ending at reference i held at reference 0:
    S = (−a, b, −2b − a, a + 2b); scores −S, best reference 2 at 2b + a ≈ 3.0165."""
    from topocli.methods.temporal.seqslam import SeqConfig, SequenceMatcher, contrast_enhance

    a, b = 1 / math.sqrt(2), 2 / math.sqrt(3)
    assert contrast_enhance(np.array([0.0, 1, 0, 1]), 2) == pytest.approx([-a, b, -b, a])
    rows = np.array([[0.0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1]])
    m = SequenceMatcher(SeqConfig(length=3, window=2, v_min=1.0, v_max=1.0, n_velocities=1))
    out = [m.push(r) for r in rows][-1]
    assert out == pytest.approx([a, -b, 2 * b + a, -a - 2 * b], abs=1e-12)
    assert int(np.argmax(out)) == 2


def test_seqslam_velocity_sweep_picks_the_smallest_sum():
    """Eqs. (4)–(5): the velocity sweep keeps, per reference, the line with the smallest
    difference sum. 4 frames × 8 references (no enhancement), a route at 2 references per
    frame ending at reference 6 (differences 0 on it, 1 elsewhere): at v = 1 reference 6 sums
    0 + 1 + 1 + 1 = 3, at v = 2 it sums 0; searching v ∈ {1, 2} scores it 0, the best.
    Velocity 0.5 rounds m · 0.5 half away from zero: m = 1 → 1 reference back, m = 2 → 1,
    m = 3 → 2."""
    from topocli.methods.temporal.seqslam import SeqConfig, SequenceMatcher

    d = np.ones((4, 8))
    d[np.arange(4), [0, 2, 4, 6]] = 0.0
    one = SequenceMatcher(SeqConfig(length=4, window=0, v_min=1.0, v_max=1.0, n_velocities=1))
    assert [one.push(r) for r in d][-1][6] == -3.0
    both = SequenceMatcher(SeqConfig(length=4, window=0, v_min=1.0, v_max=2.0, n_velocities=2))
    out = [both.push(r) for r in d][-1]
    assert out[6] == 0.0 and int(np.argmax(out)) == 6
    assert out == pytest.approx(_seq_ref(d, 4, [1.0, 2.0], 0), abs=1e-12)
    # v = 0.5: lines ending at 3 visit 3, 2, 2, 1 (frames 3, 2, 1, 0)
    half = np.ones((4, 5))
    half[[3, 2, 1, 0], [3, 2, 2, 1]] = 0.0
    slow = SequenceMatcher(SeqConfig(length=4, window=0, v_min=0.5, v_max=0.5, n_velocities=1))
    out = [slow.push(r) for r in half][-1]
    assert out[3] == 0.0 and int(np.argmax(out)) == 3


@pytest.mark.parametrize(
    "length, v_min, v_max, n_v, window, reverse",
    [(5, 0.8, 1.25, 5, 10, False), (4, 0.5, 2.0, 4, 4, True), (3, 1.0, 1.0, 1, 3, False)],
)
def test_seqslam_equals_an_independent_numpy_search(length, v_min, v_max, n_v, window, reverse):
    """The streaming search against _seq_ref (Eq. (3) enhancement and the velocity sweep
    written here by loops), on random difference matrices, at several frames."""
    from topocli.methods.temporal.seqslam import SeqConfig, SequenceMatcher

    cfg = SeqConfig(length, v_min, v_max, n_v, window, reverse)
    v = np.array([v_min + k * (v_max - v_min) / max(n_v - 1, 1) for k in range(n_v)])
    vel = np.concatenate([v, -v]) if reverse else v
    d = np.random.default_rng(5).random((9, 17))
    m = SequenceMatcher(cfg)
    for t, row in enumerate(d):
        got = m.push(row)
        assert got == pytest.approx(_seq_ref(d[: t + 1], length, vel, window), abs=1e-9), t
