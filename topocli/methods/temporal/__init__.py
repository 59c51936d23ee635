"""Temporal wrappers that work for any backend (docs/architecture.md, 'Temporal wrappers'):
they take a Localizer's per-frame scores and use only frames up to the current one."""

from topocli.methods.temporal.rrf import RRFConfig, RRFLocalizer, reciprocal_ranks, rrf
from topocli.methods.temporal.seqslam import (
    SeqConfig,
    SequenceLocalizer,
    SequenceMatcher,
    contrast_enhance,
    difference_from_scores,
)

__all__ = [
    "RRFConfig",
    "RRFLocalizer",
    "reciprocal_ranks",
    "rrf",
    "SeqConfig",
    "SequenceLocalizer",
    "SequenceMatcher",
    "contrast_enhance",
    "difference_from_scores",
]
