"""Process-wide torch settings that every torch-based backend applies when it is built, and the
device a `--device` value names."""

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


DEVICE_KINDS = ("cpu", "cuda", "mps")


def resolve_device(text: str | None = "auto") -> str:
    """The torch device a ``--device`` value names, canonical (``cpu``, ``cuda:N``, ``mps``):
    ``auto`` is the first CUDA device where there is one — ``cuda:0|cpu``, the CPU kept for the
    backends that do not run on a GPU (:func:`topocli.backends.factory.pick_device`) — else the
    CPU. A device this machine lacks is an :class:`~topocli.core.errors.InputError` (exit 2)
    naming it."""
    import re

    from topocli.core.errors import InputError

    value = "auto" if text is None else str(text).strip().lower()
    if value == "auto":
        return "cuda:0|cpu" if torch.cuda.is_available() else "cpu"
    if value == "cpu":
        return "cpu"
    if value == "mps":
        if not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
            raise InputError(
                "--device mps: this machine has no MPS device", hint="use --device cpu"
            )
        return "mps"
    m = re.fullmatch(r"cuda(?::(\d+))?", value)
    if m is None:
        raise InputError(f"--device {text!r}: expected auto, cpu, cuda, cuda:N or mps")
    k = int(m.group(1) or 0)
    n = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if k >= n:
        raise InputError(
            f"--device {text}: this machine has {n} CUDA device{'s' if n != 1 else ''}"
            + (f" (cuda:0 … cuda:{n - 1})" if n > 1 else ""),
            hint="use --device cpu, or auto to take a GPU where there is one",
        )
    return f"cuda:{k}"
