"""The settings of ``tcgat`` (§III-C, §IV-A of the RGB-D paper), with their checks."""

from __future__ import annotations

from dataclasses import dataclass

from topocli.features.input_size import ImageSize, InputSize
from topocli.features.runtime import check_precision
from topocli.search.index import SearchConfig
from topocli_tcgat.model import TCGATNet

# four RGB levels at output strides 2, 4, 8, 16 (the depth branch's): VGG16 without its last
# pooling as the paper, and EfficientNet-Lite0's last stage of each stride
DEFAULT_LEVELS = {
    "vgg16": ("conv2", "conv3", "conv4", "conv5_3"),
    "efficientnet-lite0": ("block0", "block2", "block4", "block10"),
}
AGGREGATIONS = ("tcgat", "gat", "none")
OPTIMIZERS = ("adam", "sgd")


@dataclass
class TCGATConfig(SearchConfig):
    backbone: str = "efficientnet-lite0"
    weights: str | None = None  # a local VGG16 checkpoint (backbone vgg16): the paper's branch
    levels: str = ""  # four stage names, comma-separated ("": DEFAULT_LEVELS of the backbone)
    depth_weights: str | None = None  # a torchvision ResNet-18 checkpoint for the depth branch
    # a TorchScript monocular depth network (the paper: Monodepth2) for data without depth:
    # float N × 3 × H × W RGB in [0, 1] → N × 1 × H × W (or N × H × W) metres
    depth_model: str | None = None
    image_size: ImageSize = 224  # §IV-A: RGB and depth resized to 224 × 224 (N or "HxW")
    depth_max: float = 10.0  # metres: the depth branch reads min(d / depth_max, 1); 0 = missing
    fusion: str = "sffm"  # none | add | nfm | sffm (TCGATNet.FUSIONS)
    dim: int = 256  # C' of the shared fusion block
    heads: int = 4  # m (§IV-A)
    ratio: int = 4  # r: N_G = N / r reference points (not stated in the paper)
    clusters: int = 64  # NetVLAD K (§IV-A)
    alpha: float = 100.0  # soft-assignment sharpness of the k-means initialisation
    kmeans_descriptors: int = 50_000
    # PCA before the graph (the paper: 32768 → 4096, one eighth; ours 64 × 112 = 7168 → 1024 at
    # Lite0), fitted on pca_samples training descriptors; 0 = none
    pca_dim: int = 1024
    pca_samples: int = 4096
    aggregation: str = "tcgat"  # tcgat | gat (no time term) | none
    window: int = 5  # frames in the complete graph: this one and the window − 1 before it
    theta: float = 0.8  # θ of Eq. (7)
    eta: float = 20.0  # η of Eq. (6)
    # training: the paper uses SGD (momentum 0.9, weight decay 0.001) at 1e-5 for 60 epochs,
    # halved every 50; on two cores a few epochs are affordable, so Adam at 1e-4 (as our NetVLAD
    # and Patch-NetVLAD trainings) with the decay at the same fraction of the schedule
    optimizer: str = "adam"
    lr: float = 1e-4
    momentum: float = 0.9
    weight_decay: float = 0.001
    epochs: int = 6
    lr_decay_at: float = 50 / 60  # fraction of the epochs after which the rate is multiplied
    lr_gamma: float = 0.5
    margin: float = 0.1  # NetVLAD's triplet margin
    negatives: int = 5  # hardest negatives per query (NetVLAD: 10)
    neg_min_hops: int = 3  # negatives lie at least this many hops from the query's place
    envs_per_epoch: int = 8  # training environments whose maps are mined in one epoch
    queries_per_epoch: int = 480
    batch_size: int = 8  # queries per step (each with its positive and negatives)
    # mixed precision of both branches and their training (--precision): fp32, bf16, fp16
    # (inference only); a checkpoint runs at any precision
    precision: str = "fp32"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_precision(self.precision)
        if self.fusion not in TCGATNet.FUSIONS:
            raise ValueError(f"fusion must be one of {', '.join(TCGATNet.FUSIONS)}")
        if self.aggregation not in AGGREGATIONS:
            raise ValueError(f"aggregation must be one of {', '.join(AGGREGATIONS)}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {', '.join(OPTIMIZERS)}")
        if self.levels and len(self.levels.split(",")) != 4:
            raise ValueError("levels must name four stages, comma-separated")
        if not self.levels and self.backbone not in DEFAULT_LEVELS:
            raise ValueError(f"levels: no default for backbone {self.backbone}; name four stages")
        InputSize.parse(self.image_size).fixed("tcgat", native=False)  # its levels' shapes
        if self.depth_max <= 0:
            raise ValueError("depth_max must be > 0")
        if not 0.0 <= self.theta <= 1.0 or self.eta <= 0 or self.window < 1:
            raise ValueError("theta must lie in [0, 1], eta > 0 and window >= 1")
        if min(self.batch_size, self.negatives, self.envs_per_epoch, self.queries_per_epoch) < 1:
            raise ValueError("batch_size, negatives, envs_per_epoch, queries_per_epoch >= 1")
        if self.pca_dim < 0 or self.clusters < 2:
            raise ValueError("pca_dim >= 0 and clusters >= 2 required")
