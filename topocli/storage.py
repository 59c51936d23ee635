"""Atomic output: every file or directory is written under a temporary name, then renamed.

A reader never sees a half-written graph, dataset, checkpoint or results file, even when the
writer is interrupted (DESIGN §7).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any


def _umask() -> int:
    """The process umask (read by setting and restoring it; there is no getter)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _tmp_sibling(path: Path, is_dir: bool) -> Path:
    """A temporary sibling with the permissions a plain create would give (mkstemp/mkdtemp
    make 0600/0700, which the rename would carry into a dataset nobody else could read)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if is_dir:
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
        tmp.chmod(0o777 & ~_umask())
        return tmp
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    os.chmod(name, 0o666 & ~_umask())
    return Path(name)


def write_bytes_atomic(path: str | os.PathLike, data: bytes, fsync: bool = True) -> Path:
    """Write ``data`` to ``path`` via a temporary sibling and ``os.replace``.

    ``fsync=False`` skips forcing the data to disk (for caches whose readers validate what they
    read and recompute on damage): readers still never see a partial file.
    """
    return write_with_atomic(path, lambda tmp: Path(tmp).write_bytes(data), fsync=fsync)


def write_with_atomic(path: str | os.PathLike, writer, fsync: bool = True) -> Path:
    """Let ``writer(tmp_path)`` write a temporary sibling, then rename it to ``path``."""
    path = Path(path)
    tmp = _tmp_sibling(path, is_dir=False)
    try:
        writer(tmp)
        # writers that replace the file (safetensors does) leave their own mode: 0600
        os.chmod(tmp, 0o666 & ~_umask())
        if fsync:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | os.PathLike, obj: Any) -> Path:
    return write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def json_has_schema(path: Path, schema: str) -> bool:
    """Whether ``path`` is a JSON object whose ``schema`` is ``schema`` (how a command
    recognises its own earlier output)."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("schema") == schema


# Files whose presence marks a directory as data some command reads: never replaced wholesale.
DATA_MARKERS = ("dataset.json", "graph.json")


def check_replaceable(
    path: Path,
    overwrite: bool,
    reading: tuple[Path, ...] = (),
    own=None,
    protect_data: bool = False,
) -> None:
    """Refuse to replace ``path`` unless it is absent, empty, recognised by ``own(path)`` as
    this command's own earlier output, or ``overwrite`` is given; even with ``overwrite``, never
    one that contains (or is) a path being read, nor — with ``protect_data``, for commands whose
    output is not a dataset (compare, train) — a directory holding a dataset or graph."""
    from topocli.errors import InputError

    if not path.exists() or (path.is_dir() and not any(path.iterdir())):
        return
    target = path.resolve()
    for r in reading:
        r = Path(r).resolve()
        if r == target or target in r.parents or r in target.parents:
            raise InputError(
                f"{path}: is, contains or lies inside {r}, which this command reads; "
                "refusing to replace it",
                hint="choose another --out",
            )
    if protect_data and path.is_dir():
        marker = next((m for m in DATA_MARKERS if (path / m).exists()), None)
        if marker:
            raise InputError(
                f"{path}: holds a {marker}; refusing to replace it", hint="choose another --out"
            )
    if overwrite or (own is not None and own(path)):
        return
    raise InputError(f"{path}: already exists", hint="choose another --out or pass --overwrite")


@contextlib.contextmanager
def atomic_directory(
    path: str | os.PathLike,
    overwrite: bool = False,
    reading: tuple[Path, ...] = (),
    own=None,
    protect_data: bool = False,
) -> Iterator[Path]:
    """Yield a temporary directory that replaces ``path`` only if the block completes.

    An existing ``path`` is replaced only as :func:`check_replaceable` allows, so a user's data
    is never clobbered by accident; the old directory is renamed aside before the new one is
    renamed in, and removed only after.
    """
    path = Path(path)
    check_replaceable(path, overwrite, reading, own, protect_data)
    tmp = _tmp_sibling(path, is_dir=True)
    try:
        yield tmp
        if path.exists():
            old = _tmp_sibling(path, is_dir=True)
            old.rmdir()
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
