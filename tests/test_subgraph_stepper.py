"""The k-hop window stepper of the graph localizers (topocli.methods.subgraph) on a path of
places with a stand-in network, every rule worked out by hand: where the window is centred and
when it moves, when it is lost, that the recurrent state is carried row by row, and which
prepared windows the cache keeps."""

from types import SimpleNamespace

import numpy as np
import torch
from helpers import make_graph

from topocli.methods.subgraph import SubgraphStepper

N = 12  # places 0 … 11 on a path, one view each


class _Net:
    """A prepared window: probabilities ∝ exp(20 · x·u) over its nodes; the state counts the
    steps each node has taken part in."""

    def __init__(self, x_rows):
        self.x = x_rows

    def step(self, u, state):
        logp = torch.log_softmax(20.0 * (self.x @ u[0]), dim=0)
        ones = torch.ones(len(self.x), 1)
        return logp, ones if state is None else state + ones


def _stepper(hops=2, lost_margin=0.1, lost_below=0.05):
    g = make_graph(N, [(i, i + 1) for i in range(N - 1)])
    x = np.eye(N, dtype=np.float32)  # place i's feature is e_i
    prepared = []

    def prepare(sub, rows):
        prepared.append(sub.n_macro)
        return _Net(rows)

    cfg = SimpleNamespace(subgraph_hops=hops, lost_below=lost_below, lost_margin=lost_margin)
    return SubgraphStepper(g, x, prepare, cfg), prepared


def _frame(place, blend=None):
    u = torch.zeros(1, N)
    u[0, place] = 1.0
    if blend is not None:  # (other place, its weight)
        u[0, blend[0]] = blend[1]
    return u


def test_the_window_follows_the_estimate_once_it_is_beyond_half_the_window():
    s, _ = _stepper(hops=4)  # re-centred when the estimate lies more than 2 hops out
    centres = []
    for place in (0, 1, 2, 3, 4, 5):
        micro, p = s.step(_frame(place))
        assert micro[int(np.argmax(p))] == place  # the window holds the camera
        centres.append(s.centre)
    # from 0: places 1 and 2 stay within 2 hops; 3 is 3 hops out, so the window moves to 3;
    # 4 and 5 are 1 and 2 hops from it
    assert centres == [0, 0, 0, 3, 3, 3]
    assert s.relocalisations == 1 and s.steps == 6  # only the first frame searched the map


def test_the_state_is_carried_row_by_row_and_reset_when_lost():
    s, _ = _stepper(hops=2)
    taken = np.zeros(N)
    for place in (0, 2, 2, 4, 4, 2, 2, 0):
        micro, _ = s.step(_frame(place))
        taken[micro] += 1
    # every node's count is the number of steps whose window held it, whatever windows it
    # left and re-entered in between (nodes never in a window: zero)
    assert s.state.squeeze(1).tolist() == taken.tolist()
    assert taken[0] > 0 and taken[6] > 0 and taken[7] == 0
    # a frame far from the window: lost, re-localised, the state of the wrong place dropped
    micro, _ = s.step(_frame(10))
    assert s.relocalisations == 2 and s.centre == 10
    assert s.state.squeeze(1)[micro].tolist() == [1.0] * len(micro)
    assert s.state.squeeze(1)[:7].sum() == 0


def test_lost_when_a_place_outside_is_more_than_the_margin_more_like_the_frame():
    # at place 0 (window 0 … 2), a frame that is place 1 and, a little more, place 8
    for weight, lost in ((1.05, False), (1.3, True)):
        s, _ = _stepper(hops=2, lost_margin=0.1, lost_below=0.0)
        s.step(_frame(0))
        u = _frame(1, blend=(8, weight))
        s.step(u)
        # cosines: place 8 · u = w / √(1 + w²), place 1 · u = 1 / √(1 + w²)
        assert (s.relocalisations == 2) is lost, weight
    # a margin of 0 still searches every frame: any place outside more like the frame is lost
    s, _ = _stepper(hops=2, lost_margin=0.0, lost_below=0.0)
    s.step(_frame(0))
    s.step(_frame(1))
    assert s.relocalisations == 1
    s.step(_frame(1, blend=(8, 1.01)))
    assert s.relocalisations == 2 and s.centre == 8
    # with a negative margin the map is searched only on doubt (a low probability)
    for margin in (0.0, -1.0):
        s, _ = _stepper(hops=2, lost_margin=margin, lost_below=0.6)
        s.step(_frame(0))
        s.step(_frame(1, blend=(2, 1.0)))  # best 0.5 < 0.6 inside: lost, search, re-localise
        assert s.relocalisations == 2, margin


def test_prepared_windows_are_cached_least_recently_used_first():
    s, prepared = _stepper(hops=1)
    s.CACHE = 2
    for centre in (0, 5, 0, 9):
        s.window(centre)
    assert list(s._windows) == [0, 9]  # 5 was the least recently used
    assert len(prepared) == 3  # centre 0 was prepared once, then taken from the cache
    s.window(0)
    assert len(prepared) == 3 and list(s._windows) == [9, 0]


