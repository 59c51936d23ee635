"""Geometric-consistency re-ranking (Patch-NetVLAD's GC and s-GC), shared by Patch-NetVLAD and
GRNN (000_e5fb82e85a2544a6.txt §III-B5)."""
