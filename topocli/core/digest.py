"""Digests of arrays, for the keys of in-process caches (a map's fits, its patch descriptors)."""

from __future__ import annotations

import numpy as np


def update_digest(h, a: np.ndarray) -> None:
    """Feed an array's values (and its shape, dtype and memory order) to a digest ``h``
    (hashlib's), without a copy where it is contiguous."""
    h.update(repr((a.shape, str(a.dtype))).encode())
    if a.flags.c_contiguous:
        h.update(memoryview(a).cast("B"))
    elif a.flags.f_contiguous:  # e.g. the transposed view of a published WPCA
        h.update(b"F")
        h.update(memoryview(a.T).cast("B"))
    else:
        h.update(np.ascontiguousarray(a).tobytes())
