"""``goln``: a GOLN-like graph-network localizer, as the MAV paper (Felicioni et al., "Vision-based
Topological Localization for MAVs", §IV-B) adapted GOLN (Felicioni et al., ICAR 2021) for its
comparison.

GOLN localizes with a graph network in the style of Battaglia et al. 2018 (edge, node and global
blocks) over a map graph; the MAV paper drops GOLN's object-based map ("we do not assume the
availability of a 3D object detector") and runs it on the same topological graph and training
data as GRNN. Here, per frame and with no state between frames:

- node attributes: each micro node's image features (MLF + PCA to 512, as GRNN's — the inputs
  the MAV paper's adaptation would share; GOLN's own object features are not available);
- edge attributes: the geometry of each micro-graph edge (:func:`topocli_goln.model.edge_geometry`);
- global attribute: the current frame's features;
- encode (one MLP each) → ``blocks`` full graph-network blocks with residual connections →
  a node decoder MLP → one logit per micro node → softmax over the graph.

What the papers leave open and we chose (``GOLNConfig``): latent size 128, hidden size 256, two
message-passing blocks, mean aggregators, dropout 0.2, and the training of §III-C2 (GRNN's).

That graph network is the variant ``goln:gn``. The default ``goln`` is **the row as the MAV
paper reports it**: its Table I GOLN row equals, digit for digit, its own Table II row without
MLF, TC and GC (Tr-T 0.64 / 0.84, Tr-A 0.49 / 0.72, Test 0.38 / 0.62, Test-Ph 0.43 / 0.72), i.e.
the paper's GOLN is its GRNN spatial network (Alg. 1–3) on last-block features, per frame, with
no re-ranking — ``network = "paper"`` builds exactly that (the GRNN network of
``topocli.methods.layers.grnn`` with ``temporal=False``), so that the comparison's GOLN row means what
the paper's means.
"""

from __future__ import annotations

from topocli.api import BackendCard, lazy_attributes

__all__ = ["CARD", "GOLNConfig", "GOLN", "GOLNLocalizer"]

CARD = BackendCard(
    name="goln",
    variants={"gn": {"network": "gn"}},
    modalities=frozenset({"rgb"}),
    trainable=True,
    temporal=False,
)

__getattr__ = lazy_attributes(__name__, ".localizer")
