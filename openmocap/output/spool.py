"""A partial file of marker samples, for writers whose format is written at the end.

C3D and BVH files cannot be appended to frame by frame (their headers hold
the frame count, BVH needs every frame to fit the bones), so their writers
stream each frame's samples to ``<final>.partial`` in this raw format, and
build the real file from it on ``close()``. The partial file survives a
crash: :func:`read_spool` reads every complete frame in it.

Layout: one line ``OPENMOCAP-SPOOL 2 <json>\\n`` (names, rate, units), then
blocks: ``F`` and one little-endian record per frame (:func:`record_dtype`, for
the names known then), or, when markers appear during the take (their names
extend the previous ones), ``N``, a uint32 byte count and the JSON list of
all the names from then on.
"""

from __future__ import annotations

import json
import math
import os
from abc import abstractmethod
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from openmocap.errors import InputError
from openmocap.output.atomic import write_problem
from openmocap.output.base import MarkerWriter, camera_use, publish_partial
from openmocap.types import Markers3D, MarkerTable

MAGIC = b"OPENMOCAP-SPOOL 2 "
MASK_BITS = 64
"""Cameras whose use is kept per sample (the count is kept for any number)."""


def open_unbuffered(path: Path):  # -> io.FileIO
    """``path`` opened for writing without a buffer: every write reaches the OS, and closing
    after a failed write (a full disk) cannot fail again on data left in a buffer."""
    return open(path, "wb", buffering=0)


def write_all(file, data: bytes) -> None:
    """Write every byte of ``data`` to an unbuffered file (retrying short writes)."""
    view = memoryview(data)
    while view:
        view = view[file.write(view):]


def record_dtype(n_markers: int) -> np.dtype:
    """One frame: ``xyz`` (m, 3) f8, ``residual`` (m,) f8 px, ``n_cameras`` (m,) u2,
    ``mask`` (m,) u8 (bit k: camera k was used), ``filled`` (m,) bool."""
    m = int(n_markers)
    return np.dtype([
        ("xyz", "<f8", (m, 3)), ("residual", "<f8", (m,)), ("n_cameras", "<u2", (m,)),
        ("mask", "<u8", (m,)), ("filled", "?", (m,)),
    ])


@dataclass
class Samples:
    """A take's marker samples with their quality, as writers of every format take them.

    Attributes
    ----------
    table : MarkerTable
        Names, ``xyz`` (F, M, 3) float64 (NaN where missing), rate, units.
    residual : (F, M) float64
        RMS reprojection error, px; NaN where missing or unknown.
    n_cameras : (F, M) int64
        Cameras each sample was triangulated from (0 where missing or filled).
    mask : (F, M) uint64 or None
        Bit k set when camera k (of the first 64) was used; None when only
        the counts are known.
    filled : (F, M) bool
        Samples made by gap filling rather than measured.
    """

    table: MarkerTable
    residual: np.ndarray
    n_cameras: np.ndarray
    mask: np.ndarray | None
    filled: np.ndarray

    @property
    def missing(self) -> np.ndarray:
        """(F, M) bool: samples without a position."""
        return ~np.isfinite(self.table.xyz).all(axis=-1)


def samples_of(
    table: MarkerTable,
    residual: np.ndarray | None = None,
    cameras: np.ndarray | None = None,
    filled: np.ndarray | None = None,
) -> Samples:
    """Check and complete the arrays of a whole-take write.

    ``residual`` (F, M) px (default unknown, NaN); ``cameras`` either (F, M)
    counts or (F, M, C) bool use per camera (default 0); ``filled`` (F, M)
    bool (default none). Missing samples get NaN residual and 0 cameras.
    """
    xyz = np.asarray(table.xyz, dtype=np.float64)
    n_markers = len(table.names)
    if xyz.ndim != 3 or xyz.shape[1:] != (n_markers, 3):
        raise ValueError(f"table.xyz must have shape (F, {n_markers}, 3), got {xyz.shape}")
    shape = xyz.shape[:2]
    missing = ~np.isfinite(xyz).all(axis=-1)

    def check(name: str, value: np.ndarray | None, default: object, dtype: type) -> np.ndarray:
        if value is None:
            return np.full(shape, default, dtype=dtype)
        value = np.asarray(value)
        if value.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {value.shape}")
        return value.astype(dtype)

    residual = check("residual", residual, np.nan, np.float64)
    filled = check("filled", filled, False, bool) & ~missing
    mask = None
    if cameras is not None and np.ndim(cameras) == 3:
        used = np.asarray(cameras, dtype=bool)
        if used.shape[:2] != shape:
            raise ValueError(f"cameras must have shape {shape} or {shape} + (C,), got {used.shape}")
        counts = used.sum(axis=-1)
        mask = pack_mask(used)
    else:
        counts = check("cameras", cameras, 0, np.int64)
    counts = np.where(missing | filled, 0, counts).astype(np.int64)
    residual = np.where(missing, np.nan, residual)
    if mask is not None:
        mask = np.where(missing | filled, np.uint64(0), mask)
    table = MarkerTable(list(table.names), xyz, float(table.rate), table.units)
    return Samples(table, residual, counts, mask, filled)


