"""Where ``compare``'s jobs run: in this process, in a pool of processes, or on a Ray cluster.

``compare`` splits its work into jobs that need nothing but the dataset's path and plain values:

- a **training** job per distinct training of a backend (variants that learn the same weights
  share one), returning the weights (numpy arrays) and the training record;
- **feature** jobs: the backbone features of one environment's map views or of one sequence's
  frames, for each backbone setting the compared backends read, written to the dataset's shared
  feature cache (topocli.features.cache: shard files claimed exclusively, safe for concurrent
  writers) — the same groups of images the local run extracts, so the cache holds the same
  values;
- a **run** job per (backend, environment): prepare the environment's map once and step every
  sequence of every compared set in it, returning the per-frame top-20 and timings.

The parent scores each environment's runs as they arrive, in a fixed order, so results.json's
metrics are byte-identical whichever executor ran the jobs (timings differ, as timings do).

:class:`LocalExecutor` runs everything in this process (the default; each backend is built once
and steps every environment in turn). :class:`ProcessExecutor` uses ``jobs`` worker processes
of this machine; :class:`RayExecutor` a Ray cluster (``pip install topocli[ray]``; ``address``
None starts a local instance with ``jobs`` workers). Workers must see the dataset at the same
path (a shared file system on a cluster).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from topocli.api import TOP_K, ranking_depth
from topocli.backends import BackendSpec
from topocli.core.errors import InputError

EXECUTORS = ("local", "process", "ray")


@dataclass(frozen=True)
class BackendRecipe:
    """How a worker builds a row's backend: what ``create_backend`` takes, plus the weights of
    a training done elsewhere."""

    key: str  # equal for recipes that build the same backend (a worker's cache key)
    spec: BackendSpec  # parsed once by compare: workers do not parse it again
    checkpoint: str | None
    seed: int
    params: dict[str, dict] | None
    state: dict | None = field(default=None, hash=False, compare=False)  # trained weights
    train_info: dict | None = field(default=None, hash=False, compare=False)
    device: str = "cpu"  # the torch device the row's backend runs on


@dataclass(frozen=True)
class TrainJob:
    dataset: str
    recipe: BackendRecipe


@dataclass(frozen=True)
class FeatureJob:
    dataset: str
    spec: Any  # topocli.features.extract.FeatureSpec
    batch_size: int
    paths: tuple[str, ...]
    device: str = "cpu"


@dataclass(frozen=True)
class RunJob:
    dataset: str
    recipe: BackendRecipe
    env_id: str
    sets: tuple[str, ...]
    depth: int = TOP_K  # candidates each prediction keeps (compare --recall-at)


@dataclass
class RunResult:
    sequences: list = field(default_factory=list)
    prepare_s: float = 0.0
    search: dict | None = None
    error: str | None = None


# -- what a worker does ---------------------------------------------------------------------
_DATASETS: dict[str, Any] = {}
_BACKENDS: dict[str, Any] = {}


def _dataset(root: str):
    from topocli.data.native import load_dataset

    if root not in _DATASETS:
        _DATASETS[root] = load_dataset(root)
    return _DATASETS[root]


def build_backend(recipe: BackendRecipe):
    from topocli.backends import create_backend

    b = create_backend(
        recipe.spec,
        checkpoint=recipe.checkpoint,
        seed=recipe.seed,
        params=recipe.params,
        device=recipe.device,
    )
    if recipe.state is not None:
        # writable copies: Ray hands arrays out read-only, and torch refuses to wrap those
        b.load_state_dict({k: np.array(v) for k, v in recipe.state.items()})
        b.train_info = dict(recipe.train_info or {})
    return b


def _worker_backend(recipe: BackendRecipe):
    """A worker builds each row's backend once and runs all its environments with it."""
    if recipe.key not in _BACKENDS:
        _BACKENDS.clear()  # one row at a time: a backbone is hundreds of MB
        _BACKENDS[recipe.key] = build_backend(recipe)
    return _BACKENDS[recipe.key]


def failure(exc: Exception) -> str:
    """A row's error as its results.json row says it: the message of an error the user can act
    on, else the internal error's type and text."""
    from topocli.core.errors import TopocliError

    if isinstance(exc, TopocliError):
        return exc.message
    return f"internal error: {type(exc).__name__}: {exc}"


def train_backend(b, data, progress=None) -> tuple[dict, dict, dict]:
    """Train ``b`` on ``data``'s train set: (weights, train_info, the row's training record)."""
    report = b.fit(data, ["train"], progress=progress)
    trained = {"sets": ["train"], "epochs": report.epochs, "seconds": report.seconds}
    return b.state_dict(), dict(b.train_info), trained


def do_train(job: TrainJob) -> tuple[dict, dict, dict] | str:
    try:
        return train_backend(build_backend(job.recipe), _dataset(job.dataset))
    except Exception as exc:  # noqa: BLE001 - a row's failure, reported in its row
        return failure(exc)


def do_features(job: FeatureJob) -> int:
    from pathlib import Path

    from topocli.features.provider import FeatureProvider

    provider = FeatureProvider(job.spec, batch_size=job.batch_size, device=job.device)
    provider.for_paths([Path(p) for p in job.paths])
    return len(job.paths)


