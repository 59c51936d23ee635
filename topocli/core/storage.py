"""Atomic output: every file or directory is written under a temporary name, then renamed.

A reader never sees a half-written graph, dataset, checkpoint or results file, even when the
writer is interrupted (docs/architecture.md, 'Storage').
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

from topocli.core.errors import InputError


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


# A JSON file larger than this is refused before it is read (TOPOCLI_MAX_JSON_BYTES to change):
# every JSON file topocli reads is metadata; a graph of a million views is about 300 MB.
MAX_JSON_BYTES = int(os.environ.get("TOPOCLI_MAX_JSON_BYTES", 1 << 30))


def read_json(path: str | os.PathLike, error=InputError, what: str = "JSON file") -> Any:
    """The JSON document at ``path``, or ``error`` with one line naming the file and the
    problem: missing, larger than :data:`MAX_JSON_BYTES`, not UTF-8, not JSON, nested too deeply
    for the parser."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError:
        raise error(f"{path}: {what} not found") from None
    if size > MAX_JSON_BYTES:
        raise error(
            f"{path}: {size / 2**20:.0f} MiB, larger than any {what} topocli writes "
            f"({MAX_JSON_BYTES / 2**20:.0f} MiB; TOPOCLI_MAX_JSON_BYTES raises the limit)"
        )
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid JSON ({exc})") from None
    except RecursionError:
        raise error(f"{path}: not valid JSON (nested too deeply to read)") from None
    except OSError as exc:
        raise error(f"{path}: unreadable ({exc.strerror or exc})") from None


def json_has_schema(path: Path, schema: str) -> bool:
    """Whether ``path`` is a JSON object whose ``schema`` is ``schema``."""
    try:
        doc = read_json(path)
    except InputError:
        return False
    return isinstance(doc, dict) and doc.get("schema") == schema


# Files whose presence marks a directory as data some command reads: never replaced wholesale.
DATA_MARKERS = ("dataset.json", "graph.json")

# Every output folder holds this file: which command wrote it and the files it wrote. It is what
# makes a folder topocli's own (docs/commands.md, "Output folders").
MANIFEST = ".topocli-manifest.json"
MANIFEST_SCHEMA = "topocli.manifest/1"
# Written into a folder after the command that made it, by topocli itself (the feature cache a
# dataset gathers when it is compared): part of that folder, though no manifest lists it.
OWNED_EXTRAS = (".topocli-cache",)
# Commands whose output is data other commands read: only the same command replaces it.
DATA_COMMANDS = frozenset({"simulate", "import", "export", "build-graph", "markers label"})


def read_manifest(path: Path) -> dict | None:
    """The manifest of output folder ``path``, or None when it has none (or an unreadable one)."""
    try:
        doc = read_json(Path(path) / MANIFEST)
    except InputError:
        return None
    if not (
        isinstance(doc, dict)
        and doc.get("schema") == MANIFEST_SCHEMA
        and isinstance(doc.get("files"), list)
        and all(isinstance(f, str) for f in doc["files"])
    ):
        return None
    return doc


def files_under(root: Path) -> list[str]:
    """Every file and link under ``root`` as sorted POSIX paths relative to it (folders are
    not listed: an empty folder holds nothing to lose)."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        for d in list(dirnames):  # links to folders are entries, not folders to walk into
            if (here / d).is_symlink():
                dirnames.remove(d)
                filenames.append(d)
        out.extend((here / f).relative_to(root).as_posix() for f in filenames)
    return sorted(out)


def foreign_files(path: Path, manifest: dict | None = None) -> list[str]:
    """Files under output folder ``path`` that topocli did not write there: neither listed in
    its manifest (``manifest``, read when not given) nor the manifest itself nor an
    :data:`OWNED_EXTRAS` entry."""
    path = Path(path)
    listed = set((manifest or read_manifest(path) or {}).get("files", ()))
    return [
        f
        for f in files_under(path)
        if f != MANIFEST and f not in listed and f.split("/", 1)[0] not in OWNED_EXTRAS
    ]


def write_manifest(folder: Path, command: str, files: list[str] | None = None) -> Path:
    """Write ``folder``'s manifest listing ``files`` (default: every file under it now)."""
    from topocli.core.version import __version__

    files = sorted(
        f for f in (files if files is not None else files_under(folder)) if f != MANIFEST
    )
    return write_json_atomic(
        Path(folder) / MANIFEST,
        {
            "schema": MANIFEST_SCHEMA,
            "command": command,
            "topocli_version": __version__,
            "files": files,
        },
    )


def add_to_manifest(folder: Path, names: list[str]) -> None:
    """Record files a later command added to an output folder (``report --plot``)."""
    doc = read_manifest(folder)
    if doc is None:
        raise InputError(f"{folder}: not a topocli output folder (no {MANIFEST})")
    write_manifest(folder, doc["command"], sorted(set(doc["files"]) | set(names)))


