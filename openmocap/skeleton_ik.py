"""Inverse kinematics: a skeleton's joint angles from 3D markers placed at its joints.

Given a :class:`~openmocap.skeleton.Skeleton` (from a BVH file) and markers
named after its joints, :func:`solve_ik` finds, frame by frame, the root
position and every joint's rotation channels (degrees, in the BVH channel
conventions of :mod:`openmocap.skeleton`) whose forward kinematics puts the
joints on the markers:

- bone lengths come from the data (:func:`estimate_offsets`: the median
  distance between the markers of a bone's two joints) or from the skeleton,
  scaled to the data; a bone's direction in the rest pose is the skeleton's;
- each frame is a damped least-squares problem
  (``scipy.optimize.least_squares``, Levenberg-Marquardt, analytic
  Jacobian), warm-started from the previous frame; the damping (a small
  pull towards the previous frame's angles) settles the angles the markers
  leave free, such as the twist of a bone with a single marker beyond it;
- the first frame starts from the rest pose rigidly fitted to the markers
  (Kabsch); a frame without markers keeps the previous pose.

Markers are in the skeleton's own axes and in the data's units; the solved
skeleton (:func:`ik_skeleton`) is in those units too.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from openmocap.errors import InputError
from openmocap.reconstruction.rigid import rigid_fit
from openmocap.skeleton import Joint, Skeleton

MIN_JOINTS = 3
"""Labelled joints needed to place and orient the root."""
POSITIONS = ["Xposition", "Yposition", "Zposition"]
ROTATIONS = ["Zrotation", "Yrotation", "Xrotation"]
"""Rotation order given to a root that has no rotation channels."""


@dataclass
class IKFit:
    """The result of :func:`solve_ik`.

    Attributes
    ----------
    skeleton : Skeleton
        The animated skeleton (:func:`ik_skeleton`), data units.
    motion : (F, skeleton.n_channels) float64
        Channel values per frame: root position in data units, angles in degrees.
    rms : (F,) float64
        RMS distance between the fitted joints and their markers, data units;
        NaN in frames without markers.
    """

    skeleton: Skeleton
    motion: np.ndarray
    rms: np.ndarray


def marker_joints(skeleton: Skeleton, names: list[str]) -> np.ndarray:
    """(len(names),) int64: the joint each marker name labels, -1 for names not in the skeleton."""
    index = {name: k for k, name in enumerate(skeleton.names)}
    return np.array([index.get(name, -1) for name in names], dtype=np.int64)


def check_joints(skeleton: Skeleton | None, names: list[str], where: str,
                 scalable: bool = True) -> np.ndarray:
    """:func:`marker_joints`, raising :class:`InputError` when fewer than 3 names are joints
    or (``scalable``) when no two of them are one bone apart, which scaling needs."""
    if skeleton is None:
        raise InputError(where, "BVH output needs the skeleton the labels name: give --skeleton "
                                "FILE.bvh")
    joints = marker_joints(skeleton, names)
    found = int((joints >= 0).sum())
    if found < MIN_JOINTS:
        raise InputError(where, f"only {found} of the {len(names)} labelled markers are joints of "
                                f"the skeleton; BVH output needs at least {MIN_JOINTS}")
    if scalable and not _bones(skeleton, joints):
        raise InputError(where, "no two labelled joints are one bone apart, so the skeleton "
                                "cannot be scaled to the markers")
    return joints


def _channels(joint: Joint) -> list[str]:
    if joint.is_end_site:
        return []
    rotations = [c for c in joint.channels if c.endswith("rotation")]
    if joint.parent < 0 and not rotations:
        rotations = list(ROTATIONS)
    if rotations:
        rotations += [f"{axis}rotation" for axis in "ZYX" if f"{axis}rotation" not in rotations]
    return (POSITIONS if joint.parent < 0 else []) + rotations


def ik_skeleton(skeleton: Skeleton, offsets: np.ndarray) -> Skeleton:
    """The skeleton :func:`solve_ik` animates: ``skeleton``'s joints with ``offsets``.

    A root has ``Xposition Yposition Zposition`` (its world position: its
    offset is zero) and three rotations; every other joint keeps its rotation
    channels, completed to three (in the order given, missing axes appended
    Z, Y, X), and drops position channels; end sites have none.
    """
    offsets = np.asarray(offsets, dtype=np.float64).reshape(len(skeleton), 3)
    joints = [
        Joint(j.name, j.parent, np.zeros(3) if j.parent < 0 else offsets[k], _channels(j),
              j.is_end_site)
        for k, j in enumerate(skeleton.joints)
    ]
    return Skeleton(joints)


def _bones(skeleton: Skeleton, joints: np.ndarray) -> list[tuple[int, int, int]]:
    """(marker a, marker b, joint of b) for labelled joints a, b one bone apart: every joint
    strictly between them has a zero offset, so the markers' distance is b's offset length."""
    marker_of = {int(j): i for i, j in enumerate(joints) if j >= 0}
    offsets = np.linalg.norm(skeleton.offsets, axis=1)
    tiny = 1e-6 * max(float(offsets.max(initial=0.0)), 1e-12)
    pairs = []
    for b, jb in enumerate(joints):
        if jb < 0 or offsets[jb] <= tiny:
            continue
        k = skeleton.joints[jb].parent
        while k >= 0 and k not in marker_of and offsets[k] <= tiny:
            k = skeleton.joints[k].parent
        if k >= 0 and k in marker_of:
            pairs.append((marker_of[k], b, int(jb)))
    return pairs


def estimate_offsets(
    skeleton: Skeleton,
    names: list[str],
    xyz: np.ndarray,
    *,
    lengths: str = "data",
    scale: float | None = None,
) -> np.ndarray:
    """Joint offsets (n_joints, 3) in the data's units, in the skeleton's rest directions.

    ``lengths="data"``: a bone between two labelled joints (see
    :func:`_bones`) gets the median distance of their markers over the
    frames; every other bone the skeleton's length times ``scale``.
    ``lengths="skeleton"``: every bone the skeleton's length times ``scale``.
    ``scale`` (data units per skeleton unit) defaults to the median ratio of
    the measured lengths to the skeleton's.

    Raises
    ------
    InputError
        No bone can be measured and no ``scale`` is given.
    """
    if lengths not in ("data", "skeleton"):
        raise ValueError(f"lengths must be 'data' or 'skeleton', got {lengths!r}")
    xyz = np.asarray(xyz, dtype=np.float64)
    template = skeleton.offsets
    norms = np.linalg.norm(template, axis=1)
    measured = {}
    for a, b, jb in _bones(skeleton, marker_joints(skeleton, names)):
        distance = np.linalg.norm(xyz[:, b] - xyz[:, a], axis=-1)
        distance = distance[np.isfinite(distance)]
        if len(distance):
            measured[jb] = float(np.median(distance))
    if scale is None:
        if not measured:
            raise InputError("--skeleton", "cannot scale the skeleton to the markers: no two "
                                           "labelled joints are one bone apart in any frame")
        scale = float(np.median([measured[j] / norms[j] for j in measured]))
    offsets = template * scale
    if lengths == "data":
        for j, length in measured.items():
            offsets[j] = template[j] / norms[j] * length
    return offsets


class _Model:
    """Forward kinematics of an :func:`ik_skeleton` with the world axes of its channels."""

    def __init__(self, skeleton: Skeleton) -> None:
        self.skeleton = skeleton
        n = len(skeleton)
        self.n = n
        self.parents = skeleton.parents
        self.offsets = skeleton.offsets
        depth = np.zeros(n, dtype=np.int64)
        for k, joint in enumerate(skeleton.joints):
            depth[k] = 0 if joint.parent < 0 else depth[joint.parent] + 1
        self.levels = [np.flatnonzero(depth == d) for d in range(int(depth.max()) + 1)]
        starts = skeleton.channel_starts
        rot_joints, rot_cols, rot_axes, pos_cols, pos_axes, pos_joints = [], [], [], [], [], []
        for k, joint in enumerate(skeleton.joints):
            rotations = [c for c in joint.channels if c.endswith("rotation")]
            if rotations:
                rot_joints.append(k)
            for c, channel in enumerate(joint.channels):
                axis = "XYZ".index(channel[0])
                if channel.endswith("rotation"):
                    rot_cols.append(starts[k] + c)
                    rot_axes.append(axis)
                else:
                    pos_cols.append(starts[k] + c)
                    pos_axes.append(axis)
                    pos_joints.append(k)
        self.rot_joints = np.array(rot_joints, dtype=np.int64)  # each with 3 rotations
        self.rot_cols = np.array(rot_cols, dtype=np.int64)
        self.rot_axes = np.array(rot_axes, dtype=np.int64)
        self.pos_cols = np.array(pos_cols, dtype=np.int64)
        self.pos_axes = np.array(pos_axes, dtype=np.int64)
        self.pos_joints = np.array(pos_joints, dtype=np.int64)
        self.channel_joint = np.repeat(self.rot_joints, 3)
        # Cross-product matrices of each rotation channel's local axis, for Rodrigues' formula.
        k_mats = np.zeros((len(rot_axes), 3, 3))
        for c, axis in enumerate(rot_axes):
            i, j = (axis + 1) % 3, (axis + 2) % 3
            k_mats[c, j, i], k_mats[c, i, j] = 1.0, -1.0
        self.k_mats = k_mats
        self.k2_mats = k_mats @ k_mats
        # below[j, k]: joint k is a strict descendant of joint j.
        below = np.zeros((n, n), dtype=bool)
        for k in range(n):
            j = self.parents[k]
            while j >= 0:
                below[j, k] = True
                j = self.parents[j]
        self.below = below
        self.in_tree = below | np.eye(n, dtype=bool)
        self.n_channels = skeleton.n_channels

    def pose(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions (n, 3) and world axes (n_rot, 3) of the rotation channels."""
        angles = np.radians(params[self.rot_cols])
        s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
        mats = np.eye(3) + s * self.k_mats + (1.0 - c) * self.k2_mats
        mats = mats.reshape(-1, 3, 3, 3)
        m01 = mats[:, 0] @ mats[:, 1]
        local = np.broadcast_to(np.eye(3), (self.n, 3, 3)).copy()
        local[self.rot_joints] = m01 @ mats[:, 2]
        rotation = np.empty((self.n, 3, 3))
        position = np.empty((self.n, 3))
        translation = self.offsets.copy()
        np.add.at(translation, (self.pos_joints, self.pos_axes), params[self.pos_cols])
        for level in self.levels:
            parents = self.parents[level]
            if parents[0] < 0:
                rotation[level] = local[level]
                position[level] = translation[level]
                continue
            rotation[level] = rotation[parents] @ local[level]
            position[level] = position[parents] + np.einsum(
                "kij,kj->ki", rotation[parents], translation[level])
        base = np.broadcast_to(np.eye(3), (len(self.rot_joints), 3, 3)).copy()
        has_parent = self.parents[self.rot_joints] >= 0
        base[has_parent] = rotation[self.parents[self.rot_joints[has_parent]]]
        frames = np.stack([base, base @ mats[:, 0], base @ m01], axis=1).reshape(-1, 3, 3)
        axes = frames[np.arange(len(frames)), :, self.rot_axes]
        return position, axes

    def jacobian(self, position: np.ndarray, axes: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """d(position[joints]) / d(params): (3 m, n_channels), angles in degrees."""
        m = len(joints)
        jac = np.zeros((m, 3, self.n_channels))
        lever = position[joints][None] - position[self.channel_joint][:, None]
        moved = np.cross(axes[:, None, :], lever) * self.below[self.channel_joint][:, joints, None]
        jac[:, :, self.rot_cols] = np.radians(moved).transpose(1, 2, 0)
        inside = self.in_tree[self.pos_joints][:, joints]  # (n_pos, m)
        jac[:, self.pos_axes, self.pos_cols] = inside.T
        return jac.reshape(3 * m, self.n_channels)


def _initial(model: _Model, joints: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Channel values of the rest pose rigidly fitted (Kabsch) to ``target`` (m, 3)."""
    params = np.zeros(model.n_channels)
    rest, _ = model.pose(params)
    rotation, shift, _ = rigid_fit(rest[joints], target)
    root = int(np.flatnonzero(model.parents < 0)[0])
    joint = model.skeleton.joints[root]
    order = "".join(c[0] for c in joint.channels if c.endswith("rotation"))
    start = model.skeleton.channel_starts[root]
    params[start:start + 3] = shift
    params[start + 3:start + 6] = Rotation.from_matrix(rotation).as_euler(order, degrees=True)
    return params


def solve_ik(
    skeleton: Skeleton,
    names: list[str],
    xyz: np.ndarray,
    *,
    lengths: str = "data",
    scale: float | None = None,
    offsets: np.ndarray | None = None,
    damping: float = 0.01,
    progress: Callable[[int, int], None] | None = None,
) -> IKFit:
    """Fit ``skeleton`` to markers at its joints, frame by frame.

    Parameters
    ----------
    skeleton : Skeleton
        Its joint names label the markers; its offsets give the rest pose.
    names : list of str, length M
        Marker names; those that are not joints are ignored.
    xyz : (F, M, 3) float64
        Marker positions in the skeleton's axes and the data's units, NaN
        where missing.
    lengths, scale : see :func:`estimate_offsets` (ignored if ``offsets``).
    offsets : (n_joints, 3) float64, optional
        Bone offsets in data units, instead of estimating them.
    damping : float
        Weight of the pull towards the previous frame: a degree costs
        ``damping`` x (mean bone length) x pi / 180 of marker distance.
    progress : called as ``progress(frames_done, F)``.

    Raises
    ------
    InputError
        Fewer than 3 names are joints of the skeleton, or the skeleton cannot
        be scaled (see :func:`estimate_offsets`).
    """
    joints = check_joints(skeleton, names, "--skeleton",
                          scalable=offsets is None and scale is None)
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 3 or xyz.shape[1:] != (len(names), 3):
        raise ValueError(f"xyz must have shape (F, {len(names)}, 3), got {xyz.shape}")
    if offsets is None:
        offsets = estimate_offsets(skeleton, names, xyz, lengths=lengths, scale=scale)
    model = _Model(ik_skeleton(skeleton, offsets))
    used = np.flatnonzero(joints >= 0)
    joints, xyz = joints[used], xyz[:, used]
    bone = np.linalg.norm(model.offsets, axis=1)
    weight = damping * float(bone[bone > 0].mean() if (bone > 0).any() else 1.0) * np.pi / 180
    damp = np.full(model.n_channels, weight)
    damp[model.pos_cols] = damping

    n_frames = xyz.shape[0]
    motion = np.zeros((n_frames, model.n_channels))
    rms = np.full(n_frames, np.nan)
    previous: np.ndarray | None = None
    first_solved = None
    for f in range(n_frames):
        seen = np.isfinite(xyz[f]).all(axis=1)
        if not seen.any():
            if previous is not None:
                motion[f] = previous
            continue
        obs, target = joints[seen], xyz[f, seen]
        if previous is None:
            previous = _initial(model, obs, target)
            first_solved = f
        params, rms[f] = _solve_frame(model, previous, obs, target, damp)
        motion[f] = previous = params
        if progress is not None:
            progress(f + 1, n_frames)
    if first_solved is not None:
        motion[:first_solved] = motion[first_solved]
    return IKFit(model.skeleton, motion, rms)


def _solve_frame(model: _Model, previous: np.ndarray, joints: np.ndarray, target: np.ndarray,
                 damp: np.ndarray) -> tuple[np.ndarray, float]:
    """One frame's channel values, from ``previous``, and the RMS marker distance."""
    rotating = model.below[model.channel_joint][:, joints].any(axis=1)
    free = np.zeros(model.n_channels, dtype=bool)
    free[model.rot_cols[rotating]] = True
    free[model.pos_cols] = True
    columns = np.flatnonzero(free)
    weights = damp[columns]
    cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def pose(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = x.tobytes()
        if key not in cache:
            params = previous.copy()
            params[columns] = x
            cache.clear()
            cache[key] = model.pose(params)
        return cache[key]

    def residuals(x: np.ndarray) -> np.ndarray:
        position, _ = pose(x)
        return np.concatenate([(position[joints] - target).ravel(),
                               weights * (x - previous[columns])])

    def jacobian(x: np.ndarray) -> np.ndarray:
        position, axes = pose(x)
        return np.vstack([model.jacobian(position, axes, joints)[:, columns],
                          np.diag(weights)])

    fit = least_squares(residuals, previous[columns], jac=jacobian, method="lm",
                        ftol=1e-6, xtol=1e-6)
    params = previous.copy()
    params[columns] = fit.x
    position, _ = model.pose(params)
    error = np.linalg.norm(position[joints] - target, axis=1)
    return params, float(np.sqrt(np.mean(error ** 2)))
