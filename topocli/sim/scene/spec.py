"""A procedural indoor scene as plain data (:class:`SceneSpec`: rooms, doors, furniture parts,
pictures, markers, textures, light), from which both the occupancy voxels and the pybullet
bodies are made, so the two always agree."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Semantic classes; 0 = nothing (beyond the far plane).
CLASSES = {
    "none": 0,
    "wall": 1,
    "floor": 2,
    "ceiling": 3,
    "door": 4,
    "table": 5,
    "chair": 6,
    "shelf": 7,
    "cabinet": 8,
    "plant": 9,
    "lamp": 10,
    "picture": 11,
    "other": 12,
}


WALL_T = 0.12  # wall thickness, metres


@dataclass
class Part:
    """A primitive: ``shape`` box (half extents), cylinder (radius, half height) or sphere."""

    shape: str
    centre: tuple[float, float, float]
    size: tuple[float, ...]
    rgb: tuple[float, float, float]
    cls: str
    yaw: float = 0.0


@dataclass
class Quad:
    """A textured rectangle (a wall face, a floor, a picture) with world-scaled UVs."""

    corners: np.ndarray  # (4, 3) counter-clockwise seen from the front
    texture: int  # index into SceneSpec.textures
    cls: str
    uv_scale: tuple[float, float] = (1.0, 1.0)  # metres per texture repeat (u, v)


@dataclass
class SceneSpec:
    style: str
    rooms: list[tuple[float, float, float, float]]  # x0, y0, x1, y1 (inner faces of walls)
    doors: list[dict]
    ceiling: float
    size: tuple[float, float]
    quads: list[Quad] = field(default_factory=list)
    parts: list[Part] = field(default_factory=list)
    small_objects: list[dict] = field(default_factory=list)
    textures: list[np.ndarray] = field(default_factory=list)
    markers: list[dict] = field(default_factory=list)
    light_direction: tuple[float, float, float] = (0.4, 0.3, 1.0)
    light_colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.6
    diffuse: float = 0.5
    texture_m: list[float] = field(default_factory=list)  # metres per repeat, per texture

    def uv(self, tex: int) -> tuple[float, float]:
        """Metres of surface one repeat of texture ``tex`` covers (u, v)."""
        m = self.texture_m[tex] if tex < len(self.texture_m) else 1.0
        return (m, m)
