"""TRC marker files (SPEC section 4), the format OpenSim reads.

Writing streams: :class:`TRCWriter` appends each frame to ``<final>.partial``
and flushes it, and the file appears under its final name, complete, on
``close()``. Reading (:func:`read_trc`) accepts the variants found in the wild.
"""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path

import numpy as np
from numba import njit

from openmocap.errors import InputError
from openmocap.output.atomic import atomic_output, write_atomic, write_problem
from openmocap.output.base import PartialFileWriter, publish_partial
from openmocap.types import Markers3D, MarkerTable

HEADER_KEYS = (
    "DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units",
    "OrigDataRate", "OrigDataStartFrame", "OrigNumFrames",
)
DECIMALS = {"mm": 5, "cm": 6, "m": 8}
"""Decimals written per unit: 0.01 µm whatever the unit (6 for any other unit)."""
MAX_KERNEL_DECIMALS = 12
"""More decimals than this are written by Python's ``%`` format (the kernel rounds from the
value times ``10 ** decimals``, which must stay well inside 64-bit integers)."""


def _check_names(names: list[str]) -> None:
    for name in names:
        if not name.strip() or any(c in name for c in "\t\r\n"):
            raise ValueError(f"marker name {name!r} is empty or holds a tab or line break")
    if len(set(names)) != len(names):
        raise ValueError(f"marker names repeat: {names}")


def names_line(names: list[str]) -> str:
    """Line 4 of a TRC header: ``Frame#``, ``Time``, each name and two empty fields."""
    return "\t".join(["Frame#", "Time", *(f"{name}\t\t" for name in names)]) + "\n"


def trc_header(file_name: str, names: list[str], rate: float, units: str, n_frames: int) -> str:
    """The five header lines of a TRC file, each ending in a newline."""
    rate_text = f"{rate:.10g}"
    values = (rate_text, rate_text, n_frames, len(names), units, rate_text, 1, n_frames)
    return "".join(
        line + "\n"
        for line in (
            f"PathFileType\t4\t(X/Y/Z)\t{file_name}",
            "\t".join(HEADER_KEYS),
            "\t".join(str(v) for v in values),
            names_line(names)[:-1],
            "\t\t" + "\t".join(f"X{i}\tY{i}\tZ{i}" for i in range(1, len(names) + 1)),
        )
    )


class _Rows:
    """Formats frames as TRC data rows, exactly as ``"%d\t%.6f" + "\t%.Nf" * 3n + "\t\n"``
    would (blank fields for a marker with any non-finite coordinate), in a compiled kernel;
    the rare value that lies too near a rounding tie to decide in floating point sends
    its row through the ``%`` format itself."""

    def __init__(self, n_markers: int, rate: float, decimals: int) -> None:
        self.n_markers = n_markers
        self.rate = rate
        self.decimals = decimals
        self.template = "%d\t%.6f" + f"\t%.{decimals}f" * (3 * n_markers) + "\t\n"
        # sign, 20 digits, point, decimals and a tab per value, the frame and time, newline
        self._buffer = np.empty((3 * n_markers + 2) * (24 + max(decimals, 6)) + 2, np.uint8)

    def row(self, index: int, xyz: np.ndarray) -> memoryview:
        """Row of frame ``index`` (0-based; written as index + 1) from ``xyz`` (n, 3), as
        bytes (a view valid until the next call)."""
        xyz = np.ascontiguousarray(xyz, dtype=np.float64)
        if xyz.shape != (self.n_markers, 3):
            raise ValueError(f"xyz must have shape ({self.n_markers}, 3), got {xyz.shape}")
        n = -1
        if self.decimals <= MAX_KERNEL_DECIMALS:
            n = _row_text(index + 1, index / self.rate, xyz, self.decimals, self._buffer)
        if n < 0:
            return memoryview(self._format(index, xyz).encode())
        return memoryview(self._buffer)[:n]

    def format(self, index: int, xyz: np.ndarray) -> str:
        """:meth:`row` as text."""
        return bytes(self.row(index, xyz)).decode()

    def _format(self, index: int, xyz: np.ndarray) -> str:
        if not np.isfinite(xyz).all():
            xyz = np.where(np.isfinite(xyz).all(axis=1, keepdims=True), xyz, np.nan)
        row = self.template % (index + 1, index / self.rate, *xyz.ravel().tolist())
        return row.replace("nan", "")


