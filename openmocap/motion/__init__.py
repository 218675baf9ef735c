"""Marker motion from files (BVH, C3D, TRC), for the synthetic renderer."""

from openmocap.motion.sources import (
    Motion,
    default_motion,
    guess_up,
    load_motion,
    resample,
    select_markers,
    trim_missing,
    z_up,
)

__all__ = [
    "Motion",
    "default_motion",
    "guess_up",
    "load_motion",
    "resample",
    "select_markers",
    "trim_missing",
    "z_up",
]
