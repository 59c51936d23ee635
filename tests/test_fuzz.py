"""Property-based fuzzing: the graph loader returns a valid graph or raises a
clean TopocliError, never anything else; the metrics stay in [0, 1], R@N is monotone in N, R@1
equals OHA, and mean ± std over environments ignores their order — end to end through
``evaluate`` too, under shuffled runs and renamed environments."""

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, reject, settings
from hypothesis import strategies as st

from topocli.core.errors import TopocliError
from topocli.eval import metrics as M
from topocli.graph.io import GRAPH_SCHEMA, graph_from_dict

JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-5, 5)
    | st.floats(allow_nan=True)
    | st.text(max_size=4),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=12,
)


def _valid_doc(n: int) -> dict:
    return {
        "schema": GRAPH_SCHEMA,
        "units": "m",
        "macro_nodes": [
            {
                "id": i,
                "position": [float(i), 0.0, 1.0],
                "kind": "region",
                "views": [{"id": i, "yaw": 0.0, "image": f"images/{i}.png"}],
            }
            for i in range(n)
        ],
        "edges": [
            {"source": i, "target": i + 1, "length": 1.0, "kind": "free-line"} for i in range(n - 1)
        ],
    }


def _mutate(doc, path, value):
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value


PATHS = [
    ("schema",),
    ("macro_nodes",),
    ("edges",),
    ("meta",),
    ("macro_nodes", 0),
    ("macro_nodes", 0, "id"),
    ("macro_nodes", 0, "position"),
    ("macro_nodes", 0, "kind"),
    ("macro_nodes", 0, "views"),
    ("macro_nodes", 0, "views", 0),
    ("macro_nodes", 0, "views", 0, "id"),
    ("macro_nodes", 0, "views", 0, "yaw"),
    ("macro_nodes", 0, "views", 0, "image"),
    ("edges", 0),
    ("edges", 0, "source"),
    ("edges", 0, "target"),
    ("edges", 0, "length"),
    ("edges", 0, "kind"),
]


FIXTURE_OK = [HealthCheck.function_scoped_fixture]  # ``examples`` counts across examples


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow, *FIXTURE_OK])
@given(n=st.integers(1, 4), path=st.sampled_from(PATHS), value=JSON)
def test_graph_loader_returns_a_graph_or_a_clean_error(n, path, value, examples):
    doc = _valid_doc(n)
    if path[0] == "edges" and n == 1 and len(path) > 1:
        reject()  # a one-node graph has no edge to mutate
    _mutate(doc, path, value)
    doc = json.loads(json.dumps(doc, allow_nan=True))
    try:
        g = graph_from_dict(doc, None, "fuzz/graph.json", check_files=False)
    except TopocliError as exc:
        assert exc.message.startswith("fuzz/graph.json"), exc.message
        assert "\n" not in exc.message
    else:
        assert g.n_macro >= 1 and g.n_micro == len(g.macro_of)
    examples.ran()


@st.composite
def rankings(draw):
    m = draw(st.integers(1, 6))
    k = draw(st.integers(1, 12))
    width = draw(st.integers(1, 10))
    ranked = np.array(
        draw(
            st.lists(
                st.lists(st.integers(0, m - 1), min_size=width, max_size=width),
                min_size=k,
                max_size=k,
            )
        )
    )
    gt = np.array(draw(st.lists(st.integers(0, m - 1), min_size=k, max_size=k)))
    hops = np.full((m, m), np.inf)
    np.fill_diagonal(hops, 0)
    for i in range(m - 1):  # a path graph, optionally cut
        if draw(st.booleans()):
            hops[i, i + 1] = hops[i + 1, i] = 1
    for via in range(m):  # Floyd–Warshall closure
        hops = np.minimum(hops, hops[:, via, None] + hops[None, via, :])
    return ranked, gt, hops


