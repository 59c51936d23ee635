"""``stgln``: an ST-GLN-like localizer (Niwa et al., IROS 2022), as the MAV paper (Felicioni et al.,
"Vision-based Topological Localization for MAVs", §IV-B) ran it: a graph-convolutional LSTM — the
structured sequence model of Seo et al. (ICONIP 2018), LSTM gates computed by Chebyshev graph
convolutions — that carries a state over the frames of a sequence and gives, per frame, the closest
node of the graph.

Per frame k and micro node i the GCLSTM's input is [x_i; u_k; x_i ⊙ u_k]: the node's image
features, the frame's, and their product (the MAV paper does not say how ST-GLN combines the
two; the product lets a gate see their agreement directly). Features are the last block of the
backbone, globally average-pooled (the MAV paper: ST-GLN encodes observations with the last layer
of a ResNet), projected by PCA to ``feature_dim``. The hidden state goes through dropout and a
linear layer to one logit per micro node; softmax over the graph.

Because the frame enters every node the same way, the input convolution splits (L̃ is block-
diagonal, u constant over a graph): Σ_k T_k [x; u; x ⊙ u] W_k = Σ_k T_k x W_k^x + (T_k 1)(u W_k^u)
+ (T_k x ⊙ u) W_k^p, so T_k x, T_k 1 and the x term are computed once per graph.

What the papers leave open and we chose (``STGLNConfig``): hidden size 256, Chebyshev order
K = 3 on the micro graph of :func:`topocli.methods.layers.graph.micro_adjacency_scipy`, PCA to 256, dropout
0.2, and the training of the MAV paper's §III-C2 (GRNN's).
"""

from __future__ import annotations

from topocli.api import BackendCard, lazy_attributes

__all__ = ["CARD", "STGLNConfig", "STGLN", "STGLNLocalizer"]

CARD = BackendCard(
    name="stgln",
    modalities=frozenset({"rgb"}),
    trainable=True,
    temporal=True,
)

__getattr__ = lazy_attributes(__name__, ".localizer")
