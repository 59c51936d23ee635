"""Synthetic building-scale data for the scale benchmarks (benchmarks/scale.py).

Rendering a million views is out of reach on a laptop, and search and message passing do not
need pixels: they need descriptors with the structure of a place-recognition map, and graphs
with the size and degree of a building's.

:class:`LatentMap` — micro-node descriptors of ``views`` headings per place. Each place has a
latent appearance z_p ~ N(0, I_L); its view v is z_pv = 0.8 z_p + 0.6 e_pv (the views of one
place alike, cosine ≈ 0.64, as a place's headings share what they see); the descriptor is the
unit vector of B z_pv + ε, B a random D × L orthonormal basis and ε small isotropic noise. Real
CNN descriptors lie near a low-dimensional subspace in the same way (PCA-whitened NetVLAD keeps
most of its variance in a few dozen components), which is what lets an inverted file partition
them; ``latent = dim`` gives the structureless worst case. A query of micro node i is the unit
vector of B (z_i + σ n) + ε′ — an appearance change of relative size σ in the latent space.

``spectrum`` calibrates it to real descriptors: the latent coordinates are scaled to a measured
covariance spectrum (benchmarks/data/netvlad512_spectrum.json: 8,640 real NetVLAD-512
descriptors of the default benchmark's maps, participation ratio 120, half the variance in 60
components, 90 % in 300) instead of all alike, and ``offset`` adds the common component real
descriptors share (the norm of their mean, 0.34) — the structure an index's PCA and product
codes have to cope with.

:func:`grid_graph` — a building-sized topological graph: places on a W × H grid (4-connected,
1 m apart) with ``views`` headings each, as the grid builder makes them.
"""

from __future__ import annotations

import math

import numpy as np

from topocli.graph.model import Edge, MacroNode, MicroNode, TopoGraph

CHUNK = 65_536


