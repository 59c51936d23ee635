"""pybullet TinyRenderer adapter: builds a :class:`~topocli.sim.scene.SceneSpec` as bodies and
renders RGB, depth (metres along the optical axis) and semantic classes from a pose.

Measured on the development machine: shadows double the cost, and ``shadow`` and the light
settings persist between calls, so every ``getCameraImage`` passes them explicitly.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np

from topocli.sim.camera import Camera
from topocli.sim.scene import CLASSES, SceneSpec

__all__ = ["Camera", "PybulletScene"]

NEAR, FAR = 0.05, 40.0
SMALL_OBJECT_SIZE_M = 0.25  # pybullet_data objects are scaled to this largest extent


class PybulletScene:
    """One scene in its own pybullet DIRECT client (one per process)."""

    def __init__(self, spec: SceneSpec):
        import pybullet as p
        import pybullet_data

        self.p = p
        self.spec = spec
        self.cid = p.connect(p.DIRECT)
        self.data_path = Path(pybullet_data.getDataPath())
        self.body_class: dict[int, int] = {}
        with tempfile.TemporaryDirectory(prefix="topocli-tex-") as tmp:
            tex_ids = [
                self._load_texture(Path(tmp) / f"{k}.png", t) for k, t in enumerate(spec.textures)
            ]
            self._add_quads(tex_ids)
        self._add_parts()
        self._add_small_objects()
        self.lut = np.zeros(max(self.body_class, default=0) + 2, dtype=np.int32)
        for body, cls in self.body_class.items():
            self.lut[body] = cls

    def close(self) -> None:
        self.p.disconnect(self.cid)

    def __enter__(self) -> PybulletScene:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _load_texture(self, path: Path, img: np.ndarray) -> int:
        from topocli.core.images import write_rgb

        write_rgb(path, img)
        return self.p.loadTexture(str(path), physicsClientId=self.cid)

    def _add_quads(self, tex_ids: list[int]) -> None:
        p = self.p
        groups: dict[tuple[int, str], list] = {}
        for q in self.spec.quads:
            groups.setdefault((q.texture, q.cls), []).append(q)
        for (tex, cls), quads in groups.items():
            verts, uvs, idx, normals = [], [], [], []
            for q in quads:
                c = q.corners
                e1, e2 = c[1] - c[0], c[3] - c[0]
                n = np.cross(e1, e2)
                n = n / (np.linalg.norm(n) or 1.0)
                base = len(verts)
                lu, lv = np.linalg.norm(e1) / q.uv_scale[0], np.linalg.norm(e2) / q.uv_scale[1]
                for corner, uv in zip(c, ((0, 0), (lu, 0), (lu, lv), (0, lv)), strict=True):
                    verts.append(corner.tolist())
                    uvs.append(list(uv))
                    normals.append(n.tolist())
                # Both windings: faces render from either side.
                idx += [
                    base,
                    base + 1,
                    base + 2,
                    base,
                    base + 2,
                    base + 3,
                    base,
                    base + 2,
                    base + 1,
                    base,
                    base + 3,
                    base + 2,
                ]
            vis = p.createVisualShape(
                p.GEOM_MESH,
                vertices=verts,
                indices=idx,
                uvs=uvs,
                normals=normals,
                physicsClientId=self.cid,
            )
            body = p.createMultiBody(0, -1, vis, physicsClientId=self.cid)
            p.changeVisualShape(
                body,
                -1,
                textureUniqueId=tex_ids[tex],
                rgbaColor=[1, 1, 1, 1],
                physicsClientId=self.cid,
            )
            self.body_class[body] = CLASSES[cls]

    def _add_parts(self) -> None:
        p = self.p
        for part in self.spec.parts:
            rgba = [*part.rgb, 1.0]
            if part.shape == "box":
                vis = p.createVisualShape(
                    p.GEOM_BOX,
                    halfExtents=list(part.size),
                    rgbaColor=rgba,
                    physicsClientId=self.cid,
                )
            elif part.shape == "cylinder":
                vis = p.createVisualShape(
                    p.GEOM_CYLINDER,
                    radius=part.size[0],
                    length=2 * part.size[1],
                    rgbaColor=rgba,
                    physicsClientId=self.cid,
                )
            else:
                vis = p.createVisualShape(
                    p.GEOM_SPHERE, radius=part.size[0], rgbaColor=rgba, physicsClientId=self.cid
                )
            body = p.createMultiBody(
                0, -1, vis, basePosition=list(part.centre), physicsClientId=self.cid
            )
            self.body_class[body] = CLASSES[part.cls]

    def _add_small_objects(self) -> None:
        p = self.p
        for obj in self.spec.small_objects:
            path = str(self.data_path / obj["urdf"])
            orn = p.getQuaternionFromEuler([0, 0, obj["yaw"]])
            body = p.loadURDF(path, [0, 0, 0], orn, useFixedBase=True, physicsClientId=self.cid)
            lo, hi = (np.array(v) for v in p.getAABB(body, physicsClientId=self.cid))
            scale = SMALL_OBJECT_SIZE_M / max(float((hi - lo).max()), 1e-6)
            p.removeBody(body, physicsClientId=self.cid)
            body = p.loadURDF(
                path,
                [0, 0, 0],
                orn,
                useFixedBase=True,
                globalScaling=scale,
                physicsClientId=self.cid,
            )
            lo, hi = (np.array(v) for v in p.getAABB(body, physicsClientId=self.cid))
            # Stand it on the table: its lowest point at the given height.
            pos = np.array(obj["position"]) - np.array(
                [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]
            )
            p.resetBasePositionAndOrientation(body, pos.tolist(), orn, physicsClientId=self.cid)
            lo, hi = (np.array(v) for v in p.getAABB(body, physicsClientId=self.cid))
            obj["aabb"] = [lo.tolist(), hi.tolist()]
            self.body_class[body] = CLASSES["other"]

    def render(self, pose: tuple[float, float, float, float], cam: Camera):
        """(rgb H×W×3 uint8, depth H×W float32 metres along the optical axis, semantics int32)
        from a level camera at ``pose`` = (x, y, z, yaw)."""
        x, y, z, yaw = pose
        return self.render_look(
            (x, y, z), (x + math.cos(yaw), y + math.sin(yaw), z), (0, 0, 1), cam.size, cam.fov_deg
        )

    def render_look(
        self,
        eye,
        target,
        up,
        size: int,
        fov_deg: float,
        near: float = NEAR,
        far: float = FAR,
    ):
        """(rgb, depth, semantics) of a square ``size`` image from ``eye`` looking at ``target``
        with ``up`` pointing up in the image, ``fov_deg`` field of view, clipped to near..far."""
        p = self.p
        view = p.computeViewMatrix(list(eye), list(target), list(up), physicsClientId=self.cid)
        proj = p.computeProjectionMatrixFOV(fov_deg, 1.0, near, far, physicsClientId=self.cid)
        s = self.spec
        _, _, rgba, zbuf, seg = p.getCameraImage(
            size,
            size,
            view,
            proj,
            shadow=0,
            lightDirection=list(s.light_direction),
            lightColor=list(s.light_colour),
            lightAmbientCoeff=s.ambient,
            lightDiffuseCoeff=s.diffuse,
            lightSpecularCoeff=0.05,
            renderer=p.ER_TINY_RENDERER,
            physicsClientId=self.cid,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(size, size, 4)[:, :, :3].copy()
        zb = np.asarray(zbuf, dtype=np.float64).reshape(size, size)
        depth = (far * near / (far - (far - near) * zb)).astype(np.float32)
        seg = np.asarray(seg, dtype=np.int64).reshape(size, size)
        sem = np.where(seg >= 0, self.lut[np.clip(seg, 0, len(self.lut) - 1)], 0).astype(np.int32)
        return rgb, depth, sem