@njit(cache=True, nogil=True)
def _fixed(value: float, decimals: int, out: np.ndarray, at: int) -> int:
    """Write ``value`` as ``%.{decimals}f`` does at ``out[at:]``: the end, or -1 when it is
    too near a rounding tie (or too large) to round surely from its double."""
    scaled = abs(value) * 10.0 ** decimals
    if not scaled < 1e15:
        return -1
    whole = np.floor(scaled)
    rest = scaled - whole
    if abs(rest - 0.5) <= 1e-6:
        return -1
    n = np.int64(whole) + (1 if rest > 0.5 else 0)
    if np.signbit(value):
        out[at] = 45  # "-", as printf writes it even for a value that rounds to zero
        at += 1
    unit = np.int64(10) ** decimals
    whole_part, fraction = n // unit, n % unit
    length = 1
    while whole_part >= np.int64(10) ** length:
        length += 1
    for k in range(length):
        out[at + length - 1 - k] = 48 + whole_part % 10
        whole_part //= 10
    at += length
    if decimals > 0:
        out[at] = 46  # "."
        for k in range(decimals):
            out[at + decimals - k] = 48 + fraction % 10
            fraction //= 10
        at += decimals + 1
    return at


@njit(cache=True, nogil=True)
def _row_text(frame: int, time: float, xyz: np.ndarray, decimals: int, out: np.ndarray) -> int:
    """One TRC row into ``out``: its length, or -1 (see :func:`_fixed`)."""
    at = _fixed(float(frame), 0, out, 0)
    out[at] = 9
    at = _fixed(time, 6, out, at + 1)
    if at < 0:
        return -1
    for m in range(xyz.shape[0]):
        finite = (np.isfinite(xyz[m, 0]) and np.isfinite(xyz[m, 1])
                  and np.isfinite(xyz[m, 2]))
        for k in range(3):
            out[at] = 9
            at += 1
            if finite:
                at = _fixed(xyz[m, k], decimals, out, at)
                if at < 0:
                    return -1
    out[at] = 9
    out[at + 1] = 10
    return at + 2


