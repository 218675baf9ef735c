"""Rigid bodies in a live session: the operator's selection of markers, the bodies defined
from it (create, rename, delete, save, load) and their poses, solved frame by frame.

:class:`LiveBodies` holds no Qt and no cameras: the :class:`~openmocap.session.Session`
gives it each frame's markers (in the capture thread, :meth:`LiveBodies.solve`) and the GUI
thread edits the definitions; a lock keeps the two apart, and every change of the bodies
starts a fresh solver (its state belongs to the old set).
"""

from __future__ import annotations

import re
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from openmocap.bodies.model import (
    MIN_MARKERS,
    BodyPoses,
    RigidBody,
    check_bodies,
    read_bodies,
    write_bodies,
)
from openmocap.errors import InputError
from openmocap.labels.names import is_unnamed
from openmocap.types import Markers3D

SOLVER_RATE_HZ = 100.0
"""The solver's frame rate when the session gives none."""


def _usable_name(name: str, what: str) -> str:
    """``name`` stripped, or an :class:`InputError` if it cannot name a body."""
    name = name.strip()
    if not name or any(c in name for c in "\t\r\n\"[]."):
        raise InputError(what, f"{name!r} is not a usable body name")
    return name


class LiveBodies:
    """The session's rigid bodies, their selection and their latest poses.

    Parameters
    ----------
    mm_per_unit : how many mm one unit of the markers' coordinates is (the calibration's).
    rate : frames per second, for the solver.
    say : ``say(level, text)`` tells the operator (the session's messages): a solver that
        fails is reported once, and its bodies are untracked until they change.
    """

    def __init__(self, mm_per_unit: float = 1.0, rate: float = SOLVER_RATE_HZ,
                 say: Callable[[str, str], None] | None = None) -> None:
        self.mm_per_unit = float(mm_per_unit)
        self.rate = float(rate)
        self._say = say or (lambda level, text: None)
        self._broken = False
        self.source = ""
        self._bodies: list[RigidBody] = []
        self._selected: list[str] = []
        self._lock = threading.Lock()
        self._solver: Any = None
        self._solver_missing = False
        self._poses: tuple[int, BodyPoses] | None = None

    # ---------------------------------------------------------------------------------------
    # Selection

    @property
    def selected(self) -> list[str]:
        """The selected markers' names, in the order they were selected."""
        return list(self._selected)

    def toggle(self, name: str) -> bool:
        """Select marker ``name``, or unselect it if it was; True when now selected."""
        with self._lock:
            if name in self._selected:
                self._selected.remove(name)
                return False
            self._selected.append(name)
            return True

    def clear_selection(self) -> None:
        with self._lock:
            self._selected = []

    # ---------------------------------------------------------------------------------------
    # Definitions

    @property
    def bodies(self) -> list[RigidBody]:
        return list(self._bodies)

    def body(self, name: str) -> RigidBody:
        found = next((b for b in self._bodies if b.name == name), None)
        if found is None:
            raise InputError("rigid body", f"there is no body {name!r}")
        return found

    def next_id(self) -> int:
        """The smallest id >= 1 no body has."""
        used = {b.id for b in self._bodies}
        return next(k for k in range(1, len(used) + 2) if k not in used)

    def next_name(self) -> str:
        """``body1``, ``body2``...: the first no body has."""
        used = {b.name for b in self._bodies}
        return next(f"body{k}" for k in range(1, len(used) + 2) if f"body{k}" not in used)

    def create(self, markers: Markers3D | None, name: str | None = None) -> RigidBody:
        """A new body from the selected markers' positions in ``markers`` (one frame).

        Its layout is those positions in mm, less their centroid, axes along the world's
        (its pose is the identity where it was made), the pivot at the centroid. Its
        markers keep the selected markers' names, but for names the tracker made up
        (``M001``...), which become ``NAME_k``. The selection is cleared.
        """
        with self._lock:
            selected = list(self._selected)
        name = _usable_name(name, "rigid body") if name else self.next_name()
        if len(selected) < MIN_MARKERS:
            raise InputError("rigid body", f"select at least {MIN_MARKERS} markers (shift-click "
                             f"them in a camera window or the 3D view); {len(selected)} "
                             "selected")
        if markers is None:
            raise InputError("rigid body", "no frame yet to take the markers' positions from")
        rows = {n: i for i, n in enumerate(markers.names)}
        xyz = np.full((len(selected), 3), np.nan)
        for k, marker in enumerate(selected):
            if marker in rows:
                xyz[k] = markers.xyz[rows[marker]]
        unseen = [m for m, p in zip(selected, xyz, strict=True) if not np.isfinite(p).all()]
        if unseen:
            raise InputError("rigid body", f"marker {unseen[0]} is not seen in this frame")
        layout = xyz * self.mm_per_unit
        layout -= layout.mean(axis=0)
        names = tuple(f"{name}_{k + 1}" if is_unnamed(m) else m for k, m in enumerate(selected))
        body = RigidBody(name, self.next_id(), layout, names, np.zeros(3))
        self._replace(self._bodies + [body])
        with self._lock:
            self._selected = []
        return body

    def rename(self, old: str, new: str) -> RigidBody:
        """Rename body ``old`` (its markers named ``old_k`` become ``new_k``)."""
        body = self.body(old)
        new = _usable_name(new, f"body {old}")
        pattern = re.compile(re.escape(old) + r"_(\d+)")
        markers = tuple(f"{new}_{m.group(1)}" if (m := pattern.fullmatch(n)) else n
                        for n in body.markers)
        renamed = RigidBody(new, body.id, body.layout, markers, body.pivot)
        self._replace([renamed if b is body else b for b in self._bodies])
        return renamed

    def delete(self, name: str) -> None:
        body = self.body(name)
        self._replace([b for b in self._bodies if b is not body])

    def save(self, path: str | Path) -> None:
        """Write the bodies as a ``bodies.toml`` (SPEC section 7)."""
        if not self._bodies:
            raise InputError(path, "no rigid body is defined yet")
        try:
            write_bodies(path, self._bodies)
        except OSError as err:
            raise InputError(path, f"cannot write: {err.strerror or err}") from None
        self.source = str(path)

    def load(self, path: str | Path) -> list[RigidBody]:
        """Replace the bodies with a ``bodies.toml``'s (nothing changes if it is bad)."""
        try:
            bodies = read_bodies(path)
        except OSError as err:
            raise InputError(path, f"cannot read: {err.strerror or err}") from None
        self._replace(bodies)
        self.source = str(path)
        return bodies

    def _replace(self, bodies: list[RigidBody]) -> None:
        """Use ``bodies`` from the next frame on (checked; a fresh solver)."""
        check_bodies(bodies, "rigid bodies")
        with self._lock:
            self._bodies = list(bodies)
            self._solver = None
            self._broken = False
            self._poses = None

    # ---------------------------------------------------------------------------------------
    # Poses

    @property
    def poses(self) -> BodyPoses | None:
        """The newest frame's poses (None before a frame was solved or with no body)."""
        latest = self._poses
        return None if latest is None else latest[1]

    @property
    def poses_index(self) -> int:
        """The frame index of :attr:`poses` (-1 for none)."""
        latest = self._poses
        return -1 if latest is None else latest[0]

    def solve(self, index: int, markers: Markers3D) -> BodyPoses | None:
        """Solve frame ``index``'s poses from its markers (the capture thread, every frame)."""
        return self.solve_frame(index, markers)[1]

    def solve_frame(self, index: int, markers: Markers3D
                    ) -> tuple[list[RigidBody], BodyPoses | None, np.ndarray | None]:
        """:meth:`solve`, with the bodies solved for and the solver's ``assigned`` (per
        marker, its index among the bodies' markers in order, or -1; None: not solved)."""
        with self._lock:
            bodies = self._bodies
            if not bodies:
                return bodies, None, None
            solver = self._solver
        poses = BodyPoses.untracked(bodies)
        assigned = None
        if not self._broken:
            try:
                if solver is None:
                    solver = self._make_solver(bodies)
                    with self._lock:
                        if self._bodies is bodies:
                            self._solver = solver
                if solver is not None:
                    xyz = np.asarray(markers.xyz, np.float64) * self.mm_per_unit
                    poses, assigned = solver.solve(xyz, np.asarray(markers.names,
                                                                   dtype=object))
            except Exception as err:  # the capture goes on; the operator is told once
                self._broken = True
                self._say("error", f"rigid bodies: the solver failed ({type(err).__name__}: "
                          f"{err}); the bodies are untracked until they change")
        with self._lock:
            if self._bodies is bodies:
                self._poses = (index, poses)
        return bodies, poses, assigned

    def _make_solver(self, bodies: list[RigidBody]) -> Any:
        """A :class:`~openmocap.bodies.solve.BodySolver` for ``bodies`` (None while that
        module is missing: every body is then untracked)."""
        if self._solver_missing:
            return None
        try:
            from openmocap.bodies.solve import BodySolver
        except ModuleNotFoundError as err:
            if err.name != "openmocap.bodies.solve":
                raise
            self._solver_missing = True
            return None
        return BodySolver(bodies, rate=self.rate)