class LatentMap:
    def __init__(
        self,
        n_micro: int,
        dim: int = 512,
        latent: int = 64,
        views: int = 8,
        seed: int = 0,
        eps: float = 0.1,
        spectrum=None,
        offset: float = 0.0,
    ):
        if n_micro % views:
            raise ValueError("n_micro must be a multiple of views")
        if not 1 <= latent <= dim:
            raise ValueError("1 <= latent <= dim required")
        if not 0 <= offset < 1:
            raise ValueError("offset in [0, 1) required")
        self.dim, self.latent, self.views, self.seed, self.eps = dim, latent, views, seed, eps
        rng = np.random.default_rng([seed, 0])
        self.basis = np.linalg.qr(rng.standard_normal((dim, latent)))[0].astype(np.float32)
        self.scale = None
        if spectrum is not None:
            ev = np.asarray(spectrum, dtype=np.float64)[:latent]
            if len(ev) < latent or not (ev >= 0).all() or not ev.sum() > 0:
                raise ValueError(f"spectrum needs {latent} non-negative values, not all zero")
            self.scale = np.sqrt(ev / ev.mean()).astype(np.float32)
        # the shared component: a fixed direction whose weight leaves unit descriptors with a
        # mean of norm ≈ offset (their varying part has norm ≈ √latent before normalising)
        u = np.random.default_rng([seed, 3]).standard_normal(dim)
        self.shift = (
            u / np.linalg.norm(u) * offset / math.sqrt(1 - offset**2) * math.sqrt(latent)
        ).astype(np.float32)
        self.db = np.empty((n_micro, dim), np.float32)
        self.z = np.empty((n_micro, latent), np.float32)
        step = CHUNK - CHUNK % views
        for s in range(0, n_micro, step):
            r = np.random.default_rng([seed, 1, s])
            m = min(step, n_micro - s) // views
            place = r.standard_normal((m, 1, latent), dtype=np.float32)
            own = r.standard_normal((m, views, latent), dtype=np.float32)
            z = (0.8 * place + 0.6 * own).reshape(-1, latent)
            self.z[s : s + len(z)] = z
            self.db[s : s + len(z)] = self._embed(z, r)

    def _embed(self, z: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x = (z if self.scale is None else z * self.scale) @ self.basis.T + self.shift
        scale = np.float32(self.eps * math.sqrt(self.latent / self.dim))
        x += rng.standard_normal(x.shape, dtype=np.float32) * scale
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        return x

    def queries(self, n: int, noise: float, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(n query descriptors, the micro node each was taken at)."""
        rng = np.random.default_rng([self.seed, 2, seed])
        truth = np.sort(rng.choice(len(self.db), size=n, replace=False))
        z = self.z[truth] + noise * rng.standard_normal((n, self.latent), dtype=np.float32)
        return np.ascontiguousarray(self._embed(z, rng)), truth


def grid_graph(width: int, height: int, views: int = 8, image: str | None = None) -> TopoGraph:
    """Places on a width × height grid, 1 m apart, 4-connected, ``views`` headings each; every
    view's image is ``image`` (None: no images, for search and message passing over node
    features given separately)."""
    nodes = []
    for k in range(width * height):
        x, y = k % width, k // width
        vs = [
            MicroNode(id=k * views + v, macro=k, yaw=2 * math.pi * v / views, image=image)
            for v in range(views)
        ]
        nodes.append(MacroNode(id=k, position=(float(x), float(y), 0.0), kind="cell", views=vs))
    edges = [Edge(k, k + 1, 1.0) for k in range(width * height) if (k % width) < width - 1]
    edges += [Edge(k, k + width, 1.0) for k in range(width * (height - 1))]
    return TopoGraph(nodes, edges, meta={"environment": f"grid-{width}x{height}"})


def write_large_dataset(
    out, side: int = 100, views: int = 8, frames: int = 100_000, sequences: int = 10, seed: int = 0
):
    """A dataset of one ``side`` × ``side`` grid environment and ``frames`` posed frames in
    ``sequences`` random walks (a place a frame, jittered by 0.2 m), for the streaming
    benchmark: every view and frame shares one tiny image per directory (the benchmark's
    backend reads poses, not pixels)."""
    from pathlib import Path

    from topocli.core.images import write_rgb
    from topocli.data.native import DatasetWriter, frame_row
    from topocli.graph.io import save_graph

    out = Path(out)
    writer = DatasetWriter(out, name=f"large-grid-{side}x{side}", source="topocli.sim.large")
    env_dir = writer.env_dir("grid-000")
    tile = np.full((8, 8, 3), 127, np.uint8)
    write_rgb(env_dir / "graph" / "images" / "view.png", tile)
    save_graph(grid_graph(side, side, views, image="images/view.png"), env_dir / "graph")
    writer.add_environment("grid-000")
    rng = np.random.default_rng(seed)
    moves = np.array([(1, 0), (-1, 0), (0, 1), (0, -1)])
    per = frames // sequences
    for s in range(sequences):
        sdir = writer.sequence_dir("grid-000", f"seq-{s:03d}")
        write_rgb(sdir / "images" / "frame.png", tile)
        xy = rng.integers(0, side, 2)
        rows = []
        for k in range(per):
            step = moves[rng.integers(0, 4)]
            xy = np.clip(xy + step, 0, side - 1)
            yaw = float(np.arctan2(step[1], step[0]) % (2 * math.pi))
            jitter = rng.normal(0.0, 0.2, 2)
            pose = (float(xy[0] + jitter[0]), float(xy[1] + jitter[1]), 0.0, yaw)
            macro = int(xy[1] * side + xy[0])
            micro_id = macro * views + int(round(yaw / (2 * math.pi / views))) % views
            rows.append(frame_row(k, pose, {"rgb": "images/frame.png"}, micro_id, macro))
        writer.add_sequence("grid-000", f"seq-{s:03d}", "test", rows)
    writer.finish()
    return out
