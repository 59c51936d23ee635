"""topocli: vision-based topological localization toolkit.

Public API for backends and users: the graph model, the data model, the Localizer interface and
the metric suite. Plugins import only from here and from the modules named in docs/writing-a-backend.md.
"""

from topocli.api import FitReport, Localizer, Prediction
from topocli.core.errors import TopocliError
from topocli.data.model import Dataset, Environment, Frame, Sequence
from topocli.graph.model import Edge, MacroNode, MicroNode, TopoGraph

__version__ = "0.1.0"

__all__ = [
    "Dataset",
    "Edge",
    "Environment",
    "FitReport",
    "Frame",
    "Localizer",
    "MacroNode",
    "MicroNode",
    "Prediction",
    "Sequence",
    "TopoGraph",
    "TopocliError",
    "__version__",
]
