"""Procedural indoor scenes for the pybullet simulator, split by role: the scene as data
(spec), its styles, layout (rooms, walls, doors, pictures), furniture (a table of builders),
condition changes and occupancy voxels."""

from topocli.sim.scene.conditions import condition_variant
from topocli.sim.scene.furniture import FURNITURE_CLASSES, SMALL_OBJECTS
from topocli.sim.scene.layout import generate_scene
from topocli.sim.scene.spec import CLASSES, WALL_T, Part, Quad, SceneSpec
from topocli.sim.scene.styles import CONDITIONS, STYLES, SceneStyle, draw_style
from topocli.sim.scene.voxels import scene_occupancy

__all__ = [
    "CLASSES",
    "CONDITIONS",
    "FURNITURE_CLASSES",
    "SMALL_OBJECTS",
    "STYLES",
    "WALL_T",
    "Part",
    "Quad",
    "SceneSpec",
    "SceneStyle",
    "condition_variant",
    "draw_style",
    "generate_scene",
    "scene_occupancy",
]
