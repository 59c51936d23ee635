"""NetVLAD pooling on a tiny hand-computed case, and the ranking loss."""

import numpy as np
import pytest
import torch

from topocli.methods.layers.netvlad import NetVLAD, kmeans_centroids, triplet_ranking_loss


def test_netvlad_three_features_two_clusters_matches_the_formula():
    # Three 2-D local features (already unit norm) on a 1 x 3 map, two clusters.
    x = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]]).T.reshape(1, 2, 1, 3)
    layer = NetVLAD(num_clusters=2, dim=2, alpha=1.0)
    c = np.array([[1.0, 0.0], [0.0, 1.0]])
    layer.init_from_centroids(c)
    # By hand: logits_k(x) = 2 c_k.x - |c_k|^2, soft-max over k.
    feats = np.array([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]])
    logits = 2 * feats @ c.T - (c * c).sum(1)
    a = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    v = np.stack([(a[:, k : k + 1] * (feats - c[k])).sum(0) for k in range(2)])  # Eq. (2)
    v /= np.linalg.norm(v, axis=1, keepdims=True)  # intra-normalisation
    v = v.reshape(-1) / np.linalg.norm(v)
    got = layer(x).detach().numpy()[0]
    assert np.allclose(got, v, atol=1e-6)
    assert np.isclose(np.linalg.norm(got), 1.0)


def test_netvlad_is_invariant_to_descriptor_order_and_scale():
    torch.manual_seed(0)
    layer = NetVLAD(num_clusters=4, dim=8, alpha=10.0)
    layer.init_from_centroids(np.random.default_rng(0).normal(size=(4, 8)))
    x = torch.randn(1, 8, 3, 5)
    perm = x.flatten(2)[:, :, torch.randperm(15)].reshape(1, 8, 3, 5)
    assert torch.allclose(layer(x), layer(perm), atol=1e-5)
    assert torch.allclose(layer(x), layer(3.0 * x), atol=1e-5)  # input L2-normalisation


def test_kmeans_finds_separated_clusters():
    rng = np.random.default_rng(0)
    centres = np.eye(6)[:3] * 5
    pts = np.concatenate([c + 0.05 * rng.normal(size=(50, 6)) for c in centres])
    got = kmeans_centroids(pts, 3)
    got /= np.linalg.norm(got, axis=1, keepdims=True)
    assert sorted(np.argmax(np.abs(got), axis=1).tolist()) == [0, 1, 2]


def test_triplet_ranking_loss():
    q = torch.tensor([[1.0, 0.0]])
    pos = torch.tensor([[[0.9, 0.1], [0.0, 1.0]]])
    far = torch.tensor([[[-1.0, 0.0]]])
    near = torch.tensor([[[1.0, 0.05]]])
    assert triplet_ranking_loss(q, pos, far).item() == pytest.approx(0.0)
    # Best positive at squared distance 0.02; negative at 0.0025 -> 0.02 + 0.1 - 0.0025.
    assert triplet_ranking_loss(q, pos, near).item() == pytest.approx(0.1175, abs=1e-6)


def test_the_assignment_starts_as_the_papers_kmeans_initialisation():
    """w_k = 2α ĉ_k and b_k = −α‖ĉ_k‖² = −α for the unit-norm centroids ĉ_k, so that
    w_kᵀx + b_k = −α‖x − ĉ_k‖² + const for unit x: the soft assignment of the nearest centroid."""
    from topocli.methods.layers.netvlad import NetVLAD

    layer = NetVLAD(num_clusters=3, dim=4, alpha=10.0)
    c = np.array([[3.0, 0, 0, 0], [0, 2.0, 0, 0], [1.0, 1.0, 0, 0]], np.float32)
    layer.init_from_centroids(c)
    unit = c / np.linalg.norm(c, axis=1, keepdims=True)
    assert np.allclose(layer.centroids.detach().numpy(), unit)
    assert np.allclose(layer.conv.weight.detach().numpy()[:, :, 0, 0], 20.0 * unit)
    assert np.allclose(layer.conv.bias.detach().numpy(), [-10.0, -10.0, -10.0])


def test_kmeans_clusters_directions_whatever_the_lengths():
    """Descriptors are L2-normalised before k-means: three directions at lengths 1 to 100 give
    three unit centroids along them."""
    from topocli.methods.layers.netvlad import kmeans_centroids

    rng = np.random.default_rng(0)
    dirs = np.eye(3, 5, dtype=np.float32)
    x = np.concatenate([dirs[k] * rng.uniform(1, 100, (50, 1)) for k in range(3)])
    x += rng.normal(0, 0.01, x.shape).astype(np.float32)
    c = kmeans_centroids(x, 3, seed=1)
    assert np.allclose(np.linalg.norm(c, axis=1), 1.0, atol=1e-3)
    assert sorted(np.abs(c @ dirs.T).argmax(1).tolist()) == [0, 1, 2]
