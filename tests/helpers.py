"""Plain helpers shared by the test modules (fixtures live in conftest.py). Test modules import
from here, never from one another."""

from __future__ import annotations

import csv
import hashlib
import math
import zlib
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from topocli.api import Localizer, Prediction
from topocli.core.images import write_rgb
from topocli.graph.io import save_graph
from topocli.graph.model import Edge, MacroNode, MicroNode, TopoGraph

# A GRNN small enough to train in a second on the tiny dataset.
SMALL_GRNN = dict(
    feature_dim=16, hidden=32, phi_v_out=8, rerank="none", gc_train=False, dropout=0.0
)


def write_image(path: Path, value: np.ndarray | None = None) -> Path:
    """Write ``value`` (default: a random 24 x 24 colour image) to ``path``. The random pixels
    depend on the file's name and folder only, not on which test ran before."""
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if value is None:
        rng = np.random.default_rng(zlib.crc32("/".join(path.parts[-3:]).encode()))
        value = rng.integers(0, 256, (24, 24, 3), dtype=np.uint8)
    cv2.imwrite(str(path), value)
    return path


def make_graph(
    n_macro: int,
    edges: list[tuple[int, int]],
    views: int = 1,
    positions=None,
    kinds=None,
    root: Path | None = None,
) -> TopoGraph:
    """A graph built by hand; with ``root`` it gets random view images written there."""
    rng = np.random.default_rng(0)
    macros = []
    for i in range(n_macro):
        vs = []
        for k in range(views):
            mid = i * views + k
            image = None
            if root is not None:
                image = f"images/{mid:03d}.png"
                (root / "images").mkdir(parents=True, exist_ok=True)
                write_rgb(root / image, rng.integers(0, 256, (16, 16, 3), dtype=np.uint8))
            vs.append(MicroNode(id=mid, macro=i, yaw=2 * math.pi * k / views, image=image))
        pos = positions[i] if positions is not None else (float(i), 0.0, 0.0)
        macros.append(
            MacroNode(id=i, position=tuple(pos), kind=(kinds[i] if kinds else "keyframe"), views=vs)
        )
    g = TopoGraph(
        macros, [Edge(a, b, 1.0) for a, b in edges], meta={"environment": "hand"}, root=root
    )
    if root is not None:
        save_graph(g, root)
    return g


def tree_digest(root: Path, skip: tuple[str, ...] = ()) -> str:
    """SHA-256 over every file's relative path and bytes (byte-identical output checks); files
    under a directory named in ``skip`` are left out."""
    h = hashlib.sha256()
    for f in sorted(Path(root).rglob("*")):
        if f.is_file() and not set(f.relative_to(root).parts[:-1]) & set(skip):
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def clear_depth(frames_csv: Path) -> None:
    """Empty the depth column of a sequence's frames.csv (the sequence then has no depth)."""
    rows = list(csv.DictReader(frames_csv.open()))
    for row in rows:
        row["depth"] = ""
    with frames_csv.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def assert_checkpoint_reproduces(loc, ds, path: Path) -> None:
    """Saving ``loc`` and loading it back gives the same scores on the first test sequence."""
    loc.save(path)
    back = type(loc).load(path)
    seq = ds.sequences(["test"])[0]
    g = ds.environments[seq.env_id].graph
    loc.prepare(g)
    back.prepare(g)
    a = [p.scores for p in loc.localize(seq)]
    b = [p.scores for p in back.localize(seq)]
    assert all(np.allclose(x, y) for x, y in zip(a, b, strict=True))


def assert_history_matters(loc, ds, temporal: bool) -> None:
    """On the first test sequence: stepping is reproducible after ``reset``, and frame 3's
    scores depend on frames 0–2 exactly when the backend is ``temporal``."""
    seq = ds.sequences(["test"])[0]
    loc.prepare(ds.environments[seq.env_id].graph)
    frames = list(seq.frames(loc.modalities))
    first = [loc.step(f).scores for f in frames[:4]]
    loc.reset()
    again = [loc.step(f).scores for f in frames[:4]]
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    loc.reset()
    alone = loc.step(frames[3]).scores  # frame 3 without its history
    assert np.allclose(alone, first[3]) != temporal


def posed_folder(root, name, poses, depth=False):
    """A walk: ``root/name/poses.csv`` + images; poses = [(x, y, yaw), ...] at z = 1."""
    d = root / name
    lines = ["t,x,y,z,yaw,image" + (",depth" if depth else "")]
    for k, (x, y, yaw) in enumerate(poses):
        write_image(d / "img" / f"{k:03d}.png")
        row = f"{k * 0.1},{x},{y},1.0,{yaw},img/{k:03d}.png"
        if depth:
            write_image(d / "dep" / f"{k:03d}.png", np.full((24, 24), 1500, np.uint16))
            row += f",dep/{k:03d}.png"
        lines.append(row)
    (d / "poses.csv").write_text("\n".join(lines) + "\n")
    return d / "poses.csv"


def corridor(n=30, step=0.25, y=0.0, yaws=(0.0, math.pi / 2, math.pi, -math.pi / 2)):
    """Along x, turning on the spot through four headings at every pose."""
    return [(k * step, y, yaws[k % len(yaws)]) for k in range(n)]