def check_replaceable(
    path: Path,
    overwrite: bool,
    reading: tuple[Path, ...] = (),
    command: str | None = None,
    protect_data: bool = False,
) -> None:
    """Refuse an output folder ``path`` unless it is absent or empty, or it is an earlier
    topocli output (its manifest lists every file in it) and ``overwrite`` is given.

    A folder holding any file topocli did not write there is refused even with ``overwrite``
    (the message names the first such file), and so is one that contains (or is, or lies
    inside) a path being read; with ``protect_data`` (commands whose output is not data:
    compare, train, ...) so is a dataset or graph folder, whoever wrote it. Called before any
    work starts, and again just before the new folder is renamed in."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(
            f"{path}: is a file; --out names a folder here", hint="choose another --out"
        )
    if not path.exists() or not any(path.iterdir()):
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
    manifest = read_manifest(path)
    if protect_data:
        marker = next((m for m in DATA_MARKERS if (path / m).exists()), None)
        if marker or (manifest and manifest["command"] in DATA_COMMANDS):
            raise InputError(
                f"{path}: holds a {marker or 'topocli ' + manifest['command'] + ' output'}; "
                "refusing to replace it",
                hint="choose another --out",
            )
    foreign = foreign_files(path, manifest)
    if foreign:
        raise InputError(
            f"{path}: holds {foreign[0]}, which topocli did not write there; refusing to "
            "replace the folder",
            hint="choose another --out, or move that file away",
        )
    if not overwrite:
        raise InputError(
            f"{path}: holds an earlier `topocli {manifest['command']}` output",
            hint="pass --overwrite to replace it, or choose another --out",
        )


def check_replaceable_file(path: Path, overwrite: bool, reading: tuple[Path, ...] = ()) -> None:
    """Refuse a single-file output ``path`` that exists, unless ``overwrite`` is given; never
    a folder, nor a file being read."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder; expected a file name", hint="choose another --out")
    if not path.exists():
        return
    for r in reading:
        if Path(r).resolve() == path.resolve():
            raise InputError(f"{path}: is read by this command; refusing to replace it")
    if not overwrite:
        raise InputError(f"{path}: already exists", hint="pass --overwrite to replace it")


@contextlib.contextmanager
def atomic_directory(
    path: str | os.PathLike,
    overwrite: bool = False,
    reading: tuple[Path, ...] = (),
    command: str = "topocli",
    protect_data: bool = False,
) -> Iterator[Path]:
    """Yield a temporary directory that replaces ``path`` only if the block completes.

    An existing ``path`` is replaced only as :func:`check_replaceable` allows (checked on entry
    and again before the rename), so a user's files are never clobbered; the new folder gets a
    manifest of every file the block wrote; the old directory is renamed aside before the new
    one is renamed in, and removed only after.
    """
    path = Path(path)
    check_replaceable(path, overwrite, reading, command, protect_data)
    tmp = _tmp_sibling(path, is_dir=True)
    try:
        yield tmp
        write_manifest(tmp, command)
        # a file may have landed in the folder while the block ran: it is not ours to delete
        check_replaceable(path, overwrite, reading, command, protect_data)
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


def check_csv_header(path: Path, names, known, error=InputError) -> None:
    """One-line errors for a CSV header that is missing, names a column twice, or names one a
    letter or two from a ``known`` column (a typo that would silently drop that column)."""
    import difflib

    names = list(names or [])
    if not names or not any(n.strip() for n in names):
        raise error(f"{path}: no header line (expected columns {', '.join(known)})")
    seen: set[str] = set()
    for n in names:
        if n in seen:
            raise error(f"{path}: column {n!r} appears twice in the header")
        seen.add(n)
        if n not in known:
            close = difflib.get_close_matches(n.strip().lower(), list(known), n=1, cutoff=0.75)
            if close and close[0] not in names:
                raise error(
                    f"{path}: unknown column {n!r} in the header (did you mean {close[0]}?)"
                )


def csv_rows(path: str | os.PathLike, required, known, error=InputError, what: str = "CSV"):
    """The header and the rows (dicts, read as iterated) of a CSV file with a header line,
    validated: UTF-8 (a byte-order mark is allowed), a readable CSV, a header naming no column
    twice, no near-miss of a ``known`` column and every ``required`` one, and every row with as
    many cells as the header. Each problem is ``error`` with one line naming the file."""
    import csv

    path = Path(path)

    def translate(exc: Exception) -> Exception:
        if isinstance(exc, UnicodeDecodeError):
            return error(f"{path}: not UTF-8 text (byte {exc.start})")
        return error(f"{path}: not a readable CSV file ({exc})")

    fh = open(path, newline="", encoding="utf-8-sig")  # noqa: SIM115 - closed by rows()
    try:
        reader = csv.DictReader(fh)
        names = reader.fieldnames
        check_csv_header(path, names, known, error)
        missing = [c for c in required if c not in names]
        if missing:
            raise error(
                f"{path}: {what} lacks column(s) {', '.join(missing)} (has: {', '.join(names)})"
            )
    except (UnicodeDecodeError, csv.Error) as exc:
        fh.close()
        raise translate(exc) from None
    except BaseException:
        fh.close()
        raise

    def rows():
        with fh:
            try:
                for lineno, row in enumerate(reader, start=2):
                    if None in row or any(v is None for v in row.values()):  # DictReader's marks
                        raise error(
                            f"{path}:{lineno}: expected {len(names)} columns like the header, "
                            "got another count"
                        )
                    yield row
            except (UnicodeDecodeError, csv.Error) as exc:
                raise translate(exc) from None

    return list(names), rows()
