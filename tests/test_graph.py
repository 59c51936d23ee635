"""TopoGraph model, graph.json validation, export and plot."""

import json
import xml.etree.ElementTree as ET

import networkx as nx
import numpy as np
import pytest
from helpers import make_graph

from topocli.core.errors import GraphError
from topocli.graph.export import export_graph, to_node_link
from topocli.graph.io import load_graph
from topocli.graph.model import Edge, MacroNode, MicroNode, TopoGraph
from topocli.graph.plot import plot_graph


def _doc(tmp_path):
    make_graph(3, [(0, 1), (1, 2)], views=2, root=tmp_path)
    return json.loads((tmp_path / "graph.json").read_text())


def _write(tmp_path, doc):
    (tmp_path / "graph.json").write_text(json.dumps(doc))
    return tmp_path


def test_round_trip_and_structure(tmp_path):
    g0 = make_graph(3, [(0, 1), (1, 2)], views=2, root=tmp_path)
    g = load_graph(tmp_path)
    assert (g.n_macro, g.n_micro, len(g.edges)) == (3, 6, 2)
    assert g.macro_of.tolist() == [0, 0, 1, 1, 2, 2]
    assert g.neighbors(1).tolist() == [0, 2]
    assert g.modalities == frozenset({"rgb"})
    assert np.array_equal(g.load_view(3), g0.load_view(3))
    nxg = g.to_networkx()
    assert nx.shortest_path_length(nxg, 0, 2) == 2
    assert nxg.nodes[1]["micro_ids"] == [2, 3]


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.update(schema="topocli.graph/0"), "unsupported schema 'topocli.graph/0'"),
        (
            lambda d: d["edges"].append({"source": 0, "target": 7, "length": 1.0}),
            "edge 0-7 refers to missing macro node 7",
        ),
        (lambda d: d["macro_nodes"][1].update(id=0), "duplicate macro node id 0"),
        (lambda d: d["macro_nodes"][1]["views"][0].update(id=0), "duplicate micro node id 0"),
        (
            lambda d: d["macro_nodes"][2]["views"][1].update(id=9),
            "micro node ids must be global and contiguous",
        ),
        (
            lambda d: d["macro_nodes"][0]["views"][0].update(image="../../etc/passwd"),
            "escapes the graph directory",
        ),
        (lambda d: d["macro_nodes"][0]["views"][0].update(image="/etc/passwd"), "is absolute"),
        (
            lambda d: d["macro_nodes"][0]["views"][0].update(image="images/missing.png"),
            "does not exist",
        ),
        (lambda d: d["macro_nodes"][0].update(kind="hallway"), "unknown kind 'hallway'"),
        (lambda d: d["edges"].append({"source": 1, "target": 1, "length": 0.0}), "self-loop"),
        (
            lambda d: d["edges"].append({"source": 1, "target": 0, "length": 1.0}),
            "duplicate edge 0-1",
        ),
        (lambda d: d["macro_nodes"][0].pop("position"), "lacks 'position'"),
        (lambda d: d["macro_nodes"][0].update(views=[]), "has no views"),
    ],
)
def test_invalid_graphs_fail_with_one_clear_message(tmp_path, mutate, message):
    doc = _doc(tmp_path)
    mutate(doc)
    with pytest.raises(GraphError) as exc:
        load_graph(_write(tmp_path, doc))
    assert message in str(exc.value)
    assert str(tmp_path / "graph.json") in str(exc.value)
    assert "\n" not in str(exc.value)


def test_missing_graph_json(tmp_path):
    with pytest.raises(GraphError, match="graph.json not found"):
        load_graph(tmp_path)


def test_not_json(tmp_path):
    (tmp_path / "graph.json").write_text("{nope")
    with pytest.raises(GraphError, match="not valid JSON"):
        load_graph(tmp_path)


def test_views_must_point_back_to_their_macro_node():
    bad = MacroNode(0, (0, 0, 0), "end", [MicroNode(0, macro=1, yaw=0.0)])
    with pytest.raises(GraphError, match="listed under macro node 0 but says 1"):
        TopoGraph([bad], [])


def test_graphml_and_node_link_export(tmp_path):
    g = make_graph(3, [(0, 1), (1, 2)], views=2, root=tmp_path / "g")
    export_graph(g, "graphml", tmp_path / "g.graphml")
    back = nx.read_graphml(tmp_path / "g.graphml")
    assert back.number_of_nodes() == 3 and back.number_of_edges() == 2
    assert back.nodes["1"]["micro_ids"] == "2 3"
    ET.parse(tmp_path / "g.graphml")
    export_graph(g, "node-link", tmp_path / "g.json")
    nl = json.loads((tmp_path / "g.json").read_text())
    assert nl == json.loads(json.dumps(to_node_link(g)))
    assert len(nl["nodes"]) == 3 and len(nl["edges"]) == 2
    assert nx.node_link_graph(nl, edges="edges").number_of_edges() == 2


def test_plot_writes_png_with_occupancy(tmp_path):
    from topocli.core.occupancy import Occupancy

    g = make_graph(3, [(0, 1), (1, 2)], kinds=["end", "corner", "branch"])
    occ = Occupancy(np.zeros((4, 10, 10), bool), 0.5, np.zeros(3))
    occ.occupied[:, 0, :] = True
    plot_graph(g, tmp_path / "g.png", occupancy=occ)
    data = (tmp_path / "g.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_edge_lengths_validated():
    m = [MacroNode(i, (i, 0, 0), "end", [MicroNode(i, i, 0.0)]) for i in range(2)]
    with pytest.raises(GraphError, match="length must be"):
        TopoGraph(m, [Edge(0, 1, float("nan"))])
