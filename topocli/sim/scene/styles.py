"""Families of scenes (:class:`SceneStyle`: layout, appearance, furniture and light), the named
styles, and one scene's draw from a randomised style."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SceneStyle:
    """Layout, appearance, furniture and light parameters of a family of scenes."""

    name: str
    footprint_m: tuple[float, float] = (8.0, 14.0)  # side range of the building
    room_min_m: float = 2.8
    corridor_prob: float = 0.5
    corridor_width_m: tuple[float, float] = (1.8, 2.4)
    ceiling_m: tuple[float, float] = (2.5, 3.1)
    loop_fraction: float = 0.3
    wall_families: tuple[str, ...] = ("plain", "stripes", "brick", "wallpaper", "photo-brick")
    floor_families: tuple[str, ...] = ("wood", "tiles", "photo-gravel")
    ceiling_families: tuple[str, ...] = ("plain",)
    picture_families: tuple[str, ...] = ("marble", "stripes", "checker", "dots", "photo-picture")
    accent_wall_prob: float = (
        0.35  # each wall side of a room: its own texture instead of the room's
    )
    texture_m: tuple[float, float] = (0.7, 1.6)  # metres of surface one texture repeat covers
    hue: tuple[float, float] = (0.0, 1.0)
    saturation: tuple[float, float] = (0.15, 0.55)
    value: tuple[float, float] = (0.55, 0.95)
    furniture: tuple[str, ...] = (
        "table",
        "chair",
        "shelf",
        "cabinet",
        "plant",
        "lamp",
        "sofa",
        "crates",
    )
    furniture_per_room: tuple[int, int] = (2, 5)
    picture_prob: float = 0.5
    light_colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.6
    diffuse: float = 0.5
    scale: float = 1.0  # footprint multiplier (the test-shift scene is larger)
    randomised: bool = False  # every scene draws its own style from these pools (draw_style)


# Footprints are sized so that the skeleton graphs (GRAPH_PARAMS of topocli.sim.indoor) have
# about the 70 ± 10 micro nodes per scene of the MAV paper, §IV-A (measured in
# docs/benchmark.md); the test-ph style P is one small scene (the paper's Test-Ph: 48).
STYLES = {
    "A": SceneStyle(name="A", footprint_m=(10.0, 12.5)),
    "B": SceneStyle(
        name="B",
        footprint_m=(8.5, 10.5),
        room_min_m=3.2,
        corridor_prob=0.7,
        corridor_width_m=(1.8, 2.2),
        ceiling_m=(2.7, 3.4),
        wall_families=("checker", "tiles", "marble", "photo-gravel"),
        floor_families=("marble", "checker", "photo-brick"),
        ceiling_families=("plain", "tiles"),
        picture_families=("marble", "checker", "photo-picture"),
        hue=(0.4, 0.9),
        saturation=(0.1, 0.45),
        furniture=("table", "shelf", "cabinet", "plant", "sofa", "crates"),
        furniture_per_room=(1, 4),
        picture_prob=0.7,
    ),
    "C": SceneStyle(
        name="C",
        footprint_m=(14.0, 18.0),
        corridor_prob=1.0,
        ceiling_m=(2.6, 3.0),
        wall_families=("diagonal", "dots", "noise"),
        floor_families=("noise", "dots"),
        ceiling_families=("noise",),
        hue=(0.0, 0.15),
        saturation=(0.3, 0.8),
        value=(0.35, 0.8),
        furniture=("table", "chair", "cabinet", "lamp", "plant"),
        picture_prob=0.4,
        light_colour=(1.0, 0.72, 0.5),
        ambient=0.35,
        diffuse=0.35,
        scale=1.0,
    ),
    # Test-Ph-like: one small office with the most different appearance — every surface a real
    # photograph (grass as carpet), cold light from a low angle, more pictures.
    "P": SceneStyle(
        name="P",
        footprint_m=(7.5, 9.0),
        room_min_m=3.0,
        corridor_prob=0.5,
        corridor_width_m=(1.6, 1.9),
        ceiling_m=(2.6, 2.9),
        wall_families=("photo-brick", "photo-gravel"),
        floor_families=("photo-grass", "photo-gravel"),
        ceiling_families=("photo-gravel",),
        picture_families=("photo-picture",),
        accent_wall_prob=0.6,
        hue=(0.5, 0.7),
        saturation=(0.05, 0.35),
        value=(0.45, 0.9),
        furniture=("table", "chair", "cabinet", "sofa", "crates", "lamp"),
        furniture_per_room=(2, 4),
        picture_prob=0.9,
        light_colour=(0.75, 0.85, 1.0),
        ambient=0.45,
        diffuse=0.55,
    ),
}


STYLES["R"] = SceneStyle(
    # Domain-randomised training style (the MAV paper's "scenes with randomized
    # characteristics", §IV-A): every scene draws its own appearance and light (draw_style) from
    # pools that keep out the families that only style B (Test), C (Test-Shift) and P
    # (Test-Ph) use, so the test sets stay unseen in texture.
    name="R",
    footprint_m=(10.0, 12.5),
    wall_families=("plain", "stripes", "brick", "wallpaper", "photo-brick", "wood"),
    floor_families=("wood", "tiles", "photo-gravel", "plain", "stripes"),
    randomised=True,
)


def draw_style(style: SceneStyle, rng: np.random.Generator) -> SceneStyle:
    """``style`` itself, or for a randomised style one scene's draw from its pools: a subset of
    the wall, floor and furniture families, colour ranges, texture scale, furniture density,
    room size, corridor and picture odds, and the light's colour and strength."""
    if not style.randomised:
        return style
    from dataclasses import replace as _replace

    def subset(pool: tuple[str, ...], least: int) -> tuple[str, ...]:
        k = int(rng.integers(min(least, len(pool)), len(pool) + 1))
        return tuple(str(f) for f in rng.choice(pool, size=k, replace=False))

    def span(lo: float, hi: float, least: float, most: float) -> tuple[float, float]:
        w = float(rng.uniform(least, most))
        a = float(rng.uniform(lo, max(lo, hi - w)))
        return (a, min(hi, a + w))

    tint = rng.uniform(0.7, 1.0, 3)
    lo_furn = int(rng.integers(1, 4))
    lo_tex = float(rng.uniform(0.5, 1.0))
    lo_ceil = float(rng.uniform(2.4, 2.9))
    return _replace(
        style,
        randomised=False,
        room_min_m=float(rng.uniform(2.6, 3.2)),
        corridor_prob=float(rng.uniform(0.2, 0.8)),
        ceiling_m=(lo_ceil, lo_ceil + float(rng.uniform(0.3, 0.6))),
        wall_families=subset(style.wall_families, 2),
        floor_families=subset(style.floor_families, 1),
        furniture=subset(style.furniture, 3),
        furniture_per_room=(lo_furn, lo_furn + int(rng.integers(2, 5))),
        accent_wall_prob=float(rng.uniform(0.1, 0.6)),
        picture_prob=float(rng.uniform(0.2, 0.9)),
        texture_m=(lo_tex, lo_tex + float(rng.uniform(0.4, 1.0))),
        hue=span(0.0, 1.0, 0.2, 1.0),
        saturation=span(0.05, 0.8, 0.2, 0.5),
        value=span(0.4, 1.0, 0.25, 0.45),
        light_colour=tuple(float(c) for c in tint / tint.max()),
        ambient=float(rng.uniform(0.35, 0.7)),
        diffuse=float(rng.uniform(0.3, 0.6)),
    )


# Condition changes: the map's views are rendered in the scene as generated, flights of a
# condition set in the scene changed as below (condition_variant).
CONDITIONS = ("night", "season")
