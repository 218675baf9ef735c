"""Sparse frames: each frame kept as the runs of pixels at or above a floor (SPARSE-FRAMES.md).

An IR mocap frame is nearly all black. A :class:`SparseFrame` holds only the horizontal runs
of pixels whose value is at least the take's *floor*, with their values; detection at any
threshold >= ``floor - 1`` gives exactly what it gives on the whole image, and works on the
runs without painting it (:func:`openmocap.tracking.threshold.detect_sparse`).

A camera's sparse frames are stored in one ``camN.runs`` file: a header, then chunks of
frames, each compressed with zstd and checksummed (CRC-32), so that any frame is read by
seeking to its chunk, and a chunk torn by a crash loses only itself. The layout is documented,
with a reader of a few lines of numpy, in ``SPARSE-FRAMES.md`` beside the README.
"""

from __future__ import annotations

import bisect
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
import zstandard
from numba import njit

from openmocap.errors import InputError
from openmocap.types import Frame

SUFFIX = ".runs"
"""A camera's sparse frames: ``take/camN.runs``."""
MAGIC = b"OMCRUNS1"
CHUNK_MAGIC = b"CHNK"
FILE_HEADER = struct.Struct("<8sHHB3x")
"""magic, width, height, floor (pixels >= floor are kept), 3 reserved bytes."""
CHUNK_HEADER = struct.Struct("<4sB3xIIIIII")
"""magic, codec, 3 reserved, first frame, last frame, frames, stored bytes, raw bytes, CRC-32
of the stored bytes."""
FRAME_ENTRY = np.dtype([("frame", "<u4"), ("runs", "<u4")])
RUN = np.dtype([("row", "<u2"), ("start", "<u2"), ("stop", "<u2")])
CODEC_NONE, CODEC_ZSTD = 0, 1
ZSTD_LEVEL = 1
"""zstd level 1: ``benchmarks/bench_sparse.py`` measured it against lz4 and higher levels
on rendered takes (see the module's docstring there)."""
CHUNK_FRAMES = 50
"""Frames per chunk: what a crash can lose (0.5 s at 100 Hz) and what a seek decodes."""
MAX_SIDE = 65535
"""Rows and columns are stored as 16-bit numbers."""


@njit(cache=True, nogil=True)
def _gather(image, runs):  # pragma: no cover - compiled
    """The values of ``image`` over ``runs`` (n, 3) ``[row, start, stop)``, concatenated."""
    total = 0
    for i in range(len(runs)):
        total += runs[i, 2] - runs[i, 1]
    out = np.empty(total, np.uint8)
    k = 0
    for i in range(len(runs)):
        line = image[runs[i, 0]]
        for x in range(runs[i, 1], runs[i, 2]):
            out[k] = line[x]
            k += 1
    return out


class SparseFrame(Frame):
    """A frame held as runs of pixels >= ``floor`` and their values.

    ``runs`` is ``(n, 3)`` int32 ``[row, x_start, x_end)`` in raster order, ``values``
    ``(p,)`` uint8 the pixels of the runs one after the other, ``size`` ``(width, height)``.
    :attr:`image` is painted from them (0 under the floor) the first time something asks
    for it; detection (:func:`~openmocap.tracking.threshold.detect_sparse`) never does.
    """

    def __init__(self, camera: str, index: int, timestamp: float, runs: np.ndarray,
                 values: np.ndarray, size: tuple[int, int], floor: int) -> None:
        for name, value in (("camera", camera), ("index", index), ("timestamp", timestamp),
                            ("runs", runs), ("values", values), ("size", tuple(size)),
                            ("floor", int(floor)), ("_image", None)):
            object.__setattr__(self, name, value)

    @classmethod
    def from_image(cls, camera: str, index: int, timestamp: float, image: np.ndarray,
                   floor: int) -> SparseFrame:
        """The runs of ``image`` (h, w) uint8 at or above ``floor`` (1-255)."""
        from openmocap.tracking.threshold import find_runs

        image = np.ascontiguousarray(image, np.uint8)
        runs = find_runs(image, floor - 1)
        return cls(camera, index, timestamp, runs, _gather(image, runs),
                   (image.shape[1], image.shape[0]), floor)

    @property
    def image(self) -> np.ndarray:  # type: ignore[override]
        if self._image is None:
            image = paint(self.runs, self.values, self.size)
            image.flags.writeable = False
            object.__setattr__(self, "_image", image)
        return self._image

    def __repr__(self) -> str:
        return (f"SparseFrame(camera={self.camera!r}, index={self.index}, "
                f"runs={len(self.runs)}, floor={self.floor})")


