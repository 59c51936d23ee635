"""MAV flights through a voxel map (Felicioni et al., "Vision-based Topological Localization for
MAVs" §III-C1): a random start and goal in free 3D space, a collision-free shortest path between
them (retrying when none exists), smoothed, sampled at a fixed step, yaw following the motion with
noise, height varying inside the free band.

The path search runs on a 2× coarser grid of voxels with at least ``clearance`` metres to the
nearest obstacle, with edge costs that grow near walls (step × (1 + wall_weight / clearance)), so
flights keep to the middle of rooms and doors as a small MAV would. scipy's C Dijkstra finds the
same optimal path an A* search would (A*'s heuristic only prunes the search) and is faster here
than a Python A*.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage as ndi
from scipy.sparse.csgraph import dijkstra

from topocli.core.occupancy import Occupancy


class FlightPlanner:
    def __init__(self, occ: Occupancy, clearance: float = 0.35, wall_weight: float = 0.5):
        from topocli.core.freespace import mask_graph

        self.occ = occ
        vs = occ.voxel_size
        free = np.pad(~occ.occupied, 1, constant_values=False)
        self.edt = ndi.distance_transform_edt(free)[1:-1, 1:-1, 1:-1] * vs - 0.5 * vs
        self.safe = (~occ.occupied) & (self.edt >= clearance)
        # Coarse grid: a coarse voxel is free when all its fine voxels are safe.
        nz, ny, nx = (d // 2 * 2 for d in self.safe.shape)
        s = self.safe[:nz, :ny, :nx].reshape(nz // 2, 2, ny // 2, 2, nx // 2, 2)
        self.coarse = s.all(axis=(1, 3, 5))
        e = self.edt[:nz, :ny, :nx].reshape(nz // 2, 2, ny // 2, 2, nx // 2, 2).min(axis=(1, 3, 5))
        self.cells = np.argwhere(self.coarse)
        clear = np.maximum(e[tuple(self.cells.T)], 1e-3)
        self.graph = mask_graph(
            self.coarse, lambda i, j, step: step * (1 + wall_weight / (0.5 * (clear[i] + clear[j])))
        )
        self.clearance = clearance

    def world(self, cells: np.ndarray) -> np.ndarray:
        """Coarse cell (z, y, x) indices → world x, y, z (cell centres)."""
        vs2 = 2 * self.occ.voxel_size
        return self.occ.origin[None, :] + (cells[:, ::-1] + 0.5) * vs2

    def is_safe(self, pts: np.ndarray, margin: float | None = None) -> np.ndarray:
        """Points (N × 3, metres) inside the map and at least ``margin`` from obstacles."""
        margin = self.clearance * 0.7 if margin is None else margin
        ijk = np.floor((pts - self.occ.origin[None, :]) / self.occ.voxel_size).astype(np.int64)[
            :, ::-1
        ]
        inside = np.all((ijk >= 0) & (ijk < np.array(self.edt.shape)), axis=1)
        out = np.zeros(len(pts), dtype=bool)
        out[inside] = self.edt[tuple(ijk[inside].T)] >= margin
        return out

    def _segment_safe(self, a: np.ndarray, b: np.ndarray) -> bool:
        n = max(2, int(np.linalg.norm(b - a) / (self.occ.voxel_size / 2)) + 1)
        t = np.linspace(0, 1, n)[:, None]
        return bool(self.is_safe(a[None] + t * (b - a)[None]).all())

    def plan(
        self, rng: np.random.Generator, min_length_m: float = 4.0, tries: int = 30
    ) -> np.ndarray | None:
        """A shortest path (world points) between a random start and goal, or None."""
        for _ in range(tries):
            s, g = rng.integers(len(self.cells), size=2)
            ws, wg = self.world(self.cells[[s, g]])
            if np.linalg.norm(ws - wg) < min_length_m:
                continue
            dist, pred = dijkstra(self.graph, indices=int(s), return_predecessors=True)
            if not np.isfinite(dist[g]):
                continue  # start and goal are not connected: retry
            path = [int(g)]
            while path[-1] != s:
                path.append(int(pred[path[-1]]))
            return self.world(self.cells[path[::-1]])
        return None

    def shortcut(self, pts: np.ndarray) -> np.ndarray:
        """Greedy string pulling: keep a point only where the straight line would leave safe space."""
        out = [pts[0]]
        i = 0
        while i < len(pts) - 1:
            j = len(pts) - 1
            while j > i + 1 and not self._segment_safe(pts[i], pts[j]):
                j -= 1
            out.append(pts[j])
            i = j
        return np.array(out)

    def fly(
        self,
        rng: np.random.Generator,
        n_frames: int,
        step_m: float = 0.15,
        yaw_noise_deg: float = 8.0,
        z_wobble_m: float = 0.15,
    ) -> list[tuple[float, float, float, float]] | None:
        """Poses (x, y, z, yaw) of one flight of ``n_frames`` frames, every position safe."""
        poses: list[tuple[float, float, float, float]] = []
        yaw_noise = 0.0
        last_yaw = None
        for _leg in range(20):
            path = self.plan(rng)
            if path is None:
                return None
            if poses:  # continue from where the last leg ended
                link = self.plan_between(np.array(poses[-1][:3]), path[0])
                path = np.vstack([link, path]) if link is not None else path
            pts = self.shortcut(path)
            seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            cum = np.concatenate([[0.0], np.cumsum(seg)])
            if cum[-1] < step_m:
                continue
            s = np.arange(0.0, cum[-1], step_m)
            res = np.stack([np.interp(s, cum, pts[:, d]) for d in range(3)], axis=1)
            # Smooth corners (moving average), keep the smoothed path only where it stays safe.
            k = 5
            if len(res) > k:
                kern = np.ones(k) / k
                sm = np.stack(
                    [
                        np.convolve(np.pad(res[:, d], k // 2, mode="edge"), kern, mode="valid")
                        for d in range(3)
                    ],
                    axis=1,
                )
                ok = self.is_safe(sm)
                res[ok] = sm[ok]
            phase = rng.uniform(0, 2 * math.pi)
            wob = z_wobble_m * np.sin(phase + s / rng.uniform(2.0, 4.0))
            cand = res.copy()
            cand[:, 2] += wob
            ok = self.is_safe(cand)
            res[ok] = cand[ok]
            vel = np.gradient(res[:, :2], axis=0)
            for q, v in zip(res, vel, strict=True):
                heading = math.atan2(v[1], v[0]) if np.linalg.norm(v) > 1e-6 else (last_yaw or 0.0)
                yaw_noise = 0.8 * yaw_noise + rng.normal(0.0, math.radians(yaw_noise_deg))
                yaw = heading + yaw_noise
                last_yaw = heading
                poses.append(
                    (
                        float(q[0]),
                        float(q[1]),
                        float(q[2]),
                        float(math.atan2(math.sin(yaw), math.cos(yaw))),
                    )
                )
                if len(poses) >= n_frames:
                    return poses
        return poses if len(poses) >= n_frames else None

    def plan_between(self, a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
        ca, cb = self._nearest_cell(a), self._nearest_cell(b)
        dist, pred = dijkstra(self.graph, indices=ca, return_predecessors=True)
        if not np.isfinite(dist[cb]):
            return None
        path = [cb]
        while path[-1] != ca:
            path.append(int(pred[path[-1]]))
        return self.world(self.cells[path[::-1]])

    def _nearest_cell(self, pt: np.ndarray) -> int:
        return int(np.argmin(np.linalg.norm(self.world(self.cells) - pt[None], axis=1)))