@settings(max_examples=300, suppress_health_check=FIXTURE_OK)
@given(data=rankings())
def test_metrics_are_rates_monotone_and_consistent(data, examples):
    ranked, gt, hops = data
    mna = M.macro_node_accuracy(ranked[:, 0], gt)
    oha = M.one_hop_accuracy(ranked[:, 0], gt, hops)
    rn = M.hop_recall_at_n(ranked, gt, hops, range(1, 11))
    assert 0 <= mna <= oha <= 1
    assert all(0 <= v <= 1 for v in rn.values())
    vals = [rn[n] for n in range(1, 11)]
    assert all(a <= b for a, b in zip(vals, vals[1:], strict=False))
    assert rn[1] == oha
    examples.ran()


@settings(max_examples=200, suppress_health_check=FIXTURE_OK)
@given(values=st.lists(st.floats(0, 1), min_size=1, max_size=8), rnd=st.randoms())
def test_mean_std_ignores_environment_order(values, rnd, examples):
    per_env = {f"e{k}": v for k, v in enumerate(values)}
    keys = list(per_env)
    rnd.shuffle(keys)
    shuffled = {k: per_env[k] for k in keys}
    a, b = M.mean_std(per_env), M.mean_std(shuffled)
    assert np.isclose(a[0], b[0]) and np.isclose(a[1], b[1])
    examples.ran()


def _fake_runs(n_envs: int, seed: int, graph):
    """Random top-10 rankings over ``graph`` for 1–3 sequences in each of ``n_envs``
    environments (all sharing the graph), some frames without ground truth."""
    from topocli.eval.runner import SequenceRun

    rng = np.random.default_rng(seed)
    runs = []
    for e in range(n_envs):
        for s in range(int(rng.integers(1, 4))):
            k = int(rng.integers(1, 9))
            ranking = np.stack([rng.permutation(graph.n_micro)[:10] for _ in range(k)])
            gt_micro = rng.integers(0, graph.n_micro, k)
            gt_micro[rng.random(k) < 0.2] = -1
            gt_macro = np.where(gt_micro >= 0, graph.macro_of[np.maximum(gt_micro, 0)], -1)
            pos = graph.positions[np.maximum(gt_macro, 0)] + rng.normal(0, 0.5, (k, 3))
            runs.append(
                SequenceRun(
                    f"e{e}",
                    f"s{s}",
                    "test",
                    np.arange(k),
                    np.arange(k, dtype=float),
                    ranking,
                    -np.sort(-rng.random((k, 10)), axis=1),
                    gt_micro,
                    gt_macro,
                    pos,
                )  # fmt: skip
            )
    return runs


@settings(max_examples=40, suppress_health_check=FIXTURE_OK)
@given(n_envs=st.integers(1, 5), seed=st.integers(0, 2**16), rnd=st.randoms())
def test_evaluation_ignores_the_order_and_names_of_environments(n_envs, seed, rnd, examples):
    """End to end (``evaluate``): shuffling the runs changes nothing; renaming the
    environments by a permutation moves the per-environment values with their names and keeps
    every mean and std."""
    import dataclasses
    from types import SimpleNamespace

    from helpers import make_graph

    from topocli.eval.runner import BackendRun, evaluate

    graph = make_graph(6, [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (1, 4)], views=2)
    runs = _fake_runs(n_envs, seed, graph)
    ids = [f"e{e}" for e in range(n_envs)]
    data = SimpleNamespace(environments={e: SimpleNamespace(graph=graph) for e in ids},
                           recall_radius_m=1.0)  # fmt: skip
    base = evaluate(data, BackendRun("x", runs, {}), ["test"])["test"]
    shuffled = list(runs)
    rnd.shuffle(shuffled)
    again = evaluate(data, BackendRun("x", shuffled, {}), ["test"])["test"]
    assert json.dumps(again, sort_keys=True) == json.dumps(base, sort_keys=True)
    perm = list(ids)
    rnd.shuffle(perm)
    rename = dict(zip(ids, perm, strict=True))
    renamed = [dataclasses.replace(r, env_id=rename[r.env_id]) for r in runs]
    other = evaluate(data, BackendRun("x", renamed, {}), ["test"])["test"]
    assert other["n_envs"] == base["n_envs"] and other["n_frames"] == base["n_frames"]
    assert set(other["metrics"]) == set(base["metrics"])
    for name, m in base["metrics"].items():
        o = other["metrics"][name]
        assert np.isclose(o["mean"], m["mean"]) and np.isclose(o["std"], m["std"]), name
        assert {rename[e]: v for e, v in m["per_env"].items()} == o["per_env"], name
        assert 0 <= m["mean"] <= 1 or not name.startswith(("mna", "oha", "r@", "vpr@")), name
    examples.ran()


