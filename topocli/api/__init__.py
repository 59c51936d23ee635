"""The interface every backend implements and every caller uses: :class:`Localizer`,
:class:`Prediction`, :class:`FitReport`, the backend card, config coercion and checkpoint I/O
(docs/architecture.md, 'The backend interface')."""

from topocli.api.card import BackendCard, lazy_attributes
from topocli.api.checkpoint import load_checkpoint, save_checkpoint
from topocli.api.config import config_from_dict
from topocli.api.localizer import (
    MAX_DEPTH,
    STAGES,
    TOP_K,
    FitReport,
    Localizer,
    NoConfig,
    Prediction,
    StageTimer,
    check_modalities,
    rank_depth,
    rank_scores,
    ranking_depth,
    top_order,
)

__all__ = [
    "MAX_DEPTH",
    "STAGES",
    "TOP_K",
    "BackendCard",
    "FitReport",
    "Localizer",
    "NoConfig",
    "Prediction",
    "StageTimer",
    "check_modalities",
    "config_from_dict",
    "lazy_attributes",
    "load_checkpoint",
    "rank_depth",
    "rank_scores",
    "ranking_depth",
    "save_checkpoint",
    "top_order",
]