def pack_mask(used: np.ndarray) -> np.ndarray:
    """(..., C) bool camera use -> (...) uint64 with bit k set for camera k (k < 64)."""
    used = np.asarray(used, dtype=bool)[..., :MASK_BITS]
    bits = np.left_shift(np.uint64(1), np.arange(used.shape[-1], dtype=np.uint64))
    return np.bitwise_or.reduce(np.where(used, bits, np.uint64(0)), axis=-1).astype(np.uint64)


class FrameSpool:
    """Appends frames to a spool file; each :meth:`append` reaches the OS before it returns."""

    def __init__(self, path: str | Path, names: list[str], rate: float, units: str,
                 *, fsync: bool = False) -> None:
        self.path = Path(path)
        self.names = list(names)
        self.dtype = record_dtype(len(names))
        self.n_frames = 0
        self.fsync = fsync
        header = MAGIC + json.dumps({"names": list(names), "rate": rate, "units": units},
                                    ensure_ascii=True).encode() + b"\n"
        self._file = open_unbuffered(self.path)
        try:
            write_all(self._file, header)
        except BaseException:  # an interrupt too: no spool of nothing
            self._file.close()
            self.path.unlink(missing_ok=True)
            raise

    def append(self, xyz: np.ndarray, residual: np.ndarray, n_cameras: np.ndarray,
               mask: np.ndarray, filled: np.ndarray) -> None:
        """One frame: arrays as in :func:`record_dtype`."""
        record = np.zeros((), dtype=self.dtype)
        record["xyz"] = xyz
        record["residual"] = residual
        record["n_cameras"] = np.clip(n_cameras, 0, 65535)
        record["mask"] = mask
        record["filled"] = filled
        write_all(self._file, b"F" + record.tobytes())
        if self.fsync:
            os.fsync(self._file.fileno())
        self.n_frames += 1

    def grow(self, names: list[str]) -> None:
        """Frames appended from now on hold ``names`` (which extend the current names)."""
        payload = json.dumps(list(names), ensure_ascii=True).encode()
        write_all(self._file, b"N" + len(payload).to_bytes(4, "little") + payload)
        self.names = list(names)
        self.dtype = record_dtype(len(names))

    def close(self) -> None:
        if self._file is not None and not self._file.closed:
            self._file.close()

    def __del__(self) -> None:
        file = getattr(self, "_file", None)
        if file is not None:
            file.close()


def read_spool(path: str | Path) -> Samples:
    """Every complete frame of a spool file (a crash may have cut the last one)."""
    return read_spool_torn(path)[0]


