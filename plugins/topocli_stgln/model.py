"""Graph-convolutional recurrent layers: Chebyshev graph convolution (Defferrard et al., NeurIPS
2016) and the graph-convolutional LSTM of Seo et al. (ICONIP 2018, "Structured Sequence
Modeling with Graph Convolutional Recurrent Networks", model 2), the GCLSTM that ST-GLN builds
on.

Chebyshev convolution of order K on a rescaled Laplacian L̃ (``GraphBatch.cheb_op``):

    y = Σ_{k<K} T_k(L̃) x W_k + b,   T_0 x = x, T_1 x = L̃ x, T_k x = 2 L̃ T_{k−1} x − T_{k−2} x

GCLSTM (the LSTM of Graves 2013 with peepholes, every product by W replaced by a Chebyshev
convolution; ⊙ element-wise):

    i = σ(W_xi ∗ x + W_hi ∗ h + w_ci ⊙ c + b_i)
    f = σ(W_xf ∗ x + W_hf ∗ h + w_cf ⊙ c + b_f)
    c' = f ⊙ c + i ⊙ tanh(W_xc ∗ x + W_hc ∗ h + b_c)
    o = σ(W_xo ∗ x + W_ho ∗ h + w_co ⊙ c' + b_o)
    h' = o ⊙ tanh(c')
"""

from __future__ import annotations

import torch
from torch import nn


def chebyshev_basis(x: torch.Tensor, lap: torch.Tensor, k: int) -> list[torch.Tensor]:
    """[T_0(L̃) x, …, T_{k−1}(L̃) x] for a sparse L̃ (N × N) and x (N × D)."""
    out = [x]
    if k > 1:
        out.append(torch.sparse.mm(lap, x))
    for _ in range(2, k):
        out.append(2.0 * torch.sparse.mm(lap, out[-1]) - out[-2])
    return out


class ChebConv(nn.Module):
    """Σ_k T_k(L̃) x W_k + b, one bias-free linear map per order (as PyTorch Geometric's
    ``ChebConv`` lays out its weights: ``lins.k.weight``, ``bias``)."""

    def __init__(self, d_in: int, d_out: int, k: int = 3, bias: bool = True):
        super().__init__()
        if k < 1:
            raise ValueError("Chebyshev order K must be >= 1")
        self.k = k
        self.lins = nn.ModuleList(nn.Linear(d_in, d_out, bias=False) for _ in range(k))
        self.bias = nn.Parameter(torch.zeros(d_out)) if bias else None

    def combine(self, basis: list[torch.Tensor]) -> torch.Tensor:
        """Σ_k basis[k] W_k + b for a precomputed basis (one stacked product)."""
        w = torch.cat([lin.weight for lin in self.lins], dim=1)  # d_out × K·d_in
        y = torch.cat(basis, dim=1) @ w.T
        return y + self.bias if self.bias is not None else y

    def forward(self, x: torch.Tensor, lap: torch.Tensor) -> torch.Tensor:
        return self.combine(chebyshev_basis(x, lap, self.k))


class GConvLSTM(nn.Module):
    """Seo et al.'s GCLSTM cell over a graph; the state is (h, c), each N × hidden, and ``None``
    is the zero state of a new sequence."""

    def __init__(self, d_in: int, hidden: int, k: int = 3):
        super().__init__()
        self.hidden = hidden
        self.conv_x = ChebConv(d_in, 4 * hidden, k)  # gates i, f, c, o, with their biases
        self.conv_h = ChebConv(hidden, 4 * hidden, k, bias=False)
        self.peep = nn.Parameter(torch.zeros(3, hidden))  # w_ci, w_cf, w_co
        nn.init.uniform_(self.peep, -0.1, 0.1)

    def cell(
        self,
        gx: torch.Tensor,
        state: tuple[torch.Tensor, torch.Tensor] | None,
        lap: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One step from the input's gate pre-activations ``gx`` = W_x ∗ x + b (N × 4·hidden)."""
        if state is None:
            g, c = gx, None
        else:
            h, c = state
            g = gx + self.conv_h(h, lap)
        gi, gf, gc, go = g.split(self.hidden, dim=1)
        if c is None:  # c = 0: peepholes and the forget gate contribute nothing
            c1 = torch.sigmoid(gi) * torch.tanh(gc)
        else:
            i = torch.sigmoid(gi + self.peep[0] * c)
            f = torch.sigmoid(gf + self.peep[1] * c)
            c1 = f * c + i * torch.tanh(gc)
        o = torch.sigmoid(go + self.peep[2] * c1)
        return o * torch.tanh(c1), c1

    def forward(
        self,
        x: torch.Tensor,
        lap: torch.Tensor,
        state: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.cell(self.conv_x(x, lap), state, lap)
