"""Semantic scene graphs (S2G) with bearing-range-semantic node codes, as in §3.1 of
Yoshida et al., "Classification and Embedding of Semantic Scene Graphs for Active Cross-Domain
Self-Localization".

From a per-pixel class image:

1. the classes are re-categorised into the S2G paper's seven categories (``sky``, ``tree``,
   ``building``, ``pole``, ``road``, ``sign``, ``other``) by a table: the S2G paper's own from the
   Cityscapes labels (:data:`CITYSCAPES_TABLE`, for a user's segmenter trained on Cityscapes) or
   the indoor analogue for topocli's simulator classes (:data:`INDOOR_TABLE`);
2. connected regions of one category (4-connected, ``skimage.measure.label``: the S2G paper's
   flood fill) become the nodes; regions below ``min_area`` (the S2G paper's 100 px of a 616 × 808
   image, scaled to the image's area) are dropped, and with region merging (RM) those below
   ``merge_area`` (the S2G paper's 1,000 px, scaled) are too — the S2G paper "removes" them, so their
   pixels belong to no node;
3. two nodes share an edge when their regions touch (4-neighbouring pixels);
4. each node gets a bearing cell (its centroid on a 3 × 3 grid over the image), a range bin from
   its area ("short" above 150 K px, "medium" 50 K–150 K, "long" below, scaled from 616 × 808)
   and its category; together the 7 × 3 × 9 = 189-valued BRS code (one byte a node).

Node features (:func:`node_features`): ``brs`` — the 189-d one-hot of the code (the S2G paper's
descriptor), ``s`` — the 7-d category one-hot (Table 1's "S"), ``b-r-s`` — the 9 + 3 + 7 = 19-d
3-hot concatenation (Table 2's "B-R-S regions"). ``image`` topology (Table 2's "BRS image") is a
one-node graph whose feature is the histogram of the regions' features.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CATEGORIES = ("sky", "tree", "building", "pole", "road", "sign", "other")
N_CATEGORIES = len(CATEGORIES)
N_RANGES = 3  # short (large area), medium, long (small area)
GRID = 3  # bearing: a GRID × GRID grid of cells over the image
N_BEARINGS = GRID * GRID
N_CODES = N_CATEGORIES * N_RANGES * N_BEARINGS  # 189
PAPER_PIXELS = 616 * 808  # the image size the S2G paper's pixel thresholds are given for

# The S2G paper's table (§3.1): Cityscapes train ids 0..18 → categories.
CITYSCAPES_LABELS = (
    "road", "sidewalk", "building", "wall", "fence", "pole", "traffic light", "traffic sign",
    "vegetation", "terrain", "sky", "person", "rider", "car", "truck", "bus", "train",
    "motorcycle", "bicycle",
)  # fmt: skip
CITYSCAPES_TABLE = {
    "sky": "sky",
    "vegetation": "tree",
    "building": "building",
    "pole": "pole",
    "road": "road",
    "sidewalk": "road",
    "traffic light": "sign",
    "traffic sign": "sign",
}  # every other label: "other"

# topocli's simulator classes (topocli.sim.scene.CLASSES) → the S2G paper's categories, by role: the
# open space above (ceiling, beyond the far plane) for the sky, plants for trees, walls for
# buildings, lamps for poles, the floor for the road, doors and pictures (the distinctive,
# sign-like landmarks) for signs, furniture and objects for the others.
INDOOR_LABELS = (
    "none", "wall", "floor", "ceiling", "door", "table", "chair", "shelf", "cabinet", "plant",
    "lamp", "picture", "other",
)  # fmt: skip
INDOOR_TABLE = {
    "none": "sky",
    "ceiling": "sky",
    "plant": "tree",
    "wall": "building",
    "lamp": "pole",
    "floor": "road",
    "door": "sign",
    "picture": "sign",
}  # every other class: "other"

TABLES = {
    "indoor": (INDOOR_LABELS, INDOOR_TABLE),
    "cityscapes": (CITYSCAPES_LABELS, CITYSCAPES_TABLE),
}
DESCRIPTORS = ("brs", "s", "b-r-s")
TOPOLOGIES = ("regions", "image")


def category_lookup(table: str) -> np.ndarray:
    """Class id → category index (0..6) for one of :data:`TABLES`; ids past the table are
    ``other``."""
    if table not in TABLES:
        raise ValueError(f"unknown category table {table!r} (known: {', '.join(TABLES)})")
    labels, mapping = TABLES[table]
    other = CATEGORIES.index("other")
    return np.array([CATEGORIES.index(mapping.get(name, "other")) for name in labels] + [other])


@dataclass(frozen=True)
class SceneGraphConfig:
    """Thresholds as fractions of the image's area, the S2G paper's pixel counts at 616 × 808."""

    min_area: float = 100 / PAPER_PIXELS  # regions below: not characterising the scene, dropped
    merge: bool = True  # RM: also drop regions below merge_area
    merge_area: float = 1000 / PAPER_PIXELS
    short_area: float = 150_000 / PAPER_PIXELS  # above: "short distance" (range bin 0)
    medium_area: float = 50_000 / PAPER_PIXELS  # above: "medium" (1); below: "long" (2)

    def __post_init__(self) -> None:
        if not 0 <= self.min_area < 1 or not 0 <= self.merge_area < 1:
            raise ValueError("min_area and merge_area are fractions of the image in [0, 1)")
        if not 0 < self.medium_area < self.short_area <= 1:
            raise ValueError("range thresholds need 0 < medium_area < short_area <= 1")


@dataclass
class SceneGraph:
    """Nodes (one per kept region) with category, range bin, bearing cell and pixel area; edges
    as (n_edges, 2) node-index pairs, i < j, each pair once."""

    category: np.ndarray  # (n,) int 0..6
    range_bin: np.ndarray  # (n,) int 0..2
    bearing: np.ndarray  # (n,) int 0..8, row-major on the 3 × 3 grid
    area: np.ndarray  # (n,) pixels
    edges: np.ndarray  # (m, 2) int

    @property
    def n_nodes(self) -> int:
        return int(self.category.size)

    @property
    def codes(self) -> np.ndarray:
        """The 189-valued BRS code of every node: category × 27 + range × 9 + bearing."""
        return self.category * (N_RANGES * N_BEARINGS) + self.range_bin * N_BEARINGS + self.bearing

    def bits(self) -> tuple[int, int]:
        """(node bits, edge bits) to store the graph: one byte per node code (189 < 256, the
        S2G paper's "8-bit per node"), and the upper triangle of the adjacency matrix for the edges."""
        n = self.n_nodes
        return 8 * n, n * (n - 1) // 2


def build_scene_graph(
    classes: np.ndarray, lookup: np.ndarray, config: SceneGraphConfig | None = None
) -> SceneGraph:
    """The semantic scene graph of an H × W image of class ids (see the module docstring)."""
    from skimage.measure import label

    cfg = config or SceneGraphConfig()
    classes = np.asarray(classes)
    if classes.ndim != 2 or classes.size == 0:
        raise ValueError("a class image is a non-empty H × W array")
    h, w = classes.shape
    cat = lookup[np.clip(classes, 0, lookup.size - 1)]
    regions = label(cat + 1, background=0, connectivity=1)  # 0 would be background: shift
    n = int(regions.max())
    area = np.bincount(regions.ravel(), minlength=n + 1)[1:]
    drop = cfg.merge_area if cfg.merge else cfg.min_area
    keep = area >= max(drop * h * w, 1)
    # Renumber the kept regions 1..k, the dropped ones 0.
    new_id = np.zeros(n + 1, dtype=np.int64)
    new_id[1:][keep] = np.arange(1, int(keep.sum()) + 1)
    ids = new_id[regions]
    k = int(keep.sum())
    if k == 0:
        empty = np.zeros(0, dtype=np.int64)
        return SceneGraph(empty, empty, empty, empty, np.zeros((0, 2), dtype=np.int64))
    flat = ids.ravel()
    rows, cols = np.divmod(np.arange(flat.size), w)
    counts = np.bincount(flat, minlength=k + 1)[1:]
    cy = np.bincount(flat, weights=rows, minlength=k + 1)[1:] / counts
    cx = np.bincount(flat, weights=cols, minlength=k + 1)[1:] / counts
    bearing = np.minimum((cy * GRID / h).astype(np.int64), GRID - 1) * GRID + np.minimum(
        (cx * GRID / w).astype(np.int64), GRID - 1
    )
    frac = counts / (h * w)
    range_bin = np.where(frac > cfg.short_area, 0, np.where(frac > cfg.medium_area, 1, 2))
    category = np.bincount(flat, weights=cat.ravel(), minlength=k + 1)[1:] / counts
    # Edges: distinct kept ids on 4-neighbouring pixels.
    pairs = np.concatenate(
        [
            np.stack([ids[:, :-1].ravel(), ids[:, 1:].ravel()], axis=1),
            np.stack([ids[:-1, :].ravel(), ids[1:, :].ravel()], axis=1),
        ]
    )
    pairs = pairs[(pairs[:, 0] != pairs[:, 1]) & (pairs > 0).all(axis=1)]
    edges = np.unique(np.sort(pairs, axis=1), axis=0) - 1 if len(pairs) else pairs.reshape(0, 2)
    return SceneGraph(
        category=np.rint(category).astype(np.int64),
        range_bin=range_bin.astype(np.int64),
        bearing=bearing,
        area=counts.astype(np.int64),
        edges=edges.astype(np.int64),
    )


def feature_dim(descriptor: str) -> int:
    return {"brs": N_CODES, "s": N_CATEGORIES, "b-r-s": N_BEARINGS + N_RANGES + N_CATEGORIES}[
        descriptor
    ]


def node_features(graph: SceneGraph, descriptor: str = "brs") -> np.ndarray:
    """(n, d) float32 node features: ``brs`` one-hot codes, ``s`` category one-hots, ``b-r-s``
    3-hot concatenations of bearing, range and category one-hots."""
    if descriptor not in DESCRIPTORS:
        raise ValueError(f"unknown descriptor {descriptor!r} (known: {', '.join(DESCRIPTORS)})")
    n = graph.n_nodes
    out = np.zeros((n, feature_dim(descriptor)), dtype=np.float32)
    rows = np.arange(n)
    if descriptor == "brs":
        out[rows, graph.codes] = 1
    elif descriptor == "s":
        out[rows, graph.category] = 1
    else:
        out[rows, graph.bearing] = 1
        out[rows, N_BEARINGS + graph.range_bin] = 1
        out[rows, N_BEARINGS + N_RANGES + graph.category] = 1
    return out


def graph_arrays(
    graph: SceneGraph, descriptor: str = "brs", topology: str = "regions"
) -> tuple[np.ndarray, np.ndarray]:
    """(node features, edges) of the graph a classifier sees: the regions and their adjacency,
    or (``image``) one node holding the histogram of the region features and no edges."""
    if topology not in TOPOLOGIES:
        raise ValueError(f"unknown topology {topology!r} (known: {', '.join(TOPOLOGIES)})")
    x = node_features(graph, descriptor)
    if topology == "image":
        return x.sum(axis=0, keepdims=True), np.zeros((0, 2), dtype=np.int64)
    return x, graph.edges


def histogram(graph: SceneGraph, descriptor: str = "brs") -> np.ndarray:
    """The image's histogram of node features (the S2G paper's kNN descriptor: 189-d for ``brs``)."""
    return node_features(graph, descriptor).sum(axis=0)
