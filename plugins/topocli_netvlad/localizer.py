"""The Localizer of ``netvlad`` (and the modules it needs), loaded on first use: the package
(topocli_netvlad/__init__.py) holds the description and the card that ``topocli backends`` reads."""

from __future__ import annotations

from topocli.methods.retrieval import NetVLADBase, NetVLADConfig
from topocli_netvlad import CARD

__all__ = ["NetVLADConfig", "NetVLADLocalizer"]


class NetVLADLocalizer(NetVLADBase):
    card = CARD
