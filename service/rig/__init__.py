"""Rigs fitted to any registered body (see `service.rig.rig`)."""

from service.rig.rig import RIG_NAMES, SYNTHETIC_ROOT, Rig, build_rig, load_rig

__all__ = ["RIG_NAMES", "SYNTHETIC_ROOT", "Rig", "build_rig", "load_rig"]
