"""What a results file records about the run that made it: the command line, topocli's version
and git commit, the versions of the libraries that decide the numbers, the machine, the times."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

# The command line as the user typed it (set by the CLI entry point; sys.argv otherwise).
ARGV: list[str] | None = None

LIBRARIES = ("torch", "faiss-cpu", "numpy", "opencv-python-headless", "scipy", "scikit-learn")


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def git_commit(path: Path | None = None) -> str | None:
    """The commit of the checkout topocli runs from (``+dirty`` when it has changes), or None
    when it is installed from a wheel or git is absent."""
    root = Path(path or Path(__file__).resolve().parents[2])
    if not (root / ".git").exists():
        return None
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()  # fmt: skip
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "")


def stamp(epoch: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(epoch))


def run_record(started: float, ended: float | None = None) -> dict:
    """The provenance block of a results file (``run`` in results.json)."""
    from topocli.core.version import __version__

    ended = time.time() if ended is None else ended
    return {
        "argv": list(ARGV if ARGV is not None else ["topocli", *sys.argv[1:]]),
        "topocli_version": __version__,
        "git_commit": git_commit(),
        "python": sys.version.split()[0],
        "libraries": {name: _version(name) for name in LIBRARIES},
        "cpu_count": os.cpu_count(),
        "started": stamp(started),
        "ended": stamp(ended),
    }
