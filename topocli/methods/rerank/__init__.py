"""Geometric-consistency re-ranking (Patch-NetVLAD's GC and s-GC), shared by Patch-NetVLAD and
GRNN (Felicioni et al., "Vision-based Topological Localization for MAVs" §III-B5)."""
