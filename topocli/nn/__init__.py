"""Neural building blocks shared by several backends (NetVLAD pooling, graph layers, losses).

Importing them switches torch to its deterministic algorithms: on CPU, the default kernels of
``index_add_`` / ``scatter`` / ``index_put_(accumulate=True)`` (segment means, per-graph
softmax, their gradients) sum in a run-dependent order, and two trainings with one ``--seed``
drifted apart from the second epoch on (measured on the demo: GOLN's epoch-2 loss 3.3092 vs
3.3120, then different best epochs). Results must be deterministic for a given seed.
"""

import torch

torch.use_deterministic_algorithms(True, warn_only=True)
