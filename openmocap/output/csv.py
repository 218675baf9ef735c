"""Tidy CSV marker files: one row per frame and marker.

Columns::

    frame,time,marker,x,y,z,residual,cameras,filled

``frame`` counts from 0 (the take's ``frame_000000.png``), ``time`` is
``frame / rate`` in seconds, ``x y z`` are in the calibration's units (the
header of the first column says nothing of them; the TRC and C3D files do),
``residual`` is the RMS reprojection error in px, ``cameras`` the number of
cameras the marker was triangulated from, ``filled`` 1 for a gap-filled
sample. A missing sample keeps its row, with ``x y z residual`` empty and
``cameras`` 0. Marker names are quoted as CSV requires (RFC 4180).

:class:`CSVWriter` streams: each frame's rows are appended to
``<path>.partial`` unbuffered (the partial file is itself a valid CSV), and
``close()`` syncs it and renames it to ``path``. A marker found during the
take (its name extends the writer's names) has rows from the frame it
appears in.
"""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path

import numpy as np

from openmocap.errors import InputError
from openmocap.output.atomic import write_atomic, write_problem
from openmocap.output.base import PartialFileWriter, camera_use, publish_partial
from openmocap.output.spool import Samples, open_unbuffered, samples_of, write_all
from openmocap.types import Markers3D, MarkerTable

HEADER = "frame,time,marker,x,y,z,residual,cameras,filled\n"
DECIMALS = {"mm": 5, "cm": 6, "m": 8}
"""Decimals of x, y, z per unit (0.01 µm, as in TRC files; 6 for any other unit)."""


def _quoted(name: str) -> str:
    out = io.StringIO()
    csv.writer(out, lineterminator="").writerow([name])
    return out.getvalue()


class _Rows:
    """Formats frames as CSV rows: the numbers of a frame in one ``%`` format, no per-value
    Python code (the names, which may hold anything, never pass through that format)."""

    def __init__(self, names: list[str], rate: float, units: str) -> None:
        self.n_markers = len(names)
        self.rate = rate
        coordinate = f"%.{DECIMALS.get(units, 6)}f"
        self.numbers = f"{coordinate},{coordinate},{coordinate},%.4f,%d,%d\x00" * len(names)
        self.names = [_quoted(name) + "," for name in names]

    def format(self, index: int, xyz: np.ndarray, residual: np.ndarray, cameras: np.ndarray,
               filled: np.ndarray) -> str:
        """Rows of frame ``index``: ``xyz`` (m, 3), ``residual`` (m,) px, ``cameras`` (m,)
        counts, ``filled`` (m,) bool."""
        m = self.n_markers
        if m == 0:
            return ""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(m, 3)
        missing = ~np.isfinite(xyz).all(axis=1)
        residual = np.asarray(residual, dtype=np.float64).reshape(m)
        values = np.empty((m, 6))
        values[:, :3] = np.where(missing[:, None], np.nan, xyz)
        values[:, 3] = np.where(missing | ~np.isfinite(residual), np.nan, residual)
        values[:, 4] = np.where(missing, 0, np.asarray(cameras).reshape(m))
        values[:, 5] = np.asarray(filled, dtype=bool).reshape(m) & ~missing
        numbers = (self.numbers % tuple(values.ravel().tolist())).replace("nan", "")
        prefix = f"{index},{index / self.rate:.6f},"
        rows = map(str.__add__, self.names, numbers.split("\x00")[:m])
        return prefix + ("\n" + prefix).join(rows) + "\n"


def _check(names: list[str], rate: float) -> None:
    if any(not name.strip() for name in names) or len(set(names)) != len(names):
        raise ValueError(f"marker names must be non-empty and distinct: {names}")
    if not (rate > 0 and math.isfinite(rate)):
        raise ValueError(f"rate must be a positive number of frames per second, got {rate}")


class CSVWriter(PartialFileWriter):
    """Streams frames to a tidy CSV (see the module docstring).

    ``write(markers, filled=None)`` takes an optional (m,) bool array of
    gap-filled samples. :meth:`abort` never creates ``path``; with
    ``keep_partial`` it keeps ``<path>.partial`` if frames were written.
    """

    suffix = ".csv"

    def __init__(self, path: str | Path, names: list[str], rate: float, units: str = "mm",
                 *, fsync: bool = False) -> None:
        super().__init__(path, names, rate, units)
        _check(self.names, self.rate)
        self.fsync = fsync
        self._rows = _Rows(self.names, self.rate, units)
        try:
            self._file = open_unbuffered(self.partial_path)
        except OSError as err:
            raise InputError(self.path, write_problem(err)) from None
        try:
            write_all(self._file, HEADER.encode())
        except BaseException as err:  # an interrupt too: no partial file of nothing
            self._file.close()
            self.partial_path.unlink(missing_ok=True)
            if isinstance(err, OSError):
                raise InputError(self.path, write_problem(err)) from None
            raise

    def write(self, markers: Markers3D, filled: np.ndarray | None = None) -> None:
        if self._file is None:
            raise ValueError(f"{self.path}: write after close or abort")
        if markers.names != self.names:
            self.grow(markers.names)
        m = len(self.names)
        filled = np.zeros(m, bool) if filled is None else filled
        text = self._rows.format(self.n_frames, markers.xyz, markers.residual,
                                 camera_use(markers.cameras, m).sum(axis=1), filled)
        try:
            write_all(self._file, text.encode())
            if self.fsync:
                os.fsync(self._file.fileno())
        except OSError as err:
            raise InputError(self.path, write_problem(err)) from None
        self.n_frames += 1

    def grow(self, names: list[str]) -> None:
        """Add the markers ``names[len(self.names):]`` for the frames written from now on."""
        names = list(names)
        if names[:len(self.names)] != self.names:
            raise ValueError("markers.names differ from the writer's names")
        _check(names, self.rate)
        self.names = names
        self._rows = _Rows(names, self.rate, self.units)

    def close(self) -> None:
        """Publish ``path`` (see :func:`~openmocap.output.base.publish_partial` for errors)."""
        if self._file is None:
            return
        file, self._file = self._file, None

        def publish() -> None:
            try:
                os.fsync(file.fileno())
            finally:
                file.close()
            os.replace(self.partial_path, self.path)

        publish_partial(self.path, self.partial_path, publish)


def format_samples(samples: Samples) -> str:
    """The text of a tidy CSV of a whole take."""
    table = samples.table
    names = list(table.names)
    _check(names, float(table.rate))
    rows = _Rows(names, float(table.rate), table.units)
    return HEADER + "".join(
        rows.format(i, table.xyz[i], samples.residual[i], samples.n_cameras[i],
                    samples.filled[i])
        for i in range(table.n_frames)
    )


def write_csv(
    path: str | Path,
    table: MarkerTable,
    *,
    residual: np.ndarray | None = None,
    cameras: np.ndarray | None = None,
    filled: np.ndarray | None = None,
) -> None:
    """Write a whole take at once, atomically.

    ``residual`` (F, M) px, ``cameras`` (F, M) counts or (F, M, C) bool,
    ``filled`` (F, M) bool, as in :func:`~openmocap.output.c3d.write_c3d`.
    """
    write_atomic(path, format_samples(samples_of(table, residual, cameras, filled)).encode())