def do_run(job: RunJob, backend=None, data=None, stream: bool = False) -> RunResult:
    """One backend on one environment; ``backend`` and ``data`` given: this process's own.

    The map is prepared now; with ``stream`` ``sequences`` is an iterator that steps each
    sequence as it is asked for — the caller scores and writes one sequence's run and lets it
    go before the next is made; ``search`` is filled in, or ``error`` set, when it ends.
    Without it (a worker's result, which travels whole) every sequence is stepped first."""
    from topocli.eval.runner import run_sequence

    try:
        data = data if data is not None else _dataset(job.dataset)
        b = backend if backend is not None else _worker_backend(job.recipe)
        seqs = [s for s in data.sequences(list(job.sets)) if s.env_id == job.env_id]
        graph = data.environments[job.env_id].graph
        t0 = time.perf_counter()
        b.prepare(graph)
        res = RunResult(prepare_s=time.perf_counter() - t0)
    except Exception as exc:  # noqa: BLE001 - a row's failure, reported in its row
        return RunResult(error=failure(exc))

    def steps():
        try:
            for s in seqs:
                with ranking_depth(job.depth):
                    run = run_sequence(b, s)
                yield run
            res.search = b.search_info()  # read after the steps, which it counts
        except Exception as exc:  # noqa: BLE001 - as above, found while stepping
            res.error = failure(exc)

    res.sequences = steps()
    if not stream:
        res.sequences = list(res.sequences)
        if res.error is not None:
            res.sequences = []
    return res


def _call(job):
    if isinstance(job, TrainJob):
        return do_train(job)
    if isinstance(job, FeatureJob):
        return do_features(job)
    return do_run(job)


def _init_worker(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))


# -- executors ------------------------------------------------------------------------------
class LocalExecutor:
    name = "local"
    workers = 1
    parallel = False

    def map(self, jobs: Iterable) -> Iterator:
        return (_call(j) for j in jobs)

    def close(self) -> None:
        pass


class ProcessExecutor:
    """``jobs`` worker processes (spawned: torch and fork do not mix), each on
    cores / jobs threads."""

    name = "process"
    parallel = True

    def __init__(self, jobs: int):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self.workers = jobs
        threads = max(1, (os.cpu_count() or 1) // jobs)
        self._pool = ProcessPoolExecutor(
            max_workers=jobs,
            mp_context=mp.get_context("spawn"),
            initializer=_init_worker,
            initargs=(threads,),
        )

    def map(self, jobs: Iterable) -> Iterator:
        return self._pool.map(_call, list(jobs))

    def close(self) -> None:
        self._pool.shutdown()


class RayExecutor:
    """Jobs as Ray tasks of one CPU each; results come back in submission order."""

    name = "ray"
    parallel = True

    def __init__(self, jobs: int | None, address: str | None = None):
        try:
            import ray
        except ImportError:
            raise InputError(
                "--executor ray needs Ray: pip install 'topocli[ray]' (or --executor process)"
            ) from None
        self._ray = ray
        self._started = not ray.is_initialized()
        if self._started:
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if address:
                kwargs["address"] = address
            else:
                kwargs["num_cpus"] = jobs or os.cpu_count() or 1
            try:
                ray.init(**kwargs)
            except (ConnectionError, RuntimeError) as exc:
                raise InputError(
                    f"--address {address}: cannot join the Ray cluster: {exc}"
                ) from None
        self.workers = int(ray.cluster_resources().get("CPU", 1)) if jobs is None else jobs
        self._task = ray.remote(num_cpus=1)(_ray_call)

    def map(self, jobs: Iterable) -> Iterator:
        shared: dict[int, Any] = {}  # a row's trained weights go to the object store once
        refs = []
        for j in jobs:
            state = getattr(getattr(j, "recipe", None), "state", None)
            if isinstance(j, RunJob) and state is not None:
                if id(state) not in shared:
                    shared[id(state)] = self._ray.put(state)
                j = replace(j, recipe=replace(j.recipe, state=shared[id(state)]))
            refs.append(self._task.remote(j))
        for ref in refs:
            yield self._ray.get(ref)

    def close(self) -> None:
        if self._started:
            self._ray.shutdown()


def _ray_call(job):
    import ray

    _init_worker(1)
    if isinstance(job, RunJob) and isinstance(job.recipe.state, ray.ObjectRef):
        job = replace(job, recipe=replace(job.recipe, state=ray.get(job.recipe.state)))
    return _call(job)


def make_executor(name: str, jobs: int | None = None, address: str | None = None):
    if name not in EXECUTORS:
        raise InputError(f"--executor {name!r}: expected one of {', '.join(EXECUTORS)}")
    if address and name != "ray":
        raise InputError("--address is for --executor ray")
    if name == "local":
        if jobs not in (None, 1):
            raise InputError("--jobs is for --executor process or ray")
        return LocalExecutor()
    if jobs is not None and jobs < 1:
        raise InputError("--jobs must be at least 1")
    if name == "process":
        return ProcessExecutor(jobs or os.cpu_count() or 1)
    return RayExecutor(jobs, address)
