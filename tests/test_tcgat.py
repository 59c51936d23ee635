"""The TC-GAT paper's blocks (002_cfd69b13c0f1f8ed.txt): the noise filter module, deformable
cross-attention, the shared fusion block and time-constrained graph attention."""

import math

import pytest
import torch
from torch.nn import functional as F

from topocli.nn.tcgat import DeformableCrossAttention, NoiseFilter, SharedFusionBlock, tc_gat


def test_noise_filter_weights_lie_in_0_1_and_scale_the_depth_features():
    torch.manual_seed(0)
    nfm = NoiseFilter()
    fd = torch.randn(2, 16, 9, 11) * 5
    w = nfm.weights(fd)
    assert w.shape == (2, 1, 9, 11) and (w > 0).all() and (w < 1).all()
    assert torch.allclose(nfm(fd), w * fd)
    # Eq. (1) by hand: the convolution sees [max − min; mean − min] along the channels
    x = torch.cat(
        [
            fd.amax(1, keepdim=True) - fd.amin(1, keepdim=True),
            fd.mean(1, keepdim=True) - fd.amin(1, keepdim=True),
        ],
        1,
    )
    assert torch.allclose(w, torch.sigmoid(nfm.conv(x)))
    assert nfm.conv.kernel_size == (7, 7)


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
    equal = torch.ones(5, 5) - torch.eye(5)
    assert torch.allclose(tc_gat(v, None, gaps=equal), tc_gat(v, t, use_time=False), atol=1e-6)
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
