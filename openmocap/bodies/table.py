"""Rigid bodies over a whole marker table: the poses, and the table with the bodies'
markers as named columns (``process --bodies``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from openmocap.bodies.model import RigidBody
from openmocap.bodies.solve import BodySolver
from openmocap.labels.names import is_unnamed


@dataclass
class TablePoses:
    """Every frame's poses (F frames, B bodies; fields as :class:`BodyPoses`, stacked)."""

    names: list[str]
    position: np.ndarray
    quaternion: np.ndarray
    residual: np.ndarray
    markers: np.ndarray
    tracked: np.ndarray


def solve_table(bodies: list[RigidBody], names: list[str], xyz_mm: np.ndarray, rate: float
                ) -> tuple[TablePoses, np.ndarray]:
    """Solve every frame of ``xyz_mm`` (F, n, 3) mm, columns named ``names``, in order.

    Returns the poses and ``assigned`` (F, n) int64: the index in the solver's
    ``marker_names`` of the body marker each sample is, -1 for none.
    """
    solver = BodySolver(bodies, rate)
    n_frames = len(xyz_mm)
    B = len(bodies)
    poses = TablePoses([b.name for b in bodies], np.full((n_frames, B, 3), np.nan),
                       np.full((n_frames, B, 4), np.nan), np.full((n_frames, B), np.nan),
                       np.zeros((n_frames, B), np.int64), np.zeros((n_frames, B), bool))
    assigned = np.full(xyz_mm.shape[:2], -1, np.int64)
    for f in range(n_frames):
        pose, assigned[f] = solver.solve(xyz_mm[f], names)
        poses.position[f], poses.quaternion[f] = pose.position, pose.quaternion
        poses.residual[f], poses.markers[f], poses.tracked[f] = (pose.residual, pose.markers,
                                                                 pose.tracked)
    return poses, assigned


def relabel(bodies: list[RigidBody], names: list[str], assigned: np.ndarray,
            *tables: np.ndarray) -> tuple[list[str], list[np.ndarray]]:
    """The columns rearranged: first one per body marker (its name, its samples gathered
    from whichever column ``assigned`` says was it), then the other columns without those
    samples (the empty ones dropped, the unnamed renumbered ``M001``... by first
    appearance). Each of ``tables`` is (F, n, ...) and comes back (F, n', ...)."""
    marker_names = [m for b in bodies for m in b.markers]
    n_frames, n = assigned.shape
    k = len(marker_names)
    frames, cols = np.nonzero(assigned >= 0)
    left = assigned < 0
    for table in tables:
        if table.shape[:2] != (n_frames, n):
            raise ValueError("tables must be (F, n, ...) like assigned")
    rest_seen = left & np.isfinite(tables[0].reshape(n_frames, n, -1)).all(axis=-1)
    keep = [j for j in range(n) if rest_seen[:, j].any() and names[j] not in marker_names]
    first = np.array([np.argmax(rest_seen[:, j]) for j in keep], np.int64)
    unnamed = [j for j in keep if is_unnamed(names[j])]
    unnamed.sort(key=lambda j: int(first[keep.index(j)]))
    renamed = {j: f"M{i + 1:03d}" for i, j in enumerate(unnamed)}
    named_rest = [j for j in keep if j not in renamed]
    order = named_rest + unnamed
    out_names = marker_names + [renamed.get(j, names[j]) for j in order]
    out = []
    for table in tables:
        fill = np.nan if table.dtype.kind == "f" else 0
        new = np.full((n_frames, k + len(order)) + table.shape[2:], fill, table.dtype)
        new[frames, assigned[frames, cols]] = table[frames, cols]
        for i, j in enumerate(order):
            new[left[:, j], k + i] = table[left[:, j], j]
        out.append(new)
    return out_names, out
