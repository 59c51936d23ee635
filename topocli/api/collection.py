"""The model collection: checkpoints the project trains with its own benchmark scripts on its
default benchmark and ships inside the package (nothing is downloaded), each with a model card.
``models:NAME`` names one wherever a checkpoint directory is taken (``--checkpoint
grnn=models:grnn-80``). ``TOPOCLI_MODELS=DIR`` points at another collection (a lab's own).

A model is a folder ``NAME/`` with the checkpoint's ``config.json``, its weights in float16
(``weights.safetensors``: half the bytes; read back as float32) — tensors of at least 65,536
entries (a graph localizer's input PCA, its layers' weight matrices, a convolution's kernels as
one row per output channel) in int8 with one float16 scale per 128 entries of a row
(:func:`quantize`, a quarter of the float32 bytes) — and ``card.json``: the backend,
its config, the data it was trained on (name, fingerprint, preset), the schedule, the epochs
run, the validation curve, the project commit that trained it, the wall time, the weights'
sha256 and size, and the results row it produced.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from pathlib import Path
from typing import Any

import numpy as np

from topocli.core.errors import BackendError
from topocli.core.storage import atomic_directory, read_json, write_json_atomic

PREFIX = "models:"
Q_MIN_ENTRIES = 1 << 16  # float tensors at least this large are stored as int8 blocks
Q_BLOCK = 128  # entries of a row that share one scale
Q_INT8, Q_SCALE = "::int8", "::scale"


def quantize(name: str, w: np.ndarray) -> dict[str, np.ndarray]:
    """A float tensor as int8 (round to nearest) of its own shape, with one float16 scale
    (max |w| / 127) per ``Q_BLOCK`` entries of each row (the first axis: a matrix's row, a
    convolution's output channel); a relative Frobenius error of about 0.8 % for a PCA basis
    of unit rows (float16 alone: 0.05 %)."""
    shape = w.shape
    w = np.asarray(w, np.float32).reshape(shape[0], -1)
    rows, cols = w.shape
    pad = -cols % Q_BLOCK
    b = np.pad(w, ((0, 0), (0, pad))).reshape(rows, -1, Q_BLOCK)
    scale = np.abs(b).max(axis=2, keepdims=True) / 127.0
    scale = scale.astype(np.float16).astype(np.float32)  # the stored scale, used to round
    q = np.round(b / np.where(scale > 0, scale, 1.0)).clip(-127, 127).astype(np.int8)
    return {
        name + Q_INT8: q.reshape(rows, -1)[:, :cols].reshape(shape).copy(),
        name + Q_SCALE: scale[..., 0].astype(np.float16),
    }


def dequantize(state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The float32 matrices of :func:`quantize`'s pairs; every other entry as it is."""
    out = {k: v for k, v in state.items() if not k.endswith((Q_INT8, Q_SCALE))}
    for k in state:
        if k.endswith(Q_INT8):
            name = k[: -len(Q_INT8)]
            q, scale = state[k].astype(np.float32), state[name + Q_SCALE].astype(np.float32)
            rows = q.reshape(q.shape[0], -1)
            per = np.repeat(scale, Q_BLOCK, axis=1)[:, : rows.shape[1]]
            out[name] = (rows * per).reshape(q.shape)
    return out


CARD_SCHEMA = "topocli.model-card/1"
BUNDLED = Path(__file__).resolve().parents[1] / "collection"


def collection_root() -> Path:
    """Where the collection lies: ``TOPOCLI_MODELS`` when set, else the bundled one."""
    env = os.environ.get("TOPOCLI_MODELS")
    return Path(env) if env else BUNDLED


def is_model_ref(ref: str | Path | None) -> bool:
    return ref is not None and str(ref).startswith(PREFIX)


def model_dir(ref: str | Path) -> Path:
    """The folder of ``models:NAME``; an unknown name is one line naming the ones there are."""
    name = str(ref)[len(PREFIX) :]
    root = collection_root()
    d = root / name
    if not name or "/" in name or not (d / "card.json").is_file():
        known = ", ".join(c["name"] for c in cards()) or "none"
        raise BackendError(
            f"{ref}: no such model in the collection {root} (it has: {known})",
            hint="topocli models lists them",
        )
    return d


def resolve(ref: str | Path) -> Path:
    """A checkpoint directory: ``models:NAME``'s folder, or ``ref`` itself."""
    return model_dir(ref) if is_model_ref(ref) else Path(ref)


def cards() -> list[dict[str, Any]]:
    """Every model card of the collection, by name."""
    root = collection_root()
    if not root.is_dir():
        return []
    out = []
    for d in sorted(p for p in root.iterdir() if (p / "card.json").is_file()):
        card = read_json(d / "card.json", BackendError, "model card")
        if isinstance(card, dict):
            out.append({**card, "name": d.name})
    return out


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_card(ref: str | Path, cls: Any) -> dict[str, Any]:
    """The card of ``models:NAME``, checked against the installed backend ``cls``: the
    weights' sha256, the backend, and every config field the card records (a field this
    version lacks means the model was trained by another one). One line for any mismatch."""
    d = model_dir(ref)
    card = read_json(d / "card.json", BackendError, "model card")
    if not isinstance(card, dict) or card.get("schema") != CARD_SCHEMA:
        raise BackendError(f"{d / 'card.json'}: not a {CARD_SCHEMA} model card")
    if card.get("backend") != cls.name:
        raise BackendError(f"{ref}: a {card.get('backend')!r} model, not {cls.name!r}")
    fields = {f.name for f in dataclasses.fields(cls.Config)}
    extra = sorted(set(card.get("config", {})) - fields)
    if extra:
        raise BackendError(
            f"{ref}: its card's {cls.name} config has {extra[0]!r}, which the installed "
            f"{cls.name} lacks: the model was trained by another version of topocli"
        )
    if card.get("backend_version") != cls.version:
        raise BackendError(
            f"{ref}: trained with {cls.name} version {card.get('backend_version')}, the "
            f"installed one is {cls.version}"
        )
    weights = d / "weights.safetensors"
    if not weights.is_file() or sha256(weights) != card.get("weights", {}).get("sha256"):
        raise BackendError(f"{weights}: its sha256 is not the one its model card records")
    return card


def add_model(
    name: str,
    checkpoint: Path,
    extra: dict[str, Any] | None = None,
    root: Path | None = None,
    overwrite: bool = False,
) -> Path:
    """Put the checkpoint directory ``checkpoint`` into the collection as ``name``: its
    config.json, its weights in float16, and a card from the checkpoint's record and ``extra``
    (data, commit, wall time, results row). Written atomically."""
    from safetensors.numpy import load_file, save_file

    root = root or collection_root()
    doc = read_json(checkpoint / "config.json", BackendError, "checkpoint config")
    state = load_file(str(checkpoint / "weights.safetensors"))
    half: dict[str, np.ndarray] = {}
    for k, v in state.items():
        if v.dtype in (np.float32, np.float64) and v.ndim >= 2 and v.size >= Q_MIN_ENTRIES:
            half.update(quantize(k, v))
        else:
            half[k] = v.astype(np.float16) if v.dtype in (np.float32, np.float64) else v
    train = doc.get("train") or {}
    with atomic_directory(root / name, overwrite=overwrite, command="models add") as tmp:
        write_json_atomic(tmp / "config.json", doc)
        save_file(
            {k: np.ascontiguousarray(v) for k, v in half.items()}, str(tmp / "weights.safetensors")
        )
        w = tmp / "weights.safetensors"
        w.chmod(0o644)  # readable by every user of an installed package, as the card is
        card = {
            "schema": CARD_SCHEMA,
            "backend": doc["backend"],
            "spec": doc.get("spec", doc["backend"]),
            "backend_version": doc.get("backend_version"),
            "seed": doc.get("seed"),
            "config": doc.get("config", {}),
            "schedule": train.get("schedule"),
            "epochs_run": train.get("epochs", len(train.get("history", []))),
            "dataset": train.get("dataset"),
            "dataset_fingerprint": train.get("dataset_fingerprint"),
            "train_seconds": train.get("seconds"),
            "best_epoch": train.get("best_epoch"),
            "validation_curve": [
                h.get("val_mna") for h in train.get("history", []) if "val_mna" in h
            ],
            "loss_curve": [h.get("loss") for h in train.get("history", [])],
            "weights": {
                "file": w.name,
                "dtype": "float16",
                "int8": sorted(k[: -len(Q_INT8)] for k in half if k.endswith(Q_INT8)),
                "bytes": w.stat().st_size,
                "sha256": sha256(w),
            },  # fmt: skip
            **(extra or {}),
        }
        write_json_atomic(tmp / "card.json", card)
    return root / name
