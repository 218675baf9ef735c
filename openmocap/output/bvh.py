"""BVH animation from labelled markers: the skeleton the labels name, posed frame by frame.

:class:`BVHWriter` needs the :class:`~openmocap.skeleton.Skeleton` whose
joint names label the markers (``process --skeleton FILE.bvh``). It spools
each frame to ``<path>.partial`` (:mod:`openmocap.output.spool`) and on
``close()`` fits the skeleton to every frame (:func:`~openmocap.skeleton_ik.
solve_ik`: bone lengths from the data, joint angles by least squares warm-
started from the previous frame) and writes HIERARCHY + MOTION atomically.

The file is in the calibration's units (mm by default: import it in Blender
with a scale of 0.001 for metres) and, by default, Y up as BVH files and
Blender's importer expect (the world's Z-up axes are turned so that world Z
is the file's Y; ``up="z"`` keeps the world axes). Every joint has three
rotation channels (the root also its position); end sites keep their
offsets, so Blender and the ``bvh`` package read the hierarchy unchanged.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from openmocap.labels.bvh import BVH, write_bvh
from openmocap.motion.sources import z_up
from openmocap.output.spool import Samples, SpooledWriter
from openmocap.skeleton import Skeleton
from openmocap.skeleton_ik import IKFit, check_joints, solve_ik


def from_z_up(xyz: np.ndarray, up: str) -> np.ndarray:
    """World points ``(..., 3)`` (Z up) in the axes of a file whose up axis is ``up``
    (the inverse of :func:`~openmocap.motion.sources.z_up`)."""
    return np.asarray(xyz, dtype=np.float64) @ z_up(np.eye(3), up).T


class BVHWriter(SpooledWriter):
    """Writes a BVH animation of ``skeleton`` fitted to the markers (see the module docstring).

    Raises :class:`~openmocap.errors.InputError` at construction when
    ``skeleton`` is None or fewer than 3 of ``names`` are its joints.
    """

    suffix = ".bvh"
    needs_skeleton = True

    def __init__(
        self,
        path: str | Path,
        names: list[str],
        rate: float,
        units: str = "mm",
        *,
        skeleton: Skeleton | BVH | None = None,
        up: str = "y",
        lengths: str = "data",
        where: str = "--skeleton",
        fsync: bool = False,
    ) -> None:
        if isinstance(skeleton, BVH):
            skeleton = skeleton.skeleton
        check_joints(skeleton, list(names), where if skeleton is not None else "--format bvh")
        z_up(np.zeros(3), up)  # rejects a bad axis before any frame is processed
        super().__init__(path, names, rate, units, fsync=fsync)
        self.skeleton = skeleton
        self.up = up
        self.lengths = lengths
        self.fit: IKFit | None = None

    def publish(self, samples: Samples) -> None:
        xyz = from_z_up(samples.table.xyz, self.up)
        self.fit = solve_ik(self.skeleton, samples.table.names, xyz, lengths=self.lengths)
        write_bvh(self.path, BVH(self.fit.skeleton, 1.0 / self.rate, self.fit.motion))
