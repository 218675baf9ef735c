"""Marker motion to drive the synthetic rig, from BVH, C3D or TRC files.

Every source becomes a :class:`Motion`: a :class:`~openmocap.types.MarkerTable`
in millimetres with Z up, plus, for a skeleton source, the bones between
markers that the renderer uses as the body for self-occlusion.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from openmocap.errors import InputError
from openmocap.types import MM_PER_UNIT, MarkerTable

if TYPE_CHECKING:
    from openmocap.labels.bvh import BVH

DEFAULT_MOTION = "cmu_131_01_walk.bvh"
"""The packaged motion (in ``openmocap/synthetic/data``), see its README."""


@dataclass
class Motion:
    """Markers over time, and what is known of the body that carries them.

    Attributes
    ----------
    table : MarkerTable
        ``xyz`` ``(F, M, 3)`` float64 millimetres, Z up, NaN where missing.
    bones : (B, 2) int64 or None
        Marker index pairs joined by a body segment (a skeleton's bones), or
        None when the source has no skeleton (C3D, TRC).
    source : str
        Where the motion came from (a path, or a description).

    ``names``, ``xyz``, ``rate``, ``units`` and ``n_frames`` read through to
    the table, so a Motion can be used where a MarkerTable is expected.
    """

    table: MarkerTable
    bones: np.ndarray | None = None
    source: str = ""

    def __post_init__(self) -> None:
        if self.bones is not None:
            self.bones = np.asarray(self.bones, dtype=np.int64).reshape(-1, 2)

    @property
    def names(self) -> list[str]:
        return self.table.names

    @property
    def xyz(self) -> np.ndarray:
        return self.table.xyz

    @property
    def rate(self) -> float:
        return self.table.rate

    @property
    def units(self) -> str:
        return self.table.units

    @property
    def n_frames(self) -> int:
        return self.table.n_frames

    def frames(self, start: int, stop: int | None = None) -> Motion:
        """The frames ``start:stop`` (the time origin moves to ``start``)."""
        table = replace(self.table, xyz=self.table.xyz[start:stop])
        return replace(self, table=table)


def load_motion(path: str | Path, scale: float | None = None, up: str | None = None) -> Motion:
    """Read a ``.bvh``, ``.c3d`` or ``.trc`` file as markers in mm, Z up.

    Parameters
    ----------
    path : the file; its suffix picks the reader.
    scale : float, optional
        Millimetres per file unit. Default: for BVH the CMU database's unit
        (:data:`~openmocap.motion.bvh_markers.CMU_SCALE`, about 56.44 mm), for
        C3D and TRC the file's own ``units``.
    up : str, optional
        The file's up axis, ``"x"``, ``"y"``, ``"z"``, optionally with a sign
        (``"-y"``). Default: ``"y"`` for BVH; for C3D and TRC guessed from the
        data (see :func:`guess_up`).

    Raises
    ------
    InputError
        Missing file, unknown suffix, or a file the reader rejects.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".bvh", ".c3d", ".trc"):
        raise InputError(path, "unknown motion format (expected .bvh, .c3d or .trc)")
    if not path.is_file():
        raise InputError(path, "motion file not found")
    if scale is not None and not (np.isfinite(scale) and scale > 0):
        raise InputError(path, f"scale must be a positive number, got {scale}")
    if suffix == ".bvh":
        from openmocap.labels.bvh import read_bvh
        from openmocap.motion.bvh_markers import CMU_SCALE

        bvh = read_bvh(path)
        if bvh.n_frames == 0:
            raise InputError(path, "the motion has no frames")
        motion = bvh_joint_markers(path, bvh, CMU_SCALE if scale is None else scale, up or "y")
        return replace(motion, source=str(path))
    if suffix == ".c3d":
        from openmocap.motion.c3d import read_c3d

        table = read_c3d(path)
    else:
        table = _read_trc(path)
    if table.n_frames == 0 or len(table.names) == 0:
        raise InputError(path, "the file holds no marker samples")
    table = to_millimetres(table, path, scale)
    try:
        up_axis = guess_up(table.xyz) if up is None else up
        xyz = z_up(table.xyz, up_axis)
    except ValueError as err:
        raise InputError(path, str(err)) from None
    return Motion(replace(table, xyz=xyz), None, str(path))


def bvh_joint_markers(path: str | Path, bvh: BVH, scale: float, up: str) -> Motion:
    """:func:`~openmocap.motion.bvh_markers.motion_from_bvh`, with joint positions that
    overflow (offsets or positions near the largest float) an :class:`InputError`."""
    from openmocap.motion.bvh_markers import motion_from_bvh

    with np.errstate(over="ignore", invalid="ignore"):  # checked below
        motion = motion_from_bvh(bvh, scale=scale, up=up)
    if not np.isfinite(motion.xyz).all():
        raise InputError(path, "joint positions too large to compute (offsets or positions "
                         "near the largest float)")
    return motion


def _read_trc(path: Path) -> MarkerTable:
    try:
        from openmocap.output.trc import read_trc
    except ImportError as err:
        raise InputError(path, f"TRC reading is not available: {err}") from None
    # Some writers (OpenSim's among them) write a missing marker as 0 0 0.
    return read_trc(path, zeros_missing=True)


