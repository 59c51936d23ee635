"""Procedural worlds. ``toy``: a fast 2.5D ray-cast maze used by tests, benchmarks and the
first demo; the pybullet indoor simulator adds the realistic presets."""
