"""Process-wide torch settings that every torch-based backend applies when it is built."""

import torch


def enable_determinism() -> None:
    """Switch torch to its deterministic algorithms, for the whole process (idempotent).

    On CPU the default kernels of ``index_add_`` / ``scatter`` / ``index_put_(accumulate=True)``
    (segment means, per-graph softmax, their gradients) sum in a run-dependent order, and two
    trainings with one ``--seed`` drifted apart from the second epoch on (measured on the demo:
    GOLN's epoch-2 loss 3.3092 vs 3.3120, then different best epochs). Results must be
    deterministic for a given seed. Kernels without a deterministic version warn instead of
    failing.
    """
    if not torch.are_deterministic_algorithms_enabled():
        torch.use_deterministic_algorithms(True, warn_only=True)
