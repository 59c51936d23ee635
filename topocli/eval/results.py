"""results.json: the document a ``compare`` writes (schema ``topocli.results/1``) — per backend
and set the per-environment metrics, their mean ± std, the R@N curves, latency per stage —
read back with its required keys checked, merged across runs on one dataset, and cut to some
rows."""

from __future__ import annotations

from pathlib import Path

from topocli.backends.spec import close_to
from topocli.core.errors import InputError
from topocli.core.storage import read_json

RESULTS_SCHEMA = "topocli.results/1"


def load_results(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: results file not found")
    doc = read_json(path, InputError, "results file")
    if not isinstance(doc, dict) or doc.get("schema") != RESULTS_SCHEMA:
        raise InputError(f"{path}: not a topocli results file (expected schema {RESULTS_SCHEMA!r})")
    for key in ("sets", "backends", "recall_set", "dataset"):
        if key not in doc:
            raise InputError(f"{path}: results file lacks {key!r}")
    return doc


def merge_results(docs: list[dict], paths: list[Path]) -> dict:
    """One results document from several ``compare`` runs on the same dataset (same fingerprint,
    radius and sets): their backend rows in order. A backend spec in two files is refused."""
    base = docs[0]
    seen = {b["spec"]: paths[0] for b in base["backends"]}
    merged = {**base, "backends": list(base["backends"]), "merged_from": [str(p) for p in paths]}
    for doc, path in zip(docs[1:], paths[1:], strict=True):
        for key in ("fingerprint", "recall_radius_m"):
            if doc["dataset"].get(key) != base["dataset"].get(key):
                raise InputError(
                    f"{path}: another dataset ({key} differs from {paths[0]}): cannot merge"
                )
        if doc["sets"] != base["sets"]:
            raise InputError(
                f"{path}: sets {', '.join(doc['sets'])} differ from {paths[0]}'s "
                f"({', '.join(base['sets'])}): cannot merge"
            )
        for b in doc["backends"]:
            if b["spec"] in seen:
                raise InputError(f"{path}: backend {b['spec']!r} is also in {seen[b['spec']]}")
            seen[b["spec"]] = path
            merged["backends"].append(b)
    return merged


def select_backends(results: dict, specs: list[str], where: str) -> dict:
    """Only these backend rows, in this order."""
    by_spec = {b["spec"]: b for b in results["backends"]}
    missing = [s for s in specs if s not in by_spec]
    if missing:
        raise InputError(
            f"{where}: no backend {missing[0]!r} (has: {', '.join(by_spec)})"
            + close_to(missing[0], by_spec)
        )
    return {**results, "backends": [by_spec[s] for s in specs]}
