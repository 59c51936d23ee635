"""Message passing on a k-hop window of a large graph (the graph localizers at building scale).

A graph localizer's step costs O(micro nodes): every node takes part in every frame (GRNN: 16 ms
at 1 200 micro nodes, linear in the graph). A camera moves a few places between frames, so on a
large map the step runs on the *k-hop subgraph* around the recent estimate instead: the macro
nodes within ``subgraph_hops`` hops of it, their views and the edges among them, with the
network's recurrent state carried for those nodes (rows of one state over the whole graph; a node
entering the window starts from zero). Nodes outside the window score 0.

Every frame, the micro node whose node feature is closest (cosine) to the frame's is searched over
the whole map (topocli.search.index). The window is re-centred on its place ("re-localisation")
on the first frame of a sequence (there is no previous estimate) and when the window is lost:
its best probability falls below ``lost_below``, or that map-wide nearest place lies outside
the window and is more than ``lost_margin`` more similar to the frame than anything inside it
(``lost_margin`` < 0 turns that test off).

The window follows the estimate with hysteresis: it is re-centred on the estimate once that lies
more than k/2 hops from its centre, so a window is prepared (the network's frame-independent
terms, the sparse operators) every k/2 places, not every frame; prepared windows are kept in a
small LRU cache, as a camera revisits its recent centres.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np
import torch

from topocli.features.pca import unit_rows
from topocli.graph.model import TopoGraph


class Window:
    """One prepared k-hop window: its micro ids in the full graph, each one's hop count from
    the centre, and the network's step."""

    def __init__(self, micro: np.ndarray, depth: np.ndarray, prepared: Any, macros, device):
        self.micro = micro
        self.macros = frozenset(int(m) for m in macros)
        self.depth = depth
        self.micro_t = torch.from_numpy(micro).to(device)
        self.prepared = prepared


class SubgraphStepper:
    """Steps ``prepare_fn``'s network on k-hop windows of ``graph`` (see the module docstring).

    ``prepare_fn(sub_graph, x_rows)`` prepares the network on a subgraph with the node features
    ``x_rows`` (its rows of the full feature matrix ``x``, on ``device``).
    """

    CACHE = 64

    def __init__(
        self, graph: TopoGraph, x: np.ndarray, prepare_fn, config, seed: int = 0, device="cpu"
    ):
        from topocli.search.index import MapIndex, SearchConfig

        self.graph, self.x, self.prepare_fn = graph, x, prepare_fn
        self.device = torch.device(device)
        self.hops, self.lost_below = config.subgraph_hops, config.lost_below
        self.lost_margin = config.lost_margin
        self.xn = unit_rows(np.asarray(x, dtype=np.float32))
        # approximate above 10 000 micro nodes: an exact search of every frame would cost more
        # than the window's step (16 ms over 80 000 × 512 features on one thread)
        self.search = MapIndex(self.xn, SearchConfig(index_above=10_000), seed)
        self._windows: OrderedDict[int, Window] = OrderedDict()
        self.relocalisations = 0
        self.steps = 0
        self.reset()

    def reset(self) -> None:
        self.centre: int | None = None
        self.state: Any = None  # the recurrent state over all micro nodes (None: none yet)

    def window(self, centre: int) -> Window:
        win = self._windows.get(centre)
        if win is None:
            macros, hops = self.graph.within_hops(centre, self.hops)
            sub, micro = self.graph.subgraph(macros)
            depth = hops[np.searchsorted(macros, self.graph.macro_of[micro])]
            prepared = self.prepare_fn(sub, torch.from_numpy(self.x[micro]).to(self.device))
            win = Window(micro, depth, prepared, macros, self.device)
            self._windows[centre] = win
            while len(self._windows) > self.CACHE:
                self._windows.popitem(last=False)
        else:
            self._windows.move_to_end(centre)
        return win

    def step(self, u: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """(the window's micro ids, their probabilities) for the frame features ``u`` (1 × d)."""
        self.steps += 1
        q = unit_rows(u.cpu().numpy().reshape(1, -1))[0]
        # the micro node most like the frame, map-wide: searched when the first frame or a lost
        # test needs it (every frame with the similarity test on, only on doubt without it)
        nearest = None if self.centre is not None and self.lost_margin < 0 else self._nearest(q)
        if self.centre is None:
            self.centre, self.relocalisations = nearest[0], self.relocalisations + 1
        win = self.window(self.centre)
        p = self._step_on(win, u)
        if self._lost(win, p, nearest, q):
            nearest = nearest or self._nearest(q)
            self.centre, self.relocalisations = nearest[0], self.relocalisations + 1
            self.state = None  # a state from the wrong place would mislead
            win = self.window(self.centre)
            p = self._step_on(win, u)
        best = int(np.argmax(p))
        # re-centred once the estimate is more than half the window from the centre: the
        # camera keeps half a window of margin, and a window is prepared every k/2 places
        if win.depth[best] > self.hops // 2:
            self.centre = int(self.graph.macro_of[win.micro[best]])
        return win.micro, p

    def _nearest(self, q: np.ndarray) -> tuple[int, float]:
        """(the place of the micro node most like the frame over the whole map, its cosine)."""
        ids, sims = self.search.search(q, 1)
        return int(self.graph.macro_of[ids[0]]), float(sims[0])

    def _lost(self, win: Window, p: np.ndarray, nearest, q: np.ndarray) -> bool:
        """The window no longer holds the camera: its best probability is below
        ``lost_below``, or the map's most similar place (``nearest``: place, cosine) lies
        outside it and is more than ``lost_margin`` more similar to the frame than anything
        inside it."""
        if p.max() < self.lost_below:
            return True
        if self.lost_margin < 0 or nearest[0] in win.macros:
            return False
        return nearest[1] > float((self.xn[win.micro] @ q).max()) + self.lost_margin

    def _step_on(self, win: Window, u: torch.Tensor) -> np.ndarray:
        logp, new = win.prepared.step(u, _gather(self.state, win.micro_t))
        self.state = _scatter(self.state, new, win.micro_t, self.graph.n_micro)
        return logp.exp().cpu().numpy().astype(np.float64)


def _gather(state: Any, rows: torch.Tensor) -> Any:
    if state is None:
        return None
    if isinstance(state, tuple):
        return tuple(_gather(s, rows) for s in state)
    return state.index_select(0, rows)


def _scatter(state: Any, new: Any, rows: torch.Tensor, n: int) -> Any:
    """``new`` (the window's rows) written into the whole graph's state (zeros where unset)."""
    if new is None:
        return None
    if isinstance(new, tuple):
        old = state if isinstance(state, tuple) else (None,) * len(new)
        return tuple(_scatter(o, s, rows, n) for o, s in zip(old, new, strict=True))
    if state is None:
        state = torch.zeros((n, *new.shape[1:]), dtype=new.dtype, device=new.device)
    state.index_copy_(0, rows, new)
    return state
