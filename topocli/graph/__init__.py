"""Topological graphs: the model, graph.json io with validation, export and plotting."""

from topocli.graph.io import load_graph, save_graph
from topocli.graph.model import EDGE_KINDS, MACRO_KINDS, Edge, MacroNode, MicroNode, TopoGraph

__all__ = [
    "EDGE_KINDS",
    "MACRO_KINDS",
    "Edge",
    "MacroNode",
    "MicroNode",
    "TopoGraph",
    "load_graph",
    "save_graph",
]
