"""Process-wide torch settings that every torch-based backend applies when it is built, the
device a `--device` value names, and the mixed precision a `--precision` value names."""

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


PRECISIONS = ("fp32", "bf16", "fp16")


def check_precision(value: str) -> str:
    """``value`` if it names a precision (``fp32``, ``bf16``, ``fp16``), else a ValueError for
    the config field."""
    if value not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, not {value!r}")
    return value


def check_training_precision(name: str, precision: str) -> None:
    """fp16 is for inference only: training in fp16 needs loss scaling, which no backend's
    training does (bf16, with fp32's range, trains without it)."""
    from topocli.core.errors import BackendError

    if precision == "fp16":
        raise BackendError(
            f"{name}: training in fp16 needs loss scaling; train in bf16 or fp32 "
            "(a model trained in either runs in fp16)"
        )


def autocast(device: str | torch.device, precision: str):
    """The mixed-precision context of ``precision`` on ``device`` (torch's autocast: matmuls
    and convolutions in bf16 or fp16, reductions and losses in fp32); for fp32 a context that
    does nothing, so that fp32 results are exactly those without it."""
    from contextlib import nullcontext

    if precision == "fp32":
        return nullcontext()
    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    return torch.autocast(device_type=torch.device(device).type, dtype=dtype)