def runs_of(frame: Frame, floor: int) -> tuple[np.ndarray, np.ndarray]:
    """``frame``'s runs (n, 3) and values (p,) at ``floor``: a sparse frame's own when it
    holds them (its floor at least ``floor``), a V100 stripe frame's runs at its paint
    value, else found in its image."""
    if isinstance(frame, SparseFrame) and frame.floor >= floor:
        return frame.runs, frame.values
    if hasattr(frame, "paint_value"):  # a V100's StripeFrame: runs without values
        runs = np.asarray(frame.runs)
        return runs, np.full(int((runs[:, 2] - runs[:, 1]).sum()), frame.paint_value, np.uint8)
    sparse = SparseFrame.from_image(frame.camera, frame.index, 0.0, np.asarray(frame.image),
                                    floor)
    return sparse.runs, sparse.values


def paint(runs: np.ndarray, values: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The (h, w) uint8 image of ``runs`` with ``values`` (0 elsewhere)."""
    w, h = size
    image = np.zeros(h * w, np.uint8)
    if len(runs):
        runs = np.asarray(runs, np.int64)
        length = runs[:, 2] - runs[:, 1]
        first = np.cumsum(length) - length
        start = runs[:, 0] * w + runs[:, 1]
        image[np.repeat(start - first, length) + np.arange(int(length.sum()))] = values
    return image.reshape(h, w)


def check_floor(floor: int, where: str = "--floor") -> int:
    """``floor`` if it is 1-255 (0 would keep every pixel: a whole frame)."""
    if isinstance(floor, bool) or not isinstance(floor, int | np.integer) or not 1 <= floor <= 255:
        raise InputError(where, f"must be 1-255, got {floor!r}")
    return int(floor)


def default_floor(threshold: int) -> int:
    """The floor a capture keeps by default: half the detection threshold (at least 1), so
    that the take can be reprocessed exactly at a threshold down to half the one used live."""
    return max(1, int(threshold) // 2)


class SparseWriter:
    """Appends one camera's frames to a ``camN.runs`` file, a chunk at a time.

    Frames must come in increasing order of their number; a number never added is a frame
    the camera did not deliver. Each chunk is written and flushed whole, so what a crash
    leaves is every chunk before the torn one. Not thread-safe: one writer thread per
    camera.
    """

    def __init__(self, path: str | Path, size: tuple[int, int], floor: int,
                 chunk_frames: int = CHUNK_FRAMES, level: int = ZSTD_LEVEL) -> None:
        w, h = (int(v) for v in size)
        if not (0 < w <= MAX_SIDE and 0 < h <= MAX_SIDE):
            raise InputError(path, f"frames of {w}x{h} px cannot be stored as runs")
        self.path = Path(path)
        self.size = (w, h)
        self.floor = check_floor(floor)
        self.chunk_frames = int(chunk_frames)
        self.bytes_written = 0
        self._compressor = zstandard.ZstdCompressor(level=level)
        self._file: BinaryIO = open(self.path, "xb")  # noqa: SIM115 - closed in close()
        self._write(FILE_HEADER.pack(MAGIC, w, h, self.floor))
        self._file.flush()
        self._frames: list[int] = []
        self._runs: list[np.ndarray] = []
        self._values: list[np.ndarray] = []
        self._last = -1

    def _write(self, data: bytes) -> None:
        self._file.write(data)
        self.bytes_written += len(data)

    def add(self, index: int, runs: np.ndarray, values: np.ndarray) -> None:
        """Frame ``index``: ``runs`` (n, 3) ``[row, start, stop)``, ``values`` (p,) uint8."""
        if index <= self._last:
            raise ValueError(f"{self.path.name}: frame {index} after frame {self._last}")
        self._last = index
        self._frames.append(index)
        self._runs.append(np.asarray(runs))
        self._values.append(np.asarray(values, np.uint8))
        if len(self._frames) >= self.chunk_frames:
            self.flush()

    def add_frame(self, frame: SparseFrame) -> None:
        """A :class:`SparseFrame` of this camera's size and floor."""
        if frame.size != self.size or frame.floor > self.floor:
            raise ValueError(f"{self.path.name}: a {frame.size} frame at floor {frame.floor} "
                             f"in a {self.size} store at floor {self.floor}")
        self.add(frame.index, frame.runs, frame.values)

    def flush(self) -> None:
        """Write the frames added since the last chunk as one chunk."""
        if not self._frames:
            return
        entries = np.empty(len(self._frames), FRAME_ENTRY)
        entries["frame"] = self._frames
        entries["runs"] = [len(r) for r in self._runs]
        runs = np.concatenate(self._runs) if entries["runs"].sum() else np.zeros((0, 3))
        packed = np.empty(len(runs), RUN)
        if len(runs):
            packed["row"], packed["start"], packed["stop"] = np.asarray(runs).T
        raw = entries.tobytes() + packed.tobytes() + np.concatenate(self._values).tobytes()
        stored = self._compressor.compress(raw)
        self._write(CHUNK_HEADER.pack(CHUNK_MAGIC, CODEC_ZSTD, self._frames[0], self._frames[-1],
                                      len(self._frames), len(stored), len(raw),
                                      zlib.crc32(stored)) + stored)
        self._file.flush()
        self._frames, self._runs, self._values = [], [], []

    def close(self) -> None:
        if not self._file.closed:
            self.flush()
            self._file.close()


@dataclass(frozen=True)
class _Chunk:
    offset: int  # of the stored bytes
    first: int
    last: int
    frames: int
    stored: int
    raw: int
    crc: int


class SparseReader:
    """A ``camN.runs`` file: its size, floor and frames, read a chunk at a time.

    Opening reads only the chunk headers. A last chunk cut short or failing its checksum
    (a crash while it was written) is left out and said in :attr:`torn`; a corrupt chunk
    elsewhere raises :class:`InputError` when it is read.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._file: BinaryIO = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        except OSError as err:
            raise InputError(self.path, f"cannot read: {err.strerror or err}") from None
        head = self._file.read(FILE_HEADER.size)
        if len(head) < FILE_HEADER.size or head[:8] != MAGIC:
            self.close()
            raise InputError(self.path, "not a sparse frame file (SPARSE-FRAMES.md)")
        _, w, h, floor = FILE_HEADER.unpack(head)
        self.size = (w, h)
        self.floor = floor
        self.torn: str | None = None
        self._chunks: list[_Chunk] = []
        self._scan()
        self._firsts = [c.first for c in self._chunks]
        self._cached: tuple[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] | None
        self._cached = None

    def _scan(self) -> None:
        end = self._file.seek(0, 2)
        offset = FILE_HEADER.size
        last = -1
        while offset < end:
            self._file.seek(offset)
            head = self._file.read(CHUNK_HEADER.size)
            if len(head) < CHUNK_HEADER.size:
                self.torn = f"a chunk header cut short at byte {offset}"
                return
            magic, codec, first, last_frame, frames, stored, raw, crc = CHUNK_HEADER.unpack(head)
            chunk = _Chunk(offset + CHUNK_HEADER.size, first, last_frame, frames, stored, raw,
                           crc)
            if (magic != CHUNK_MAGIC or codec != CODEC_ZSTD or first <= last
                    or last_frame < first or frames < 1 or frames > last_frame - first + 1):
                raise InputError(self.path, f"corrupt chunk header at byte {offset}")
            if chunk.offset + stored > end:
                self.torn = f"the chunk of frames {first}-{last_frame} cut short"
                return
            offset = chunk.offset + stored
            if offset == end:  # the last chunk: a crash may have torn it
                self._file.seek(chunk.offset)
                if zlib.crc32(self._file.read(stored)) != crc:
                    self.torn = f"the chunk of frames {first}-{last_frame} fails its checksum"
                    return
            self._chunks.append(chunk)
            last = last_frame

    @property
    def n_frames(self) -> int:
        """One more than the last frame's number (0 for an empty file)."""
        return self._chunks[-1].last + 1 if self._chunks else 0

    @property
    def missing(self) -> int:
        """Frames before :attr:`n_frames` that the file does not hold (not delivered)."""
        return self.n_frames - sum(c.frames for c in self._chunks)

    def missing_frames(self, limit: int = 5) -> list[int]:
        """The numbers of the first ``limit`` missing frames."""
        found: list[int] = []
        expected = 0
        for k, chunk in enumerate(self._chunks):
            if chunk.first > expected or chunk.frames < chunk.last - chunk.first + 1:
                numbers = self._decoded(k)[0]
                gaps = np.setdiff1d(np.arange(expected, chunk.last + 1), numbers)
                found += gaps[: limit - len(found)].tolist()
                if len(found) >= limit:
                    break
            expected = chunk.last + 1
        return found

    def _decoded(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Chunk ``k``: frame numbers, run offsets (frames + 1), runs (n, 3), value offsets
        (runs + 1) and the values are found from it."""
        if self._cached is not None and self._cached[0] == k:
            return self._cached[1]
        chunk = self._chunks[k]
        self._file.seek(chunk.offset)
        stored = self._file.read(chunk.stored)
        where = f"frames {chunk.first}-{chunk.last}"
        if len(stored) != chunk.stored or zlib.crc32(stored) != chunk.crc:
            raise InputError(self.path, f"the chunk of {where} is corrupt (checksum)")
        try:
            raw = zstandard.ZstdDecompressor().decompress(stored, max_output_size=chunk.raw)
        except zstandard.ZstdError as err:
            raise InputError(self.path, f"the chunk of {where} is corrupt: {err}") from None
        entries = np.frombuffer(raw, FRAME_ENTRY, chunk.frames)
        n_runs = int(entries["runs"].sum())
        runs = np.frombuffer(raw, RUN, n_runs, offset=entries.nbytes)
        runs = np.stack([runs["row"], runs["start"], runs["stop"]], axis=1).astype(np.int32)
        values = np.frombuffer(raw, np.uint8, offset=entries.nbytes + n_runs * RUN.itemsize)
        run_at = np.concatenate([[0], np.cumsum(entries["runs"], dtype=np.int64)])
        value_at = np.concatenate([[0], np.cumsum(runs[:, 2] - runs[:, 1], dtype=np.int64)])
        if len(values) != value_at[-1]:
            raise InputError(self.path, f"the chunk of {where} is corrupt (its lengths)")
        decoded = (entries["frame"].astype(np.int64), run_at, runs, value_at, values)
        self._cached = (k, decoded)  # type: ignore[assignment]
        return decoded  # type: ignore[return-value]

    def read(self, index: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Frame ``index``'s runs (n, 3) int32 and values (p,) uint8; None when the camera
        did not deliver it."""
        k = bisect.bisect_right(self._firsts, index) - 1
        if k < 0 or index > self._chunks[k].last:
            return None
        numbers, run_at, runs, value_at, values = self._decoded(k)  # type: ignore[misc]
        j = int(np.searchsorted(numbers, index))
        if j == len(numbers) or numbers[j] != index:
            return None
        a, b = run_at[j], run_at[j + 1]
        return runs[a:b], values[value_at[a]:value_at[b]]

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> SparseReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
