"""Rigid bodies over a whole marker table: the poses, and the table with the bodies'
markers as named columns (``process --bodies``)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from openmocap.bodies.model import RigidBody
from openmocap.bodies.solve import BodySolver
from openmocap.labels.names import is_unnamed

SMOOTH_S = 0.05
"""Default half-window of :func:`smooth_poses`, s (5 frames each side at 100 Hz)."""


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



def smooth_poses(poses: TablePoses, rate: float, seconds: float = SMOOTH_S) -> TablePoses:
    """The poses smoothed offline: each tracked frame's position and rotation replaced by a
    local quadratic fit (Savitzky-Golay) over the tracked frames within ``seconds`` on
    either side, in the same tracked run (never across an untracked frame; a line near a
    run's ends, the pose itself when the run is shorter than 3 frames). The rotation is
    fitted as the rotation vectors relative to the frame's own. ``seconds`` 0: unchanged.

    Per-frame solving noise is white (independent from frame to frame), so a quadratic fit
    over 7 frames divides its standard deviation by about 1.7, over 11 frames (the default
    at 100 Hz) by about 2, and follows a motion of constant acceleration (linear or
    angular) exactly.
    """
    h = int(round(seconds * rate))
    if h < 1:
        return poses
    n_frames, n_bodies = poses.tracked.shape
    offsets = np.arange(-h, h + 1)
    position = poses.position.copy()
    quaternion = poses.quaternion.copy()
    frames = np.arange(n_frames)
    idx = frames[:, None] + offsets[None]
    inside = (idx >= 0) & (idx < n_frames)
    idx = np.clip(idx, 0, n_frames - 1)
    for b in range(n_bodies):
        tracked = poses.tracked[:, b]
        if tracked.sum() < 3:
            continue
        run = np.cumsum(~tracked)
        use = inside & tracked[idx] & (run[idx] == run[:, None]) & tracked[:, None]
        weights = _weights(use, offsets)
        rows = np.flatnonzero(tracked)
        w = weights[rows]
        position[rows, b] = np.einsum("fk,fki->fi", w,
                                     np.nan_to_num(poses.position[idx[rows], b]))
        own = Rotation.from_quat(poses.quaternion[rows, b])
        rel = np.zeros((len(rows), len(offsets), 3))
        for k in range(len(offsets)):
            ok = use[rows, k]
            if ok.any():
                other = Rotation.from_quat(poses.quaternion[idx[rows[ok], k], b])
                rel[ok, k] = (own[ok].inv() * other).as_rotvec()
        delta = np.einsum("fk,fki->fi", w, rel)
        quaternion[rows, b] = (own * Rotation.from_rotvec(delta)).as_quat()
    return replace(poses, position=position, quaternion=quaternion)


def _weights(use: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(F, K) weights of a least-squares polynomial's value at offset 0, fitted to the
    offsets ``use`` marks: quadratic with 5 or more, a line with 3 or 4, else the frame
    itself."""
    out = np.zeros(use.shape)
    patterns, inverse = np.unique(use, axis=0, return_inverse=True)
    centre = int(np.flatnonzero(offsets == 0)[0])
    for p, pattern in enumerate(patterns):
        n = int(pattern.sum())
        w = np.zeros(len(offsets))
        if not pattern[centre]:
            pass
        elif n < 3:
            w[centre] = 1.0
        else:
            degree = 2 if n >= 5 else 1
            k = offsets[pattern].astype(np.float64)
            A = np.vander(k, degree + 1, increasing=True)
            w[pattern] = np.linalg.pinv(A)[0]
        out[inverse.reshape(-1) == p] = w
    return out
