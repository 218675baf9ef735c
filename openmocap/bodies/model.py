"""Rigid bodies: their definitions (``bodies.toml``, SPEC section 7) and their poses.

A rigid body is three or more markers whose layout in the body's own frame is fixed (mm),
with a pivot: the point whose world position a pose reports. Poses rotate the body frame
into the world frame (``world = R @ body + t``), as unit quaternions scalar last (scipy's
``Rotation.as_quat`` order).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from openmocap.errors import InputError
from openmocap.output.atomic import write_atomic
from openmocap.toml_file import read_toml

MIN_MARKERS = 3
"""The fewest markers a body may have: three points fix a rotation."""


@dataclass(frozen=True)
class RigidBody:
    """One body's definition.

    Attributes
    ----------
    name : str
        Its name (the ``[bodies.NAME]`` table), unique in a file.
    id : int
        Its NatNet rigid-body id, >= 1, unique in a file.
    layout : (N, 3) float64
        Its markers' positions in the body frame, mm, N >= 3.
    markers : tuple of str
        One marker name per layout row (``NAME_1``, ``NAME_2``... when the file has none).
    pivot : (3,) float64
        The pivot in the body frame, mm (the layout's centroid when the file has none).
    """

    name: str
    id: int
    layout: np.ndarray
    markers: tuple[str, ...] = ()
    pivot: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))

    def __post_init__(self) -> None:
        layout = np.array(self.layout, np.float64)
        if layout.ndim != 2 or layout.shape[1] != 3 or len(layout) < MIN_MARKERS:
            raise InputError(f"body {self.name}",
                             f"layout must be {MIN_MARKERS} or more rows of x, y, z (mm)")
        if not np.isfinite(layout).all():
            raise InputError(f"body {self.name}", "layout has a non-finite coordinate")
        pivot = np.array(self.pivot, np.float64).reshape(-1)
        if pivot.shape != (3,):
            raise InputError(f"body {self.name}", "pivot must be x, y, z (mm)")
        if np.isnan(pivot).all():
            pivot = layout.mean(axis=0)
        if not np.isfinite(pivot).all():
            raise InputError(f"body {self.name}", "pivot has a non-finite coordinate")
        markers = tuple(self.markers) or tuple(f"{self.name}_{i + 1}" for i in range(len(layout)))
        if len(markers) != len(layout):
            raise InputError(f"body {self.name}",
                             f"{len(markers)} marker names for {len(layout)} layout rows")
        if len(set(markers)) != len(markers):
            raise InputError(f"body {self.name}", "a marker name appears twice")
        if isinstance(self.id, bool) or not isinstance(self.id, int | np.integer) or self.id < 1:
            raise InputError(f"body {self.name}", f"id must be an integer >= 1, got {self.id!r}")
        layout.setflags(write=False)
        pivot.setflags(write=False)
        object.__setattr__(self, "layout", layout)
        object.__setattr__(self, "pivot", pivot)
        object.__setattr__(self, "markers", markers)
        object.__setattr__(self, "id", int(self.id))

    @property
    def distances(self) -> np.ndarray:
        """(N, N) distances between the layout's markers, mm."""
        return np.linalg.norm(self.layout[:, None] - self.layout[None], axis=-1)


def check_bodies(bodies: list[RigidBody], where: str | Path = "bodies") -> list[RigidBody]:
    """``bodies``, after checking that names, ids and marker names are unique across them."""
    seen_names: set[str] = set()
    seen_ids: dict[int, str] = {}
    seen_markers: dict[str, str] = {}
    for body in bodies:
        if body.name in seen_names:
            raise InputError(where, f"body {body.name}: the name appears twice")
        if body.id in seen_ids:
            raise InputError(where, f"body {body.name}: id {body.id} is also body "
                                    f"{seen_ids[body.id]}'s")
        for marker in body.markers:
            if marker in seen_markers:
                raise InputError(where, f"body {body.name}: marker {marker} is also in body "
                                        f"{seen_markers[marker]}")
            seen_markers[marker] = body.name
        seen_names.add(body.name)
        seen_ids[body.id] = body.name
    return bodies


def read_bodies(path: str | Path) -> list[RigidBody]:
    """The bodies of a ``bodies.toml`` (SPEC section 7), in the file's order.

    Raises :class:`InputError` naming the file and the body for anything malformed.
    """
    path = Path(path)
    data = read_toml(path, "bodies file")
    tables = data.get("bodies")
    if not isinstance(tables, dict) or not tables:
        raise InputError(path, "no [bodies.NAME] table")
    bodies = []
    for name, table in tables.items():
        if not isinstance(table, dict):
            raise InputError(path, f"body {name}: expected a table")
        unknown = set(table) - {"id", "layout", "markers", "pivot"}
        if unknown:
            raise InputError(path, f"body {name}: unknown key {sorted(unknown)[0]!r}")
        for key in ("id", "layout"):
            if key not in table:
                raise InputError(path, f"body {name}: no {key}")
        try:
            layout = np.array(table["layout"], np.float64)
            pivot = np.array(table.get("pivot", [math.nan] * 3), np.float64)
        except (TypeError, ValueError):
            raise InputError(path, f"body {name}: layout and pivot must be numbers") from None
        markers = table.get("markers", ())
        if not isinstance(markers, list | tuple) or not all(isinstance(m, str) for m in markers):
            raise InputError(path, f"body {name}: markers must be a list of names")
        try:
            bodies.append(RigidBody(name, table["id"], layout, tuple(markers), pivot))
        except InputError as err:
            raise InputError(path, f"{err.where}: {err.problem}") from None
    return check_bodies(bodies, path)


def write_bodies(path: str | Path, bodies: list[RigidBody]) -> None:
    """Write ``bodies`` as a ``bodies.toml`` (atomically: all of it or nothing), one line per
    key as in SPEC section 7."""
    check_bodies(bodies, path)

    def numbers(values: np.ndarray) -> str:
        return "[" + ", ".join(repr(round(float(v), 4)) for v in values) + "]"

    lines = []
    for body in bodies:
        lines += [f"[bodies.{json.dumps(body.name)}]", f"id = {body.id}",
                  "layout = [" + ", ".join(numbers(row) for row in body.layout) + "]",
                  "markers = [" + ", ".join(json.dumps(m) for m in body.markers) + "]",
                  f"pivot = {numbers(body.pivot)}", ""]
    write_atomic(Path(path), "\n".join(lines).encode())


@dataclass(frozen=True)
class BodyPoses:
    """Every defined body's pose in one frame (B bodies, in the definitions' order).

    Attributes
    ----------
    ids : (B,) int64
        The bodies' ids.
    names : tuple of str
        The bodies' names.
    position : (B, 3) float64
        The pivot in the world frame, mm; NaN where not tracked.
    quaternion : (B, 4) float64
        Rotation body -> world, unit quaternion x, y, z, w; NaN where not tracked.
    residual : (B,) float64
        Mean distance of the markers used to their fitted places, mm; NaN where not tracked.
    markers : (B,) int64
        The number of markers the pose was fitted to (0 where not tracked).
    tracked : (B,) bool
        A pose was found and passed every check.
    """

    ids: np.ndarray
    names: tuple[str, ...]
    position: np.ndarray
    quaternion: np.ndarray
    residual: np.ndarray
    markers: np.ndarray
    tracked: np.ndarray

    @classmethod
    def untracked(cls, bodies: list[RigidBody]) -> BodyPoses:
        """Poses for ``bodies`` with none tracked."""
        n = len(bodies)
        return cls(np.array([b.id for b in bodies], np.int64), tuple(b.name for b in bodies),
                   np.full((n, 3), np.nan), np.full((n, 4), np.nan), np.full(n, np.nan),
                   np.zeros(n, np.int64), np.zeros(n, bool))