def read_spool_torn(path: str | Path) -> tuple[Samples, int]:
    """:func:`read_spool` and the bytes after its last complete block (a block a crash cut)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise InputError(path, f"cannot read: {err.strerror}") from None
    end = raw.find(b"\n")
    if not raw.startswith(MAGIC) or end < 0:
        raise InputError(path, "not an OpenMoCap partial file")
    try:
        meta = json.loads(raw[len(MAGIC):end])
        names, rate, units = list(meta["names"]), float(meta["rate"]), str(meta["units"])
    except (ValueError, KeyError, TypeError) as err:
        raise InputError(path, f"bad partial-file header: {err}") from None
    runs = []  # (number of markers, records) per run of frames with the same names
    pos = end + 1
    while pos < len(raw):
        tag = raw[pos:pos + 1]
        if tag == b"N":
            size = int.from_bytes(raw[pos + 1:pos + 5], "little")
            if pos + 5 + size > len(raw):
                break
            try:
                grown = [str(n) for n in json.loads(raw[pos + 5:pos + 5 + size])]
            except ValueError as err:
                raise InputError(path, f"bad names block at byte {pos}: {err}") from None
            if grown[:len(names)] != names:
                raise InputError(path, f"names at byte {pos} do not extend the earlier ones")
            names = grown
            pos += 5 + size
        elif tag == b"F":
            block = np.dtype([("tag", "S1"), ("record", record_dtype(len(names)))])
            view = np.frombuffer(raw, dtype=block, count=(len(raw) - pos) // block.itemsize,
                                 offset=pos)
            others = np.flatnonzero(view["tag"] != b"F")
            count = int(others[0]) if len(others) else len(view)
            if count == 0:
                break  # a frame cut short by a crash
            runs.append((len(names), view["record"][:count]))
            pos += count * block.itemsize
        else:
            raise InputError(path, f"bad block at byte {pos}")
    return _assemble(names, rate, units, runs), len(raw) - pos


def _assemble(names: list[str], rate: float, units: str,
              runs: list[tuple[int, np.ndarray]]) -> Samples:
    """The runs of records as one take; markers that appeared later are missing before."""
    n_frames, m = sum(len(r) for _, r in runs), len(names)
    xyz = np.full((n_frames, m, 3), np.nan)
    residual = np.full((n_frames, m), np.nan)
    n_cameras = np.zeros((n_frames, m), dtype=np.int64)
    mask = np.zeros((n_frames, m), dtype=np.uint64)
    filled = np.zeros((n_frames, m), dtype=bool)
    start = 0
    for width, records in runs:
        rows = slice(start, start + len(records))
        count = len(records)  # explicit: a run without markers has empty records
        xyz[rows, :width] = records["xyz"].reshape(count, width, 3)
        residual[rows, :width] = records["residual"].reshape(count, width)
        n_cameras[rows, :width] = records["n_cameras"].reshape(count, width)
        mask[rows, :width] = records["mask"].reshape(count, width)
        filled[rows, :width] = records["filled"].reshape(count, width)
        start += len(records)
    return Samples(MarkerTable(list(names), xyz, rate, units), residual, n_cameras, mask, filled)


class SpooledWriter(MarkerWriter):
    """A writer that spools frames to ``<path>.partial`` and builds its file on :meth:`close`.

    Subclasses implement :meth:`publish`, writing ``self.path`` atomically
    from the spooled :class:`Samples`. :meth:`abort` never creates ``path``;
    with ``keep_partial`` it keeps the partial file (if it holds frames) for
    :func:`read_spool`.
    """

    def __init__(self, path: str | Path, names: list[str], rate: float, units: str = "mm",
                 *, fsync: bool = False) -> None:
        super().__init__(path, names, rate, units)
        for name in self.names:
            if not name.strip():
                raise ValueError("marker names must not be empty")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"marker names repeat: {self.names}")
        if not (self.rate > 0 and math.isfinite(self.rate)):
            raise ValueError(f"rate must be a positive number of frames per second, got {rate}")
        self.partial_path = self.path.with_name(self.path.name + ".partial")
        try:
            self._spool: FrameSpool | None = FrameSpool(
                self.partial_path, self.names, self.rate, units, fsync=fsync)
        except OSError as err:
            raise InputError(self.path, write_problem(err)) from None

    @property
    def n_frames(self) -> int:
        return 0 if self._spool is None else self._spool.n_frames

    def write(self, markers: Markers3D, filled: np.ndarray | None = None) -> None:
        """Append one frame; ``filled`` (m,) bool marks gap-filled samples.

        ``markers.names`` may extend the writer's names (markers found during
        the take): those markers are missing in the frames before.
        """
        if self._spool is None:
            raise ValueError(f"{self.path}: write after close or abort")
        if markers.names != self.names:
            self.grow(markers.names)
        m = len(self.names)
        xyz = np.asarray(markers.xyz, dtype=np.float64).reshape(m, 3)
        missing = ~np.isfinite(xyz).all(axis=1)
        filled = np.zeros(m, bool) if filled is None else np.asarray(filled, bool).reshape(m)
        filled = filled & ~missing
        cameras = camera_use(markers.cameras, m)
        gone = missing | filled
        try:
            self._spool.append(
                np.where(missing[:, None], np.nan, xyz),
                np.where(missing, np.nan, np.asarray(markers.residual, dtype=np.float64)),
                np.where(gone, 0, cameras.sum(axis=1)),
                np.where(gone, np.uint64(0), pack_mask(cameras)),
                filled,
            )
        except OSError as err:
            raise InputError(self.path, write_problem(err)) from None

    def grow(self, names: list[str]) -> None:
        """Add the markers ``names[len(self.names):]`` for the frames written from now on."""
        if self._spool is None:
            raise ValueError(f"{self.path}: write after close or abort")
        names = list(names)
        if names[:len(self.names)] != self.names:
            raise ValueError("markers.names differ from the writer's names")
        if any(not n.strip() for n in names) or len(set(names)) != len(names):
            raise ValueError(f"marker names must be non-empty and distinct: {names}")
        try:
            self._spool.grow(names)
        except OSError as err:
            raise InputError(self.path, write_problem(err)) from None
        self.names = names

    @abstractmethod
    def publish(self, samples: Samples) -> None:
        """Write ``self.path`` atomically from the spooled samples."""

    def close(self) -> None:
        if self._spool is None:
            return
        self._spool.close()
        self._spool = None
        publish_partial(self.path, self.partial_path,
                        lambda: self.publish(read_spool(self.partial_path)))

    def abort(self, keep_partial: bool = False) -> None:
        if self._spool is None:
            return
        n_frames = self._spool.n_frames
        self._spool.close()
        self._spool = None
        if n_frames == 0 or not keep_partial:
            self.partial_path.unlink(missing_ok=True)