class TRCWriter(PartialFileWriter):
    """Streams frames to a TRC file that OpenSim loads.

    Every :meth:`write` appends the frame's row to ``<path>.partial`` and
    flushes it to the operating system, so a crash of this process keeps
    every frame written (pass ``fsync=True`` to survive a power cut as well,
    at a disk sync per frame). The partial file is itself a TRC whose header
    says ``NumFrames 0``: :func:`read_trc` reads it as it is, and OpenSim once
    it is renamed to end in ``.trc`` (OpenSim ignores NumFrames).

    :meth:`close` writes the header with the true frame count and the rows
    to a temporary file beside ``path``, syncs it and renames it to ``path``
    (replacing a previous file), then removes the partial file.
    :meth:`abort` never creates ``path`` (a file already there is left
    alone); with ``keep_partial`` it keeps the partial file for recovery if
    frames were written, else it removes it. Leaving a ``with`` block by an
    exception keeps it, and so does dropping the writer without either, as a
    crash would.

    ``decimals`` defaults to :data:`DECIMALS` for the unit.

    Names may grow during a take (markers found as they appear): a frame
    whose ``markers.names`` extends the writer's names adds those columns
    from then on; :meth:`close` writes the header with every name and pads
    the earlier rows with empty fields (missing), so every row has
    ``2 + 3 n`` fields. In the partial file, the rows after a growth follow a
    line that names all the markers from then on, as line 4 of the header
    does (:func:`names_line`): :func:`read_trc` reads it, and ``openmocap
    repair`` (:mod:`openmocap.output.repair`) makes the final file from it.
    """

    suffix = ".trc"

    def __init__(
        self,
        path: str | Path,
        names: list[str],
        rate: float,
        units: str = "mm",
        *,
        decimals: int | None = None,
        fsync: bool = False,
    ) -> None:
        super().__init__(path, names, rate, units)
        _check_names(self.names)
        if not (self.rate > 0 and math.isfinite(self.rate)):
            raise ValueError(f"rate must be a positive number of frames per second, got {rate}")
        self.fsync = fsync
        self._decimals = DECIMALS.get(units, 6) if decimals is None else decimals
        self._rows = _Rows(len(self.names), self.rate, self._decimals)
        self._widths: list[list[int]] = [[len(self.names), 0]]  # [markers, rows] runs
        header = trc_header(self.path.name, self.names, self.rate, units, 0).encode()
        self._header_size = len(header)
        try:
            self._file = open(self.partial_path, "wb")
        except OSError as err:
            raise InputError(self.path, write_problem(err)) from None
        try:
            self._file.write(header)
            self._file.flush()
        except BaseException as err:  # an interrupt too: no partial file of nothing
            self.abort()
            if isinstance(err, OSError):
                raise InputError(self.path, write_problem(err)) from None
            raise

    def write(self, markers: Markers3D, filled: np.ndarray | None = None) -> None:
        """Append one frame (TRC has no place for ``filled``: the sidecar lists them)."""
        if markers.names != self.names:
            if markers.names[: len(self.names)] != self.names:
                raise ValueError("markers.names differ from the writer's names")
            self.grow(markers.names)
        self.write_xyz(markers.xyz)

    def grow(self, names: list[str]) -> None:
        """Add the columns ``names[len(self.names):]`` for the frames written from now on."""
        if names[: len(self.names)] != self.names:
            raise ValueError("new names must extend the writer's names")
        _check_names(list(names))
        if self._file is None:
            raise ValueError(f"{self.path}: grow after close or abort")
        try:  # the partial file names its new columns (for openmocap repair)
            self._file.write(names_line(names).encode())
            self._file.flush()
        except OSError as err:
            raise InputError(self.path, write_problem(err)) from None
        self.names = list(names)
        self._rows = _Rows(len(self.names), self.rate, self._decimals)
        self._widths.append([len(self.names), 0])

    def write_xyz(self, xyz: np.ndarray) -> None:
        """Append one frame given as ``(n_markers, 3)`` positions (NaN for missing)."""
        if self._file is None:
            raise ValueError(f"{self.path}: write after close or abort")
        try:
            self._file.write(self._rows.row(self.n_frames, xyz))
            self._file.flush()
            if self.fsync:
                os.fsync(self._file.fileno())
        except OSError as err:
            raise InputError(self.path, write_problem(err)) from None
        self.n_frames += 1
        self._widths[-1][1] += 1

    def close(self) -> None:
        """Publish ``path``; on an error (raised as :class:`InputError` naming ``path``) neither
        ``path`` nor the partial file is left (an interrupt keeps the partial file)."""
        if self._file is None:
            return
        file, self._file = self._file, None
        publish_partial(self.path, self.partial_path, lambda: self._publish(file))

    def _publish(self, file) -> None:
        file.close()
        header = trc_header(self.path.name, self.names, self.rate, self.units, self.n_frames)
        with atomic_output(self.path) as out, open(self.partial_path, "rb") as rows:
            out.write(header.encode())
            rows.seek(self._header_size)
            n = len(self.names)
            for run, (width, count) in enumerate(self._widths):
                if run:
                    rows.readline()  # the names line of a growth
                if width == n:
                    shutil.copyfileobj(rows, out, 1 << 20)
                    break
                pad = b"\t" * (3 * (n - width)) + b"\n"
                for _ in range(count):
                    out.write(rows.readline()[:-1] + pad)


def write_trc(path: str | Path, table: MarkerTable, *, decimals: int | None = None) -> None:
    """Write a whole take at once, atomically (``path`` appears complete or not at all)."""
    path = Path(path)
    names = list(table.names)
    _check_names(names)
    xyz = np.asarray(table.xyz, dtype=np.float64).reshape(-1, len(names), 3)
    rows = _Rows(len(names), float(table.rate),
                 DECIMALS.get(table.units, 6) if decimals is None else decimals)
    text = trc_header(path.name, names, float(table.rate), table.units, len(xyz)) + "".join(
        rows.format(i, frame) for i, frame in enumerate(xyz)
    )
    write_atomic(path, text.encode())


