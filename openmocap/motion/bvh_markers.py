"""Markers at the joints and end sites of a BVH skeleton."""

from __future__ import annotations

import numpy as np

from openmocap.labels.bvh import BVH
from openmocap.motion.sources import Motion, z_up
from openmocap.skeleton import forward_kinematics
from openmocap.types import MarkerTable

CMU_SCALE = 25.4 / 0.45
"""Millimetres per unit of the CMU database's BVH files (1 unit = 1/0.45 inch)."""


def motion_from_bvh(
    bvh: BVH, scale: float = CMU_SCALE, up: str = "y", coincide_mm: float = 0.5
) -> Motion:
    """One marker per joint and end site, in mm with Z up.

    A joint that stays within ``coincide_mm`` of an earlier joint for the
    whole motion (a zero-offset joint such as CMU's ``LHipJoint``) is dropped;
    the bones are re-pointed to the marker kept in its place and those of
    zero length are dropped.

    Returns
    -------
    Motion
        Marker names are the joint names (end sites ``"<Parent>_End"``);
        ``bones`` joins each kept marker to its nearest kept ancestor.
    """
    positions = z_up(forward_kinematics(bvh.skeleton, bvh.motion) * scale, up)
    n_joints = positions.shape[1]
    representative = np.arange(n_joints)
    for j in range(1, n_joints):
        gap = np.linalg.norm(positions[:, :j] - positions[:, j : j + 1], axis=-1).max(axis=0)
        near = np.flatnonzero(gap <= coincide_mm)
        if len(near):
            representative[j] = representative[near[0]]
    kept = np.flatnonzero(representative == np.arange(n_joints))
    marker_of = np.searchsorted(kept, representative)
    bones = {
        (int(marker_of[p]), int(marker_of[c]))
        for p, c in bvh.skeleton.bones()
        if marker_of[p] != marker_of[c]
    }
    names = bvh.skeleton.names
    table = MarkerTable([names[k] for k in kept], positions[:, kept], bvh.rate, "mm")
    return Motion(table, np.array(sorted(bones), dtype=np.int64).reshape(-1, 2), "BVH")