# -- the dataset loader: dataset.json fields and frames.csv cells --------------------------
DATASET_PATHS = [
    ("schema",),
    ("name",),
    ("sets",),
    ("recall_radius_m",),
    ("ground_truth",),
    ("meta",),
    ("environments",),
    ("environments", 0),
    ("environments", 0, "id"),
    ("environments", 0, "graph"),
    ("environments", 0, "occupancy"),
    ("environments", 0, "sequences"),
    ("environments", -1, "sequences", 0),
    ("environments", -1, "sequences", 0, "id"),
    ("environments", -1, "sequences", 0, "set"),
    ("environments", -1, "sequences", 0, "path"),
]

CELL = st.one_of(
    st.text(max_size=6),
    st.sampled_from(["nan", "inf", "-1", "1e9", "0.5", "", "3", "-0"]),
    st.integers(-3, 100).map(str),
)


@pytest.fixture(scope="module")
def fuzz_dataset(tmp_path_factory):
    from topocli.sim.toy_dataset import generate_toy_dataset

    out = tmp_path_factory.mktemp("fuzz") / "ds"
    generate_toy_dataset(out, "tiny", seed=0)
    return out


def _load_or_clean_error(root):
    """A clean error names a file of the dataset (dataset.json, or the graph or frames.csv
    a mutated field points at)."""
    from topocli.data.native import load_dataset

    try:
        ds = load_dataset(root)
    except TopocliError as exc:
        assert exc.message.startswith(str(root)), exc.message
        assert "\n" not in exc.message
        return
    assert ds.environments and all(len(s) > 0 for s in ds.sequences())


@settings(max_examples=150, suppress_health_check=list(HealthCheck))
@given(path=st.sampled_from(DATASET_PATHS), value=JSON)
def test_dataset_loader_returns_a_dataset_or_a_clean_error(fuzz_dataset, path, value, examples):
    dfile = fuzz_dataset / "dataset.json"
    original = dfile.read_text()
    try:
        doc = json.loads(original)
        try:
            _mutate(doc, path, value)
        except (KeyError, IndexError, TypeError):
            reject()  # the path does not exist in this document
        dfile.write_text(json.dumps(doc, allow_nan=True))
        _load_or_clean_error(fuzz_dataset)
        examples.ran()
    finally:
        dfile.write_text(original)


@settings(max_examples=150, suppress_health_check=list(HealthCheck))
@given(row=st.integers(1, 3), col=st.integers(0, 12), value=CELL)
def test_frames_loader_returns_a_dataset_or_a_clean_error(fuzz_dataset, row, col, value, examples):
    import csv
    import io

    fcsv = sorted(fuzz_dataset.glob("envs/test-*/sequences/*/frames.csv"))[0]
    original = fcsv.read_text()
    try:
        rows = list(csv.reader(io.StringIO(original)))
        if col >= len(rows[0]) or row >= len(rows):
            reject()  # no such cell in this frames.csv
        rows[row][col] = value
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows(rows)
        fcsv.write_text(buf.getvalue())
        _load_or_clean_error(fuzz_dataset)
        examples.ran()
    finally:
        fcsv.write_text(original)