def tum_folder(root, n=20, offset=0.0, drop_gt_after=None):
    root.mkdir(parents=True)
    rgb, depth, gt = ["# rgb"], ["# depth"], ["# groundtruth"]
    for k in range(n):
        t = 100.0 + k / 30.0
        write_image(root / "rgb" / f"{t:.6f}.png")
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        write_image(root / "depth" / f"{t:.6f}.png", np.full((24, 24), 5000, np.uint16))  # 1 m
        depth.append(f"{t + 0.004:.6f} depth/{t:.6f}.png")
    for k in range(int(n / 30.0 * 100) + 2):  # poses at 100 Hz
        t = 100.0 + k / 100.0
        if drop_gt_after is not None and t > drop_gt_after:
            break
        x = offset + 0.3 * (t - 100.0) * 30  # 0.3 m per image
        # camera looking along +x: optical axis z → world x (rotation about y by +90°)
        gt.append(f"{t:.4f} {x:.4f} 0.0 1.0 0.0 0.7071068 0.0 0.7071068")
    for name, lines in (("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", gt)):
        (root / name).write_text("\n".join(lines) + "\n")
    return root


def log_softmax_per_graph(logits: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """log-softmax of ``logits`` within each graph of a batch (``seg``: each row's graph)."""
    out = np.empty_like(logits)
    for g in np.unique(seg):
        v = logits[seg == g]
        out[seg == g] = v - v.max() - np.log(np.exp(v - v.max()).sum())
    return out


@contextmanager
def one_torch_thread():
    """Torch on one thread inside the block, restored after: tiny trainings on two busy cores
    run ~20x slower on two threads, and one thread adds a training's floats in one order
    whatever the machine's core count. ``OMP_NUM_THREADS`` is set to 1 as well: topocli's
    thread budget reads it, and a feature extractor built inside the block would otherwise
    set torch back to every core (which it did, so "one thread" ran on two in CI). numpy's and
    faiss's BLAS / OpenMP pools are limited to one thread too (threadpoolctl): a PCA's sums
    otherwise depend on the pool size the process started with."""
    import os

    import torch
    from threadpoolctl import threadpool_limits

    before = torch.get_num_threads()
    env = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)
    try:
        with threadpool_limits(1):
            yield
    finally:
        if env is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = env
        torch.set_num_threads(before)


@dataclass
class ReplayConfig:
    size: int = 1


class Replay(Localizer):
    """A backend that replays given score rows, one per step, and records what a wrapper hands
    it (fit, load, save, warm)."""

    name = "stub"
    Config = ReplayConfig
    trainable = True

    def __init__(self, rows, timings=None, **kw):
        super().__init__(**kw)
        self.rows, self.t, self.calls, self.step_timings = list(rows), 0, [], timings or {}
        self.variant = "fast"

    def prepare(self, graph):
        self.t = 0

    def step(self, frame):
        s = self.rows[self.t]
        self.t += 1
        return Prediction.from_scores(np.asarray(s, np.float32), dict(self.step_timings))

    def fit(self, data, sets=("train",), progress=None):
        self.calls.append(("fit", data, sets, progress, self.work_dir))
        self.train_info = {"epochs": 3}
        return "report"

    def load_state_dict(self, state):
        self.calls.append(("load", state))

    def save(self, path, metrics=None, overwrite=True):
        self.calls.append(("save", path, metrics, overwrite))
        return path

    def warm(self, seq):
        self.calls.append(("warm", seq))


def seeded_state_dict(shapes: dict[str, tuple[int, ...]], seed: int = 0) -> dict[str, np.ndarray]:
    """Weights for a CNN state dict that depend on each key's name and shape only (not on which
    network built them), scaled so that activations neither vanish nor explode: He-normal
    convolutions, 1/√fan-in linear layers, batch norms with γ, running variance in [0.5, 1.5) and
    small shifts. The backbone reference fixture was computed from exactly these weights."""
    out: dict[str, np.ndarray] = {}
    for key in sorted(shapes):
        shape = tuple(shapes[key])
        rng = np.random.default_rng([seed, zlib.crc32(key.encode())])
        leaf = key.rsplit(".", 1)[-1]
        is_bn = key.rsplit(".", 1)[0] + ".running_mean" in shapes
        if leaf == "num_batches_tracked":
            out[key] = np.zeros(shape, np.int64)
            continue
        if leaf == "weight" and len(shape) == 4:
            v = rng.normal(0.0, math.sqrt(2.0 / (shape[1] * shape[2] * shape[3])), shape)
        elif leaf == "weight" and len(shape) == 2:
            v = rng.normal(0.0, 1.0 / math.sqrt(shape[1]), shape)
        elif leaf in ("weight", "running_var") and is_bn:
            v = rng.uniform(0.5, 1.5, shape)
        else:  # biases, batch-norm shifts and running means
            v = rng.normal(0.0, 0.1, shape)
        out[key] = v.astype(np.float32)
    return out


class Killed(BaseException):
    """A kill, as a test raises it (not an Exception: nothing under test catches it)."""


def kill_after_writes(monkeypatch, n: int) -> list[str]:
    """Make the training loop's n-th state write land, then kill the run (raise
    :class:`Killed`); the names of the files written are returned as they come."""
    import topocli.methods.training as training

    real, calls = training.write_with_atomic, []

    def dies(path, writer, **kw):
        out = real(path, writer, **kw)
        calls.append(Path(path).name)
        if len(calls) == n:
            raise Killed
        return out

    monkeypatch.setattr(training, "write_with_atomic", dies)
    return calls


def spy_calls(monkeypatch, owner, name: str, note) -> list:
    """Wrap ``owner.name`` (a method) so that each call first appends ``note(self, *args,
    **kwargs)`` to the returned list, then runs the original."""
    calls: list = []
    original = getattr(owner, name)

    def wrapper(self, *args, **kwargs):
        calls.append(note(self, *args, **kwargs))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(owner, name, wrapper)
    return calls
