"""Paired tests of two rows of a results document on the same frames, per set and hit metric
(:func:`topocli.eval.metrics.paired_difference`: bootstrap interval of the difference and
McNemar's exact test)."""

from __future__ import annotations

from topocli.backends.spec import close_to
from topocli.core.errors import InputError


def _row(results: dict, spec: str) -> dict:
    for b in results["backends"]:
        if b["spec"] == spec:
            return b
    specs = [b["spec"] for b in results["backends"]]
    raise InputError(
        f"--paired: no row {spec!r} in the results (rows: {', '.join(specs)})"
        + close_to(spec, specs)
    )


def paired_tests(results: dict, a: str, b: str, seed: int = 0) -> list[dict]:
    """Row ``a`` against row ``b`` on the same frames, per set and hit metric
    (:func:`~topocli.eval.metrics.paired_difference`)."""
    from topocli.eval import metrics as M
    from topocli.eval.runner import HIT_METRICS, unpack_hits

    ra, rb = _row(results, a), _row(results, b)
    out = []
    for split in results["sets"]:
        ha = ra.get("sets", {}).get(split, {}).get("hits")
        hb = rb.get("sets", {}).get(split, {}).get("hits")
        if not ha or not hb:
            continue
        if sorted(ha) != sorted(hb):
            raise InputError(f"--paired {a},{b}: the rows cover different environments of {split}")
        for name in HIT_METRICS:
            envs = [e for e in sorted(ha) if name in ha[e] and name in hb[e]]
            if not envs:
                continue
            xa = [unpack_hits(ha[e][name]) for e in envs]
            xb = [unpack_hits(hb[e][name]) for e in envs]
            if [len(x) for x in xa] != [len(x) for x in xb]:
                raise InputError(f"--paired {a},{b}: the rows cover different frames of {split}")
            out.append({"set": split, "metric": name, **M.paired_difference(xa, xb, seed=seed)})
    if not out:
        raise InputError(
            f"--paired {a},{b}: no per-frame hits in these results (re-run compare to record them)"
        )
    return out