class _PairNet(_Net):
    """A prepared window whose state is a pair (an LSTM's h and c): h counts the steps, c
    holds each node's own feature."""

    def step(self, u, state):
        logp = torch.log_softmax(20.0 * (self.x @ u[0]), dim=0)
        ones = torch.ones(len(self.x), 1)
        h = ones if state is None else state[0] + ones
        return logp, (h, self.x.clone())


def test_a_pair_of_states_starts_from_nothing_and_is_carried_row_by_row():
    g = make_graph(N, [(i, i + 1) for i in range(N - 1)])
    x = np.eye(N, dtype=np.float32)
    cfg = SimpleNamespace(subgraph_hops=2, lost_below=0.05, lost_margin=0.1)
    s = SubgraphStepper(g, x, lambda sub, rows: _PairNet(rows), cfg)
    taken = np.zeros(N)
    for place in (0, 2, 4):
        micro, _ = s.step(_frame(place))
        taken[micro] += 1
    h, c = s.state
    assert h.shape == (N, 1) and c.shape == (N, N)
    assert h.squeeze(1).tolist() == taken.tolist()
    seen = taken > 0  # a node's c is its own feature once a window held it, zero before
    assert torch.equal(c[seen], torch.eye(N)[seen]) and not c[~seen].any()


def test_the_window_and_its_network_live_on_the_stepper_s_device():
    """Checked on torch's meta device (no data: any device but the CPU shows where tensors
    are put)."""
    g = make_graph(N, [(i, i + 1) for i in range(N - 1)])
    devices = []

    def prepare(sub, rows):
        devices.append(rows.device)
        return _Net(rows)

    cfg = SimpleNamespace(subgraph_hops=2, lost_below=0.05, lost_margin=0.1)
    s = SubgraphStepper(g, np.eye(N, dtype=np.float32), prepare, cfg, device="meta")
    win = s.window(4)
    assert devices == [torch.device("meta")] and win.micro_t.device == torch.device("meta")
    assert win.micro.tolist() == [2, 3, 4, 5, 6]
    from topocli.methods.subgraph import _scatter

    new = torch.ones(3, 2, device="meta")
    out = _scatter(None, new, torch.arange(3, device="meta"), 7)
    assert out.device == torch.device("meta") and out.shape == (7, 2)


def test_the_map_is_searched_only_when_a_test_needs_it():
    for margin, searches in ((0.1, 5), (-1.0, 1)):
        s, _ = _stepper(hops=2, lost_margin=margin)
        calls = []

        def counted(q, k, search=s.search.search, calls=calls):
            calls.append(k)
            return search(q, k)

        s.search.search = counted
        for place in (0, 1, 1, 2, 1):
            s.step(_frame(place))
        # with the similarity test on, every frame; without it, the first frame only
        assert len(calls) == searches and s.relocalisations == 1, margin


def test_lost_below_and_the_margin_are_strict_bounds():
    # a frame like no node of the window 0 … 3 (hops 3 from place 0): each of its four nodes
    # has probability 0.25 exactly
    u = torch.zeros(1, N)
    u[0, 11] = 1.0
    p = torch.log_softmax(torch.zeros(4), 0).exp().numpy().astype(np.float64)
    assert p.max() == 0.25  # the premise: the uniform probability is exactly 0.25
    for below, lost in ((0.25, False), (0.2500001, True)):
        s, _ = _stepper(hops=3, lost_margin=-1.0, lost_below=below)
        s.step(_frame(0))
        s.step(u)
        assert (s.relocalisations == 2) is lost, below
    # cosines 0.5 inside (place 0) and 0.75 outside (place 9), every value exact in binary:
    # a margin of exactly their difference is not lost, a hair less is
    u = torch.zeros(1, N)
    u[0, 0], u[0, 9] = 0.5, 0.75
    u[0, 5] = u[0, 6] = u[0, 7] = 0.25  # |u|² = 0.25 + 0.5625 + 3 · 0.0625 = 1
    for margin, lost in ((0.25, False), (0.2499, True)):
        s, _ = _stepper(hops=2, lost_margin=margin, lost_below=0.0)
        s.step(_frame(0))  # window 0 … 2
        s.step(u)
        assert (s.relocalisations == 2) is lost, margin


def test_the_map_s_features_are_held_in_float32_and_large_maps_get_an_approximate_index():
    g = make_graph(N, [(i, i + 1) for i in range(N - 1)])
    cfg = SimpleNamespace(subgraph_hops=2, lost_below=0.05, lost_margin=0.1)
    s = SubgraphStepper(g, np.eye(N), lambda sub, rows: _Net(rows), cfg, seed=7)
    assert s.xn.dtype == np.float32 and s.search.kind == "exact" and s.search.seed == 7
    s = SubgraphStepper(g, np.eye(N), lambda sub, rows: _Net(rows), cfg)
    assert s.search.seed == 0
    rng = np.random.default_rng(0)
    for n, kind in ((10_000, "exact"), (10_001, "pq")):
        big = SimpleNamespace(n_micro=n)
        feats = rng.normal(size=(n, 16)).astype(np.float32)
        s = SubgraphStepper(big, feats, None, cfg)
        assert s.search.kind == kind, n
