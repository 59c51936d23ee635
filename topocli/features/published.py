"""The authors' published NetVLAD models, read from a local file (nothing is downloaded).

Three layouts of one network — VGG16 cut after conv5_3 (before its ReLU), NetVLAD with K
clusters and no assignment bias (NetVLAD's "v1" initialisation), optionally a whitening PCA:

- ``patchnetvlad``: the checkpoints published with Patch-NetVLAD (Hausler et al., CVPR 2021;
  Pittsburgh 30k and Mapillary SLS, K = 64, WPCA to 4096): a torch file whose ``state_dict``
  has ``encoder.N.*`` (torchvision's ``features.N.*``), ``pool.centroids``, ``pool.conv.weight``
  and ``WPCA.0.weight`` / ``WPCA.0.bias`` (a 1 × 1 convolution on the flattened descriptor,
  then L2). Input: ImageNet mean / std.
- ``pytorch-netvlad``: Nanne's pytorch-NetVlad checkpoints: the same keys without ``WPCA``
  (``module.`` where it was trained on several GPUs).
- ``hloc``: the MATLAB NetVLAD models (Arandjelović et al.) as hloc reads them, a ``.mat``
  ``net`` struct: the first 29 layers VGG16's (convolution weights S × S × IN × OUT), layer 30
  ``vlad:core`` (assignment D × K, the *negated* centres D × K), layer 33 the whitening
  (1 × 1 × K·D × OUT, D-major input order); input on 0–255 minus the average image's colour,
  no scaling.

:func:`read_published_netvlad` maps each onto topocli's key names and orders (torchvision VGG16
``features.N.*``, NetVLAD K × D, WPCA P × K·D in K-major order) or returns ``None`` for a file of
another kind. Torch files load with ``weights_only=True`` (no pickled code), allowing only
numpy's scalar and dtype records that training scripts leave in a checkpoint's extras.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from topocli.core.errors import InputError

LAYOUTS = ("patchnetvlad", "pytorch-netvlad", "hloc")
VGG16_CONVS = (0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28)  # conv1_1 … conv5_3 in features


@dataclass(frozen=True)
class PublishedNetVLAD:
    layout: str
    path: Path
    backbone: dict[str, torch.Tensor]  # torchvision VGG16 ``features.N.weight|bias``
    assign_weight: np.ndarray  # K × D (the 1 × 1 assignment convolution)
    assign_bias: np.ndarray | None  # K, or None (v1: no bias)
    centroids: np.ndarray  # K × D
    wpca_weight: np.ndarray | None  # P × K·D, input in K-major order (cluster, then channel)
    wpca_bias: np.ndarray | None  # P
    pixel_mean: tuple[float, float, float] | None  # hloc: subtract on 0–255, no std

    @property
    def clusters(self) -> int:
        return int(self.centroids.shape[0])

    @property
    def pca_dim(self) -> int:
        return 0 if self.wpca_weight is None else int(self.wpca_weight.shape[0])

    def describe(self) -> str:
        pca = f", WPCA to {self.pca_dim}" if self.pca_dim else ""
        return f"{self.layout} layout: VGG16 conv5_3, NetVLAD K={self.clusters}{pca}"


def read_published_netvlad(path: str | Path) -> PublishedNetVLAD | None:
    """The NetVLAD model in ``path`` in one of :data:`LAYOUTS`, or None when the file is not a
    NetVLAD checkpoint (e.g. a plain backbone state dict). A NetVLAD checkpoint whose parts do
    not fit (a missing encoder layer, shapes that disagree) is an InputError naming the file."""
    return _read(path)[0]


# The last file read, so that a localizer's set-up (which asks whether its weights are a
# published model, then builds the backbone from them) reads it once: one entry, keyed by path,
# size and modification time, and emptied by :func:`release` once the backbone is built, so a
# 512 MB published WPCA lives only as long as the localizer that holds it.
_LAST: dict[tuple[str, int, int], tuple[PublishedNetVLAD | None, object]] = {}


def _key(p: Path) -> tuple[str, int, int]:
    st = p.stat()
    return (str(p.resolve()), st.st_size, st.st_mtime_ns)


def _read(path: str | Path) -> tuple[PublishedNetVLAD | None, object]:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: weights file not found")
    key = _key(p)
    if key not in _LAST:
        _LAST.clear()
        if p.suffix.lower() == ".mat":
            _LAST[key] = (_from_mat(p), None)
        elif p.suffix.lower() == ".safetensors":
            _LAST[key] = (None, None)
        else:
            obj = load_torch_file(p)
            _LAST[key] = (_from_torch(p, obj), obj)
    return _LAST[key]


def torch_object(path: str | Path):
    """What a torch file holds (``weights_only``), taken from the last read when it was this
    file, so that a plain backbone checkpoint is read once at set-up."""
    p = Path(path)
    hit = _LAST.get(_key(p))
    return hit[1] if hit is not None and hit[1] is not None else load_torch_file(p)


def release() -> None:
    """Forget the last file read (called once a backbone holds its weights)."""
    _LAST.clear()


@contextlib.contextmanager
def _numpy_scalars_allowed():
    """numpy scalars and dtypes (a checkpoint's recalls, best score) as the only globals a
    ``weights_only`` load may rebuild: plain numbers, no code."""
    core = getattr(np, "_core", None) or np.core
    allowed = [core.multiarray.scalar, np.dtype] + [
        type(np.dtype(t)) for t in (np.float64, np.float32, np.int64, np.int32, np.bool_)
    ]
    with torch.serialization.safe_globals(allowed):
        yield


def load_torch_file(path: Path):
    """A third-party torch file with ``weights_only=True``; an unreadable one is one line."""
    try:
        with _numpy_scalars_allowed():
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the user's input problem
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{path}: cannot read weights ({type(exc).__name__}: {first})") from None


def _strip_module(key: str) -> str:
    """``module.`` segments of (nn.DataParallel) training on several GPUs removed."""
    return ".".join(part for part in key.split(".") if part != "module")


def _from_torch(path: Path, obj) -> PublishedNetVLAD | None:
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict):
        return None
    state = {_strip_module(k): v for k, v in obj.items() if isinstance(v, torch.Tensor)}
    if "pool.centroids" not in state or "pool.conv.weight" not in state:
        return None
    layout = "patchnetvlad" if "WPCA.0.weight" in state else "pytorch-netvlad"
    backbone = {}
    for i in VGG16_CONVS:
        for leaf in ("weight", "bias"):
            key = f"encoder.{i}.{leaf}"
            if key not in state:
                raise InputError(
                    f"{path}: a NetVLAD checkpoint ({layout} layout) without {key}: its encoder "
                    "is not VGG16 cut after conv5_3"
                )
            backbone[f"features.{i}.{leaf}"] = state[key].float()
    extra = sorted(
        k
        for k in state
        if k.startswith("encoder.") and (not k.split(".")[1].isdigit() or int(k.split(".")[1]) > 28)
    )
    if extra:
        raise InputError(
            f"{path}: a NetVLAD checkpoint ({layout} layout) whose encoder goes past conv5_3 "
            f"({extra[0]}); topocli reads VGG16 cut after conv5_3"
        )
    centroids = state["pool.centroids"].float().numpy()
    assign = state["pool.conv.weight"].float().numpy()
    bias = state.get("pool.conv.bias")
    wpca_w = wpca_b = None
    if layout == "patchnetvlad":
        wpca_w = state["WPCA.0.weight"].float().numpy()
        wpca_w = wpca_w.reshape(wpca_w.shape[0], -1)
        wpca_b = state["WPCA.0.bias"].float().numpy() if "WPCA.0.bias" in state else None
    return _checked(
        PublishedNetVLAD(
            layout=layout,
            path=path,
            backbone=backbone,
            assign_weight=assign.reshape(assign.shape[0], -1),
            assign_bias=None if bias is None else bias.float().numpy(),
            centroids=centroids,
            wpca_weight=wpca_w,
            wpca_bias=wpca_b,
            pixel_mean=None,
        )
    )


def _from_mat(path: Path) -> PublishedNetVLAD:
    from scipy.io import loadmat

    try:
        mat = loadmat(str(path), struct_as_record=False, squeeze_me=True)
        layers = list(mat["net"].layers)
    except Exception as exc:  # noqa: BLE001 - a .mat of another kind
        raise InputError(
            f"{path}: not a MATLAB NetVLAD model (hloc layout: a 'net' struct with 'layers'; "
            f"{type(exc).__name__}: {exc})"
        ) from None
    if len(layers) < 31:
        raise InputError(
            f"{path}: a 'net' of {len(layers)} layers; the hloc layout has VGG16's 29, then "
            "the NetVLAD core at layer 30"
        )
    backbone = {}
    for i in VGG16_CONVS:
        w = np.asarray(layers[i].weights[0], dtype=np.float32)  # S × S × IN × OUT
        b = np.asarray(layers[i].weights[1], dtype=np.float32).reshape(-1)
        if w.ndim != 4:
            raise InputError(f"{path}: layer {i} is not a convolution (VGG16's conv layers)")
        backbone[f"features.{i}.weight"] = torch.from_numpy(
            np.ascontiguousarray(w.transpose(3, 2, 0, 1))
        )
        backbone[f"features.{i}.bias"] = torch.from_numpy(b)
    core = layers[30]
    assign = np.asarray(core.weights[0], dtype=np.float32)  # D × K
    centres = -np.asarray(core.weights[1], dtype=np.float32)  # stored negated, D × K
    d, k = assign.shape
    wpca_w = wpca_b = None
    if len(layers) > 33 and len(getattr(layers[33], "weights", ())) == 2:
        w = np.asarray(layers[33].weights[0], dtype=np.float32).reshape(d * k, -1)  # in × out
        # MATLAB flattens D-major (channel, then cluster); topocli's descriptor is K-major
        wpca_w = np.ascontiguousarray(w.T.reshape(-1, d, k).transpose(0, 2, 1).reshape(-1, k * d))
        wpca_b = np.asarray(layers[33].weights[1], dtype=np.float32).reshape(-1)
    avg = np.asarray(mat["net"].meta.normalization.averageImage, dtype=np.float64)
    return _checked(
        PublishedNetVLAD(
            layout="hloc",
            path=path,
            backbone=backbone,
            assign_weight=np.ascontiguousarray(assign.T),
            assign_bias=None,
            centroids=np.ascontiguousarray(centres.T),
            wpca_weight=wpca_w,
            wpca_bias=wpca_b,
            pixel_mean=tuple(float(v) for v in avg.reshape(-1, 3)[0]),
        )
    )


def _checked(m: PublishedNetVLAD) -> PublishedNetVLAD:
    k, d = m.centroids.shape
    problems = []
    if d != 512:
        problems.append(f"centroids of {d} channels (VGG16 conv5_3 has 512)")
    if m.assign_weight.shape != (k, d):
        problems.append(f"assignment weights {m.assign_weight.shape} for {k} × {d} centroids")
    if m.assign_bias is not None and m.assign_bias.shape != (k,):
        problems.append(f"an assignment bias of shape {m.assign_bias.shape}")
    if m.wpca_weight is not None and m.wpca_weight.shape[1] != k * d:
        problems.append(f"a WPCA over {m.wpca_weight.shape[1]} inputs (NetVLAD gives {k * d})")
    if m.wpca_bias is not None and m.wpca_bias.shape != (m.wpca_weight.shape[0],):
        problems.append(f"a WPCA bias of shape {m.wpca_bias.shape}")
    if problems:
        raise InputError(f"{m.path}: a NetVLAD checkpoint ({m.layout} layout) with {problems[0]}")
    for a in (m.assign_weight, m.assign_bias, m.centroids, m.wpca_weight, m.wpca_bias):
        if a is not None:  # frozen as published (the re-ranker digests a read-only WPCA once)
            a.setflags(write=False)
    return m
