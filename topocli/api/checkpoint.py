"""Checkpoint I/O: a directory with config.json (backend, variant, seed, config, training
record) and weights.safetensors, written atomically and read back with every field checked
(docs/architecture.md, 'Storage and error policy'). No pickles."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from topocli.api.collection import check_card, dequantize, is_model_ref, resolve
from topocli.api.config import config_from_dict
from topocli.core.errors import BackendError
from topocli.core.storage import atomic_directory, read_json, write_json_atomic
from topocli.core.version import __version__

if TYPE_CHECKING:
    from topocli.api.localizer import Localizer

SCHEMA = "topocli.checkpoint/1"


def save_checkpoint(
    backend: Localizer,
    path: str | Path,
    metrics: dict[str, Any] | None = None,
    overwrite: bool = True,
) -> Path:
    """Write ``backend``'s checkpoint directory at ``path`` (atomically: a reader never sees a
    half-written one)."""
    from safetensors.numpy import save_file

    path = Path(path)
    with atomic_directory(path, overwrite=overwrite, command="train") as tmp:
        doc = {
            "schema": SCHEMA,
            "topocli_version": __version__,
            "backend": backend.name,
            "spec": backend.name + (f":{backend.variant}" if backend.variant else ""),
            "backend_version": backend.version,
            "variant": backend.variant,
            "seed": backend.seed,
            "config": dataclasses.asdict(backend.config),
            "train": backend.train_info,
            "metrics": metrics or {},
        }
        write_json_atomic(tmp / "config.json", doc)
        state = {k: np.ascontiguousarray(v) for k, v in backend.state_dict().items()}
        save_file(state, str(tmp / "weights.safetensors"))
    return path


def load_checkpoint(cls: type[Localizer], path: str | Path, device: str = "cpu") -> Localizer:
    """A ``cls`` backend from the checkpoint directory ``path``; a missing, malformed or
    mismatched file is a :class:`BackendError` naming it."""
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    if is_model_ref(path):  # models:NAME — its card checked against the installed backend
        check_card(path, cls)
    path = resolve(path)
    cfile = path / "config.json"
    if not cfile.is_file():
        raise BackendError(f"{cfile}: checkpoint config.json not found")
    doc = read_json(cfile, BackendError, "checkpoint config")
    if not isinstance(doc, dict):
        raise BackendError(f"{cfile}: a checkpoint config must be a JSON object")
    for key, types_ in (("config", dict), ("train", dict), ("metrics", dict), ("seed", int)):
        if key in doc and (not isinstance(doc[key], types_) or isinstance(doc[key], bool)):
            raise BackendError(f"{cfile}: {key}: expected {types_.__name__}, got {doc[key]!r}")
    if doc.get("variant") is not None and not isinstance(doc["variant"], str):
        raise BackendError(f"{cfile}: variant: expected a string or null")
    if doc.get("backend") != cls.name:
        raise BackendError(
            f"{cfile}: checkpoint is for backend {doc.get('backend')!r}, not {cls.name!r}"
        )
    config = config_from_dict(cls.Config, doc.get("config", {}), str(cfile))
    obj = cls(config, device=device, seed=int(doc.get("seed", 0)))
    obj.variant = doc.get("variant")
    obj.train_info = dict(doc.get("train", {}))
    wfile = path / "weights.safetensors"
    if not wfile.is_file():
        raise BackendError(f"{wfile}: checkpoint weights not found")
    try:
        state = load_file(str(wfile))
    except (SafetensorError, OSError) as exc:
        raise BackendError(f"{wfile}: unreadable weights ({exc})") from None
    # weights stored in float16 (the model collection's) are read back as float32, its int8
    # blocks dequantized
    state = dequantize(state)
    state = {k: v.astype(np.float32) if v.dtype == np.float16 else v for k, v in state.items()}
    try:
        obj.load_state_dict(state)
    except BackendError:
        raise
    except (RuntimeError, KeyError, ValueError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise BackendError(
            f"{wfile}: weights do not fit backend {cls.name!r} ({first[:200]})"
        ) from None
    return obj
