"""Active localisation (topocli.active): nearest-neighbour Q-learning, routes, the CLI."""

import json

import numpy as np
import pytest

from topocli.active import NNQ, Route, place_state


def test_nnql_on_a_toy_mdp_converges_to_the_optimal_action():
    """Start state A; action a leads to state B_a, from which every action ends the episode
    with reward r_a = 0.2, 1.0, 0.5: the optimal first action is 1, worth γ · 1.0."""
    gamma, rewards = 0.9, [0.2, 1.0, 0.5]
    start = np.array([1.0, 0.0], dtype=np.float32)
    after = [np.array([0.0, 1.0 + a], dtype=np.float32) for a in range(3)]
    q = NNQ(dim=2, n_actions=3, k=1, alpha=0.1, gamma=gamma)
    rng = np.random.default_rng(0)
    for _ in range(3000):
        q.anchor(start, key="A")
        a = q.act(start, rng, epsilon=0.3)
        b = after[a]
        q.anchor(b, key=("B", a))
        q.update(b, q.act(b, rng, epsilon=0.3), rewards[a])  # the final reward
        q.update(start, a, gamma * float(q.values(b).max()))
    v = q.values(start)
    assert int(np.argmax(v)) == 1
    assert v[1] == pytest.approx(gamma * 1.0, abs=0.02)
    assert v[0] == pytest.approx(gamma * 0.2, abs=0.05) and v[2] == pytest.approx(
        gamma * 0.5, abs=0.05
    )
    assert q.act(start, rng) == 1 and len(q.states) == 4


def test_nnq_values_average_the_k_nearest_anchors():
    q = NNQ(dim=1, n_actions=2, k=2, alpha=1.0, gamma=0.9)
    for x in (0.0, 1.0, 10.0):
        q.anchor(np.array([x], dtype=np.float32), key=x)
    q.q[:] = [[1, 0], [3, 0], [100, 0]]
    assert q.values(np.array([0.4], dtype=np.float32)) == pytest.approx([2.0, 0.0])
    q.update(np.array([0.4], dtype=np.float32), 1, 5.0)  # alpha 1: both neighbours take 5
    assert q.q[:, 1] == pytest.approx([5, 5, 0])


def test_route_moves_forward_by_metres_and_stops_at_its_end():
    poses = np.array([[0.5 * i, 0.0, 0.0, 0.0] for i in range(7)])  # 3 m in 0.5 m steps
    r = Route(poses=poses, scores=np.zeros((7, 2)), gt_macro=np.zeros(7, dtype=int))
    assert r.advance(0, 1.0) == 2 and r.advance(1, 0.7) == 3 and r.advance(4, 5.0) == 6


def test_place_state_is_the_reciprocal_rank_of_each_place():
    scores = np.array([0.1, 0.9, 0.5, 0.4])  # micro → places 0, 0, 1, 2
    s = place_state(scores, np.array([0, 0, 1, 2]), 3)
    assert s == pytest.approx([1.0, 1 / 2, 1 / 3])


def test_active_train_and_eval_cli(tiny_dataset, tmp_path, cli):
    pol = tmp_path / "nbv"
    r = cli("active", "train", tiny_dataset, "--backend", "s2g:knn", "--set", "train",
            "--param", "active.step=0.2", "--param", "active.episodes=200",
            "--param", "active.test_episodes=100",
            "--out", pol)  # fmt: skip
    assert r.code == 0, r
    doc = json.loads((pol / "policy.json").read_text())
    assert doc["environments"]["train-000"]["anchors"] > 10 and doc["config"]["step"] == 0.2
    r = cli("active", "eval", tiny_dataset, "--policy", pol, "--set", "tr-t",
            "--out", tmp_path / "res.json")  # fmt: skip
    assert r.code == 0, r
    res = json.loads((tmp_path / "res.json").read_text())
    for row in ("VPR (random actions)", "VPR + NBV"):
        assert 0 <= res["summary"][row]["top1"] <= 1 and res["summary"][row]["metres"] > 0
    assert res["paired"]["frames"] == 100 * 4
    r = cli("active", "eval", tiny_dataset, "--policy", pol, "--set", "test")
    assert r.code == 2 and "no planner for environment test-000" in r.err
    r = cli("active", "eval", tiny_dataset, "--policy", tmp_path, "--set", "tr-t")
    assert r.code == 2 and "not a topocli policy" in r.err
    r = cli("active", "train", tiny_dataset, "--backend", "sad+seq", "--out", tmp_path / "x")
    assert r.code == 2 and "plans from single views" in r.err


def test_the_planner_learns_where_to_look_and_beats_random_moves():
    """A corridor of 40 places 1 m apart whose every fourth place holds a landmark: a view
    there names its place; any other view names only its place's position between landmarks
    (all places with the same remainder mod 4 score alike). With one move of 1–4 m before the
    last view, the move that ends on a landmark localises; random moves find one a quarter of
    the time. The planner must learn from the state which move that is: from a view 1, 2 or
    3 m past a landmark, the move of 3, 2 or 1 m to the next one (a view at a landmark is a
    state of its own for each landmark, learned more slowly)."""
    from helpers import make_graph

    from topocli.active import ActiveConfig, Environment, Route, evaluate, train_planner

    n = 40
    g = make_graph(n, [(i, i + 1) for i in range(n - 1)], positions=[(i, 0, 0) for i in range(n)])
    x = np.arange(0, n - 1, 0.25)
    gt = np.rint(x).astype(int)
    scores = np.zeros((len(x), n))
    for f, p in enumerate(gt):
        if p % 4 == 0:
            scores[f, p] = 1.0
        else:
            scores[f, np.arange(p % 4, n, 4)] = 1.0
    poses = np.c_[x, np.zeros_like(x), np.zeros_like(x), np.zeros_like(x)]
    cfg = ActiveConfig(views=2, actions=4, step=1.0, episodes=1500, test_episodes=400)
    env = Environment(g, [Route(poses, scores, gt)], cfg)
    q = train_planner(env, cfg.episodes, np.random.default_rng(0))
    res = evaluate(
        env,
        {"random": lambda s, r: int(r.integers(cfg.actions)), "nbv": lambda s, r: q.act(s, r)},
        cfg.test_episodes,
        seed=1,
    )
    rng = np.random.default_rng(0)
    moves = {(int(p % 4), q.act(env.state(0, f), rng) + 1) for f, p in enumerate(gt) if p % 4}
    assert moves == {(1, 3), (2, 2), (3, 1)}  # every such frame: metres to the next landmark
    nbv, rnd = res["nbv"]["top1_final"], res["random"]["top1_final"]
    assert rnd < 0.45 and nbv > rnd + 0.25, (nbv, rnd)  # measured: 0.66 against 0.36
