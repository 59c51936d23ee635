"""A scene under another condition than its map's: night light, or a season's repainted
textures and moved furniture."""

from __future__ import annotations

import math

import numpy as np

from topocli.sim.scene.furniture import FURNITURE_CLASSES, furnish
from topocli.sim.scene.spec import SceneSpec
from topocli.sim.scene.styles import CONDITIONS, SceneStyle


def condition_variant(
    spec: SceneSpec, style: SceneStyle, rng: np.random.Generator, condition: str
) -> SceneSpec:
    """The same scene under another condition (the flights of a condition set; the map keeps
    ``spec``): ``night`` — dim, blue-grey light from a low angle, everything else equal;
    ``season`` — every texture repainted (hue turned, saturation and brightness changed) and the
    furniture of every room moved (furnished anew), layout, doors and pictures kept."""
    from dataclasses import replace as _replace

    if condition == "night":
        az = rng.uniform(0, 2 * math.pi)
        el = rng.uniform(0.25, 0.45)
        return _replace(
            spec,
            light_colour=(0.55, 0.62, 0.8),
            ambient=0.2,
            diffuse=0.3,
            light_direction=(
                math.cos(az) * math.cos(el),
                math.sin(az) * math.cos(el),
                math.sin(el),
            ),
        )
    if condition == "season":
        import cv2

        shift = float(rng.uniform(0.08, 0.18)) * float(rng.choice([-1.0, 1.0]))
        sat, val = float(rng.uniform(0.6, 1.4)), float(rng.uniform(0.8, 1.1))
        textures = []
        for t in spec.textures:
            hsv = cv2.cvtColor(t, cv2.COLOR_RGB2HSV_FULL).astype(np.float64)
            hsv[..., 0] = (hsv[..., 0] + 256.0 * shift) % 256.0
            hsv[..., 1] = np.clip(hsv[..., 1] * sat, 0, 255)
            hsv[..., 2] = np.clip(hsv[..., 2] * val, 0, 255)
            textures.append(cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB_FULL))
        out = _replace(
            spec,
            textures=textures,
            parts=[p for p in spec.parts if p.cls not in FURNITURE_CLASSES],
            small_objects=[],
        )
        for k in range(len(spec.rooms)):
            furnish(rng, out, style, k)
        return out
    raise ValueError(f"unknown condition {condition!r} (known: {', '.join(CONDITIONS)})")