def read_trc(path: str | Path, *, zeros_missing: bool = False) -> MarkerTable:
    """Read a TRC file into a :class:`MarkerTable` (positions in the file's units).

    Tolerates what real files hold: blank fields and ``NaN`` tokens (any case)
    for missing markers, CRLF line endings, trailing tabs and spaces, blank
    lines, short or long rows, header counts (NumFrames, NumMarkers) that are
    wrong, and no final newline. Markers are the names on line 4, and those of
    a later names line (``Frame#``, ``Time``, names: what :class:`TRCWriter`'s
    partial file holds after markers appeared), missing before it; frames are
    the data rows in file order. With ``zeros_missing``, a marker whose three
    coordinates are exactly 0 is missing too (some exporters write that).

    Raises
    ------
    InputError
        Naming the file (and line) when it cannot be read as a TRC file.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except OSError as err:
        raise InputError(path, f"cannot read: {err.strerror}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    if not lines[0].startswith("PathFileType"):
        raise InputError(f"{path}:1", "not a TRC file: line 1 does not start with PathFileType")
    if len(lines) < 5:
        raise InputError(f"{path}:{len(lines)}", "the header ends early: a TRC header has 5 lines")
    header = dict(zip((k.strip() for k in lines[1].split("\t")),
                      (v.strip() for v in lines[2].split("\t")), strict=False))
    fields = lines[3].split("\t")
    if fields[0].strip() != "Frame#":
        raise InputError(f"{path}:4", "expected the marker names line, starting with Frame#")
    names = [name.strip() for name in fields[2:] if name.strip()]
    n_values = 3 * len(names)

    # Line 5 holds X1 Y1 Z1 ...; a file without it starts its data there.
    first = lines[4].split("\t", 1)[0].strip()
    start = 4 if first and _parses(first) else 5
    values, times, grew = [], [], False
    for number, line in enumerate(lines[start:], start=start + 1):
        if not line.strip():
            continue
        tokens = line.split("\t")
        if tokens[0].strip() == "Frame#":  # a partial file's names line: markers from here on
            grown = [name.strip() for name in tokens[2:] if name.strip()]
            if grown[:len(names)] != names:
                raise InputError(f"{path}:{number}", "these names do not extend the earlier ones")
            names, n_values, grew = grown, 3 * len(grown), True
            continue
        times.append(_number(tokens[1]) if len(tokens) > 1 else math.nan)
        coords = tokens[2 : 2 + n_values]
        coords += [""] * (n_values - len(coords))
        try:
            values.append([float(t) if t.strip() else math.nan for t in coords])
        except ValueError:
            bad = next(t for t in coords if t.strip() and not _parses(t))
            raise InputError(f"{path}:{number}", f"not a number: {bad.strip()!r}") from None
    if grew:  # rows before a growth are shorter
        xyz = np.full((len(values), n_values), np.nan)
        for row, coords in enumerate(values):
            xyz[row, :len(coords)] = coords
    else:
        xyz = np.array(values, dtype=np.float64)
    xyz = xyz.reshape(len(values), len(names), 3)
    if zeros_missing:
        xyz[(xyz == 0).all(axis=2)] = np.nan
    return MarkerTable(names, xyz, _rate(path, header, times), header.get("Units") or "mm")


def _parses(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _number(token: str) -> float:
    """``float(token)``, NaN if it is blank or not a number."""
    try:
        return float(token)
    except ValueError:
        return math.nan


def _rate(path: Path, header: dict[str, str], times: list[float]) -> float:
    """DataRate, else CameraRate, else the rate of the Time column."""
    for key in ("DataRate", "CameraRate"):
        try:
            rate = float(header.get(key, ""))
        except ValueError:
            continue
        if rate > 0 and math.isfinite(rate):
            return rate
    times_s = np.asarray(times, dtype=np.float64)
    times_s[~np.isfinite(times_s)] = np.nan  # inf - inf would warn
    steps = np.diff(times_s)
    steps = steps[np.isfinite(steps) & (steps > 0)]
    if len(steps) == 0:
        raise InputError(f"{path}:3", "no valid DataRate, and no Time column to infer it from")
    rate = 1.0 / float(np.median(steps))
    if not math.isfinite(rate):
        raise InputError(f"{path}:3", "no valid DataRate, and the Time column's steps are too "
                         "small to give one")
    return rate
