"""``mlf``: the graph localizers' own input features, compared by cosine — no network.

The MAV paper's features (Felicioni et al., "Vision-based Topological Localization for MAVs"
§III-B1): the blocks of a CNN, each average pooled to 4 × 4, flattened, concatenated, and projected
by a PCA to 512 dimensions fitted on the training graphs' node images (§III-C2). GRNN, GOLN and
ST-GLN consume exactly these vectors (``x`` for micro nodes, ``u`` for the frame); this backend
ranks the micro nodes by the cosine of ``u`` and ``x``. It is the cheapest test of what the networks
add: if a learned graph localizer does not beat this row on unseen scenes, its network
adds nothing there.

Variants: ``mlf:map`` fits the PCA on each map's own node images instead (training-free, as
``netvlad:kmeans`` fits its clusters), ``mlf:last`` uses the last block only (Table II's "no
MLF" input), ``mlf:l2`` L2-normalises the concatenated vector before the PCA (the paper
normalises neither before nor after), ``mlf:raw`` skips the PCA. The cosine itself normalises
after the PCA.
"""

from __future__ import annotations

from topocli.api import BackendCard, lazy_attributes

__all__ = ["CARD", "MLFConfig", "MLFLocalizer"]

CARD = BackendCard(
    name="mlf",
    variants={
        "map": {"pca_on": "map"},
        "last": {"mlf": False},
        "l2": {"normalize": "l2"},
        "raw": {"feature_dim": 0},
    },
    modalities=frozenset({"rgb"}),
    trainable=True,
    temporal=False,
)

__getattr__ = lazy_attributes(__name__, ".localizer")
