"""A joint hierarchy (as in a BVH file) and its forward kinematics.

Conventions follow BVH: a joint's local transform is a translation (its
``offset``, plus its position channels) followed by the rotations of its
rotation channels, applied in the order they are listed (``Zrotation
Yrotation Xrotation`` means ``R = Rz @ Ry @ Rx``), angles in degrees. A
child's world position is ``p_parent + R_parent_world @ t_child``.

Position channels: on a root joint they add to its offset (the usual BVH
reading); on any other joint they replace the offset's component (files that
put position channels on every joint write the rest offset there).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

CHANNEL_NAMES = (
    "Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation",
)


@dataclass
class Joint:
    """One joint, or an end site (a joint with no channels that ends a chain).

    ``offset`` is ``(3,)`` float64 in skeleton units, relative to the parent;
    ``parent`` is the parent's index in :attr:`Skeleton.joints`, -1 for a root.
    """

    name: str
    parent: int
    offset: np.ndarray
    channels: list[str] = field(default_factory=list)
    is_end_site: bool = False

    def __post_init__(self) -> None:
        self.offset = np.asarray(self.offset, dtype=np.float64).reshape(3)
        for ch in self.channels:
            if ch not in CHANNEL_NAMES:
                raise ValueError(f"joint {self.name!r}: unknown channel {ch!r}")


@dataclass
class Skeleton:
    """Joints in file order: every parent comes before its children."""

    joints: list[Joint]

    def __post_init__(self) -> None:
        for i, joint in enumerate(self.joints):
            if not -1 <= joint.parent < i:
                raise ValueError(
                    f"joint {i} ({joint.name!r}) has parent {joint.parent}; "
                    "parents must come before their children"
                )

    def __len__(self) -> int:
        return len(self.joints)

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def parents(self) -> np.ndarray:
        """(n_joints,) int64 parent index of each joint, -1 for roots."""
        return np.array([j.parent for j in self.joints], dtype=np.int64)

    @property
    def offsets(self) -> np.ndarray:
        """(n_joints, 3) float64 offsets, skeleton units."""
        return np.array([j.offset for j in self.joints]).reshape(-1, 3)

    @property
    def n_channels(self) -> int:
        return sum(len(j.channels) for j in self.joints)

    @property
    def channel_starts(self) -> np.ndarray:
        """(n_joints,) int64: the column of each joint's first channel in the motion."""
        counts = np.array([len(j.channels) for j in self.joints], dtype=np.int64)
        return np.cumsum(counts) - counts

    def children(self, i: int) -> list[int]:
        return [k for k, j in enumerate(self.joints) if j.parent == i]

    def index(self, name: str) -> int:
        for k, joint in enumerate(self.joints):
            if joint.name == name:
                return k
        raise KeyError(name)

    def bones(self) -> list[tuple[int, int]]:
        """(parent, child) index pairs, one per non-root joint."""
        return [(j.parent, k) for k, j in enumerate(self.joints) if j.parent >= 0]


def axis_rotations(axis: str, degrees: np.ndarray) -> np.ndarray:
    """(F,) angles in degrees about ``"X"``, ``"Y"`` or ``"Z"`` -> (F, 3, 3) rotation matrices."""
    a = np.radians(np.asarray(degrees, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    out = np.zeros((len(a), 3, 3))
    i = "XYZ".index(axis)
    j, k = (i + 1) % 3, (i + 2) % 3
    out[:, i, i] = 1.0
    out[:, j, j] = c
    out[:, k, k] = c
    out[:, j, k] = -s
    out[:, k, j] = s
    return out


def forward_kinematics(skeleton: Skeleton, motion: np.ndarray) -> np.ndarray:
    """World positions of every joint and end site.

    Parameters
    ----------
    skeleton : Skeleton
    motion : (F, n_channels) float64
        Channel values per frame in the skeleton's channel order; positions in
        skeleton units, rotations in degrees.

    Returns
    -------
    (F, n_joints, 3) float64
        World positions, skeleton units, in the file's own axes.
    """
    motion = np.asarray(motion, dtype=np.float64)
    if motion.ndim != 2 or motion.shape[1] != skeleton.n_channels:
        raise ValueError(
            f"motion must have shape (F, {skeleton.n_channels}), got {motion.shape}"
        )
    n_frames = motion.shape[0]
    n_joints = len(skeleton)
    positions = np.empty((n_frames, n_joints, 3))
    rotations = np.empty((n_frames, n_joints, 3, 3))
    starts = skeleton.channel_starts
    for k, joint in enumerate(skeleton.joints):
        translation = np.broadcast_to(joint.offset, (n_frames, 3)).copy()
        local = None
        for c, channel in enumerate(joint.channels):
            values = motion[:, starts[k] + c]
            axis = "XYZ".index(channel[0])
            if channel.endswith("position"):
                if joint.parent < 0:
                    translation[:, axis] += values
                else:
                    translation[:, axis] = values
            else:
                r = axis_rotations(channel[0], values)
                local = r if local is None else local @ r
        if joint.parent < 0:
            positions[:, k] = translation
            rotations[:, k] = np.eye(3) if local is None else local
        else:
            parent_rot = rotations[:, joint.parent]
            positions[:, k] = positions[:, joint.parent] + np.einsum(
                "fij,fj->fi", parent_rot, translation
            )
            rotations[:, k] = parent_rot if local is None else parent_rot @ local
    return positions