def to_millimetres(table: MarkerTable, where: str | Path, scale: float | None) -> MarkerTable:
    """The table in mm: multiplied by ``scale`` if given, else by its ``units``.

    A coordinate that is infinite (in the file, or once in mm) raises :class:`InputError`.
    """
    if scale is None:
        unit = str(table.units).strip().lower()
        if unit not in MM_PER_UNIT:
            raise InputError(
                where, f"unknown units {table.units!r} (known: {', '.join(MM_PER_UNIT)}); "
                "give a scale in mm per unit"
            )
        scale = MM_PER_UNIT[unit]
    with np.errstate(over="ignore"):
        xyz = np.asarray(table.xyz, dtype=np.float64) * scale
    if np.isinf(xyz).any():
        frame, marker = np.argwhere(np.isinf(xyz))[0][:2]
        raise InputError(where, f"marker {table.names[marker]} in frame {frame} is infinite "
                         "in mm (NaN is missing; inf is not a position)")
    return replace(table, xyz=xyz, units="mm")


def guess_up(xyz: np.ndarray) -> str:
    """The up axis of a standing or walking body's markers, e.g. ``"z"`` or ``"-y"``.

    The body is taller than it is deep or wide, so the axis with the largest
    median per-frame extent is vertical. Its sign: labs put the floor at 0,
    so if (nearly) every value lies on one side of 0 that side is up;
    otherwise up is the side where most markers sit relative to the middle
    of the body's height.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    valid = np.isfinite(xyz).all(axis=-1)
    good = valid.sum(axis=1) >= 2
    if not good.any():
        raise ValueError("too few markers to tell which axis is up; give the up axis")
    frames = np.where(valid[good, :, None], xyz[good], np.nan)
    extent = np.nanmedian(np.nanmax(frames, axis=1) - np.nanmin(frames, axis=1), axis=0)
    axis = int(np.argmax(extent))
    values = frames[..., axis]
    low, high = np.nanpercentile(values, [1, 99])
    if low > -0.05 * extent[axis]:
        return "xyz"[axis]
    if high < 0.05 * extent[axis]:
        return "-" + "xyz"[axis]
    bottom = np.nanmin(values, axis=1, keepdims=True)
    top = np.nanmax(values, axis=1, keepdims=True)
    relative = (values - bottom) / np.maximum(top - bottom, 1e-9)
    return ("" if np.nanmedian(relative) >= 0.5 else "-") + "xyz"[axis]


def z_up(xyz: np.ndarray, up: str) -> np.ndarray:
    """Rotate ``(..., 3)`` points whose up axis is ``up`` so that up is +Z (a proper rotation)."""
    key = up.strip().lower().lstrip("+")
    rotations = {
        "z": np.eye(3),
        "-z": np.diag([1.0, -1.0, -1.0]),
        "y": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
        "-y": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),
        "x": np.array([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]]),
        "-x": np.array([[0.0, 1, 0], [0, 0, -1], [-1, 0, 0]]),
    }
    if key not in rotations:
        raise ValueError(f"up axis must be one of x, y, z, -x, -y, -z, got {up!r}")
    return np.asarray(xyz, dtype=np.float64) @ rotations[key].T


def resample(motion: MarkerTable | Motion, rate: float) -> MarkerTable | Motion:
    """Linear interpolation in time to ``rate`` (Hz); returns the same type it is given.

    The new frames are at ``k / rate`` seconds, ``k = 0, 1, ...`` up to the
    last original frame; a sample interpolated from a missing one is missing.
    """
    if isinstance(motion, Motion):
        return replace(motion, table=resample(motion.table, rate))
    table = motion
    if not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be positive, got {rate}")
    xyz = np.asarray(table.xyz, dtype=np.float64)
    n = xyz.shape[0]
    if n == 0 or rate == table.rate:
        return replace(table, xyz=xyz.copy(), rate=float(rate))
    duration = (n - 1) / table.rate
    times = np.arange(int(np.floor(duration * rate + 1e-9)) + 1) / rate
    position = np.minimum(times * table.rate, n - 1)
    i0 = np.floor(position).astype(np.int64)
    w = position - i0
    i1 = np.minimum(i0 + 1, n - 1)
    w_ = w[:, None, None]
    a, b = xyz[i0], xyz[i1]
    exact = (w == 0)[:, None, None]
    out = np.where(exact, a, (1.0 - w_) * a + w_ * b)
    return replace(table, xyz=out, rate=float(rate))


def trim_missing(motion: Motion, min_fraction: float = 0.5) -> Motion:
    """Drop leading and trailing frames in which fewer than ``min_fraction`` of the markers exist.

    Markers missing in every remaining frame are dropped too (with the bones
    that use them).
    """
    valid = np.isfinite(motion.xyz).all(axis=-1)
    enough = valid.mean(axis=1) >= min_fraction if valid.shape[1] else np.zeros(0, bool)
    if not enough.any():
        raise InputError(motion.source or "motion",
                         f"no frame has {min_fraction:.0%} of its markers")
    first = int(np.argmax(enough))
    last = len(enough) - int(np.argmax(enough[::-1]))
    trimmed = motion.frames(first, last)
    keep = np.isfinite(trimmed.xyz).all(axis=-1).any(axis=0)
    if keep.all():
        return trimmed
    return select_markers(trimmed, np.flatnonzero(keep))


def select_markers(motion: Motion, indices: np.ndarray) -> Motion:
    """The markers ``indices`` (in that order), with the bones between them."""
    indices = np.asarray(indices, dtype=np.int64)
    table = replace(motion.table, names=[motion.names[i] for i in indices],
                    xyz=motion.xyz[:, indices])
    bones = None
    if motion.bones is not None:
        new = np.full(len(motion.names), -1)
        new[indices] = np.arange(len(indices))
        mapped = new[motion.bones]
        bones = mapped[(mapped >= 0).all(axis=1)]
    return Motion(table, bones, motion.source)


def default_motion() -> Motion:
    """The walk shipped with the package (CMU 131_01, about 3.3 s; see the data README)."""
    ref = resources.files("openmocap.synthetic") / "data" / DEFAULT_MOTION
    with resources.as_file(ref) as path:
        return load_motion(path)
