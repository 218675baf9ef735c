"""Recording a take from live cameras (SPEC section 1), off the capture threads.

Two pieces:

- :class:`TakeRecorder` writes frames into the take folder: sparse frames
  (``camN.runs``, SPARSE-FRAMES.md), PNG folders (``camN/frame_000000.png`` ...)
  or FFV1 videos (``camN.mkv``), and
  ``take.toml``. :meth:`TakeRecorder.submit` never blocks: frames wait in a
  queue bounded in bytes (large: a gigabyte by default) that writer threads
  drain. If the disk cannot keep up and the queue fills, the frame is not
  lost silently: a black frame takes its place (so every camera's frame ``i``
  stays the same instant), it is counted and reported, and a warning goes
  out as soon as the queue passes half full.
- :class:`LiveCapture` runs the cameras: one thread per camera grabs and
  hands frames to a :class:`~openmocap.cameras.sync.FrameSync`; a dispatcher
  thread takes the synchronised groups to the recorder and, optionally, to
  the live pipeline (:attr:`LiveCapture.feeds`, cameras that a
  :class:`~openmocap.core.Core` runs on). A camera that fails mid-capture
  (unplugged) is logged and left out; the others go on, and its folder
  simply ends at its last frame, so the take stays valid.
"""

from __future__ import annotations

import logging
import math
import shutil
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import tomli_w

from openmocap.cameras.base import Camera
from openmocap.cameras.sparse import SparseFrame, SparseWriter, check_floor, runs_of
from openmocap.cameras.sync import FrameSync, Group, SyncReport
from openmocap.controllers import begin_live, end_live
from openmocap.errors import InputError
from openmocap.output.atomic import write_atomic
from openmocap.output.base import MarkerSink, MarkerWriter
from openmocap.take import SPARSE_SUFFIX
from openmocap.types import Frame, Markers3D

log = logging.getLogger(__name__)

FORMATS = ("sparse", "png", "ffv1")
FRAME_BACKLOG_S = 2.0
"""Seconds of whole frames the live pipeline may fall behind before groups are skipped."""
SPARSE_BACKLOG_S = 10.0
"""The same for sparse frames (:class:`LiveCapture`): ~6 kB a camera-frame of the
synthetic rig (its clutter included), so 8 cameras' 10 s hold ~50 MB."""
DEFAULT_BUFFER_BYTES = 1 << 30
FRAME_NAME = "frame_{:06d}.png"
SUMMARY_FILE = "capture.toml"
LATENCY_MAX_S = 10.0
"""Longest latency :class:`LatencyStats` tells apart, s."""

EventCallback = Callable[[str], None]


def check_take_folder(path: str | Path) -> Path:
    """The take folder to record into: it must not exist, or be an empty folder."""
    path = Path(path)
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise InputError(path, "already exists and is not empty")
    if not path.parent.is_dir():
        raise InputError(path, "its parent folder does not exist")
    return path


@dataclass
class CameraRecord:
    """What was written for one camera."""

    name: str
    size: tuple[int, int]
    written: int = 0
    """Frames on disk, black ones included."""
    camera_drops: int = 0
    """Black frames standing for frames the camera did not deliver."""
    writer_drops: int = 0
    """Black frames standing for frames the disk could not take in time."""
    lost: str | None = None
    """Why the camera left mid-capture, if it did."""


@dataclass
class RecordingSummary:
    path: Path
    rate: float
    fmt: str
    cameras: list[CameraRecord]
    seconds: float = 0.0
    max_lag: float = 0.0
    """Longest time a frame waited between :meth:`TakeRecorder.submit` and the disk, s."""
    mean_lag: float = 0.0
    max_queued_frames: int = 0
    max_queued_bytes: int = 0
    drain_seconds: float = 0.0
    """How long :meth:`TakeRecorder.close` waited for the queue to empty."""
    failed: str | None = None

    @property
    def n_frames(self) -> int:
        """The take's length: its shortest camera (SPEC section 1)."""
        kept = [c.written for c in self.cameras if c.written]
        return min(kept) if kept else 0

    @property
    def frames_written(self) -> int:
        return sum(c.written for c in self.cameras)

    @property
    def writer_drops(self) -> int:
        return sum(c.writer_drops for c in self.cameras)

    @property
    def camera_drops(self) -> int:
        return sum(c.camera_drops for c in self.cameras)


def _png_params(level: int) -> list[int]:
    if not 0 <= level <= 9:
        raise InputError("--png-compression", f"must be 0-9, got {level}")
    params = [cv2.IMWRITE_PNG_COMPRESSION, level]
    if level == 0:
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
    return params


@dataclass
class _Item:
    camera: str
    index: int
    frame: Frame | None  # None: write a black frame
    submitted: float
    nbytes: int


class _Writer(threading.Thread):
    """Writes the frames of some cameras, in order, from its own queue."""

    def __init__(self, recorder: TakeRecorder, number: int) -> None:
        super().__init__(name=f"take-writer-{number}", daemon=True)
        self.recorder = recorder
        self.queue: deque[_Item] = deque()
        self.cond = threading.Condition()
        self.closing = False

    def put(self, item: _Item) -> None:
        with self.cond:
            self.queue.append(item)
            self.cond.notify()

    def finish(self) -> None:
        with self.cond:
            self.closing = True
            self.cond.notify()

    def run(self) -> None:
        while True:
            with self.cond:
                while not self.queue and not self.closing:
                    self.cond.wait()
                if not self.queue:
                    return
                item = self.queue.popleft()
            self.recorder._write(item)


class TakeRecorder:
    """Writes a take from frames handed over by a capture, off the capture's threads.

    Parameters
    ----------
    path : the take folder; it must not exist or be empty (:func:`check_take_folder`).
    cameras : ``{name: (width, height)}`` in take order.
    rate : frames per second (``take.toml``).
    fmt : ``"sparse"`` (a ``camN.runs`` file of the runs of pixels >= ``floor`` per
        camera, SPARSE-FRAMES.md), ``"png"`` (a folder of 8-bit PNGs per camera) or
        ``"ffv1"`` (a lossless ``camN.mkv`` per camera).
    floor : with ``"sparse"``, the lowest pixel value kept (1-255): the take reprocesses
        exactly at any threshold >= ``floor - 1``.
    png_compression : zlib level 0-9; 0 (no compression, the default) is the
        one that keeps up with four noisy 640x480 cameras at 100 Hz on two cores.
    buffer_bytes : frames waiting for the disk may hold this much memory.
    threads : writer threads (each camera is always written by the same one).
    on_event : called with a one-line message for each warning (also logged).
    """

    def __init__(self, path: str | Path, cameras: dict[str, tuple[int, int]], rate: float, *,
                 fmt: str = "png", png_compression: int = 0, floor: int | None = None,
                 buffer_bytes: int = DEFAULT_BUFFER_BYTES, threads: int = 2,
                 on_event: EventCallback | None = None) -> None:
        if fmt not in FORMATS:
            raise InputError("--format", f"must be one of {', '.join(FORMATS)}, got {fmt!r}")
        if not cameras:
            raise ValueError("a take needs at least one camera")
        self.path = check_take_folder(path)
        self.rate = float(rate)
        self.fmt = fmt
        self.params = _png_params(png_compression)
        if (fmt == "sparse") != (floor is not None):
            raise ValueError("sparse frames need a floor, the other formats none")
        self.floor = None if floor is None else check_floor(floor)
        self._sparse: dict[str, SparseWriter] = {}
        self.buffer_bytes = int(buffer_bytes)
        self.on_event = on_event
        self.records = {name: CameraRecord(name, tuple(size)) for name, size in cameras.items()}
        self._next = dict.fromkeys(cameras, 0)
        self._held = dict.fromkeys(cameras, 0)
        self._lock = threading.Lock()
        self._queued_bytes = 0
        self._queued_frames = 0
        self._lag_sum = 0.0
        self._lag_count = 0
        self._warned = False
        self._dropping = False
        self._black_png: dict[tuple[int, int], bytes] = {}
        self._videos: dict[str, cv2.VideoWriter] = {}
        n_threads = max(1, min(threads, len(cameras)))
        self._writers = [_Writer(self, k) for k in range(n_threads)]
        self._writer_of = {name: self._writers[k % n_threads] for k, name in enumerate(cameras)}
        self.summary = RecordingSummary(self.path, self.rate, fmt, list(self.records.values()))
        self._opened = 0.0
        self.is_open = False

    @property
    def failed(self) -> str | None:
        """Why writing stopped (a full disk ...), or None."""
        return self.summary.failed

    def _event(self, message: str) -> None:
        log.warning(message)
        if self.on_event is not None:
            self.on_event(message)

    def open(self) -> None:
        """Create the folder, ``take.toml`` and each camera's folder or video; start writing."""
        self.path.mkdir(exist_ok=True)
        self._write_manifest(list(self.records))
        for name, record in self.records.items():
            if self.fmt == "png":
                (self.path / name).mkdir()
            elif self.fmt == "sparse":
                self._sparse[name] = SparseWriter(self.path / f"{name}{SPARSE_SUFFIX}",
                                                  record.size, self.floor)
            else:
                video = cv2.VideoWriter(str(self.path / f"{name}.mkv"),
                                        cv2.VideoWriter_fourcc(*"FFV1"), self.rate,
                                        record.size, False)
                if not video.isOpened():
                    raise InputError(self.path / f"{name}.mkv",
                                     "OpenCV cannot write FFV1 video here (no FFmpeg backend?)")
                self._videos[name] = video
        for writer in self._writers:
            writer.start()
        self._opened = time.perf_counter()
        self.is_open = True

    def _write_manifest(self, cameras: list[str]) -> None:
        write_atomic(self.path / "take.toml",
                     tomli_w.dumps({"rate": self.rate, "cameras": cameras}).encode())

    def submit(self, camera: str, index: int, frame: Frame | None) -> None:
        """Queue ``camera``'s frame ``index`` of the take (None: the camera dropped it).

        Never blocks; call it from one thread. Indices must not go back; a
        skipped index is a dropped frame. Dropped frames are written black once
        a later frame arrives, or at :meth:`close` (a camera that was lost keeps
        none after its last frame).
        """
        now = time.perf_counter()
        with self._lock:
            record = self.records[camera]
            if self.summary.failed is not None:
                return
            if index < self._next[camera]:
                raise ValueError(f"{camera}: frame {index} submitted after "
                                 f"{self._next[camera] - 1}")
            self._held[camera] += index - self._next[camera]
            self._next[camera] = index + 1
            if frame is None:
                self._held[camera] += 1
                return
            items = self._release_held(camera, index, now)
            w, h = record.size
            nbytes = (frame.runs.nbytes + frame.values.nbytes if isinstance(frame, SparseFrame)
                      else w * h)
            if self._queued_bytes + nbytes > self.buffer_bytes:
                record.writer_drops += 1
                items.append(_Item(camera, index, None, now, 0))
                first = not self._dropping
                self._dropping = True
            else:
                items.append(_Item(camera, index, frame, now, nbytes))
                self._queued_bytes += nbytes
                first = False
            self._queued_frames += len(items)
            summary = self.summary
            summary.max_queued_frames = max(summary.max_queued_frames, self._queued_frames)
            summary.max_queued_bytes = max(summary.max_queued_bytes, self._queued_bytes)
            warn = not self._warned and self._queued_bytes > self.buffer_bytes / 2
            if warn:
                self._warned = True
            queued = self._queued_bytes
        for item in items:
            self._writer_of[camera].put(item)
        if warn:
            seconds = queued / max(sum(w * h for w, h in
                                       (r.size for r in self.records.values())), 1) / self.rate
            self._event(f"recording: the disk is falling behind: {queued / 2**20:.0f} MB "
                        f"({seconds:.1f} s of frames) waiting to be written")
        if first:
            self._event("recording: the disk cannot keep up: frames are being replaced by "
                        "black ones (counted in the summary)")

    def _release_held(self, camera: str, end: int, now: float) -> list[_Item]:
        """Black frames for the drops held back for ``camera``, which end before frame
        ``end`` (hold the lock)."""
        held = self._held[camera]
        if not held:
            return []
        self._held[camera] = 0
        self.records[camera].camera_drops += held
        return [_Item(camera, end - held + k, None, now, 0) for k in range(held)]

    def end_camera(self, camera: str, reason: str) -> None:
        """``camera`` was lost: its folder ends at its last frame (frames it sent before
        the loss may still be submitted)."""
        with self._lock:
            record = self.records[camera]
            if record.lost is None:
                record.lost = reason

    def _black(self, size: tuple[int, int]) -> bytes:
        black = self._black_png.get(size)
        if black is None:
            ok, encoded = cv2.imencode(".png", np.zeros((size[1], size[0]), np.uint8),
                                       [cv2.IMWRITE_PNG_COMPRESSION, 9])
            black = self._black_png[size] = encoded.tobytes()
        return black

    def _write(self, item: _Item) -> None:
        """Write one item (in its camera's writer thread)."""
        record = self.records[item.camera]
        try:
            if self.summary.failed is None:
                self._store(item, record)
        except Exception as err:  # a full disk, a vanished folder: stop, and say so
            with self._lock:
                if self.summary.failed is None:
                    self.summary.failed = f"{item.camera} frame {item.index}: {err}"
                    failed = True
                else:
                    failed = False
            if failed:
                self._event(f"recording: cannot write {self.summary.failed}")
        finally:
            lag = time.perf_counter() - item.submitted
            with self._lock:
                self._queued_bytes -= item.nbytes
                self._queued_frames -= 1
                self._lag_sum += lag
                self._lag_count += 1
                self.summary.max_lag = max(self.summary.max_lag, lag)
                if self._queued_bytes < self.buffer_bytes / 4:
                    self._warned = False

    def _store(self, item: _Item, record: CameraRecord) -> None:
        if self.fmt == "sparse":
            self._store_sparse(item, record)
            record.written += 1
            return
        if item.frame is not None:
            image = np.asarray(item.frame.image)
            if image.shape != (record.size[1], record.size[0]) or image.dtype != np.uint8:
                raise ValueError(f"frame of shape {image.shape} {image.dtype}, expected "
                                 f"{record.size[1]}x{record.size[0]} uint8")
        if self.fmt == "ffv1":
            if item.frame is None:
                image = np.zeros((record.size[1], record.size[0]), np.uint8)
            self._videos[item.camera].write(image)
        else:
            path = self.path / item.camera / FRAME_NAME.format(item.index)
            if item.frame is None:
                path.write_bytes(self._black(record.size))
            elif not cv2.imwrite(str(path), image, self.params):
                raise OSError(f"could not write {path}")
        record.written += 1

    def _store_sparse(self, item: _Item, record: CameraRecord) -> None:
        """The frame's runs at or above the floor: a camera's own runs (a sparse frame, a
        V100's stripes) as they came, an image's found here; a dropped frame has none."""
        store = self._sparse[item.camera]
        frame = item.frame
        if frame is None:
            store.add(item.index, np.zeros((0, 3), np.int32), np.zeros(0, np.uint8))
            return
        if not isinstance(frame, SparseFrame) and not hasattr(frame, "paint_value"):
            image = np.asarray(frame.image)
            if image.shape != (record.size[1], record.size[0]) or image.dtype != np.uint8:
                raise ValueError(f"frame of shape {image.shape} {image.dtype}, expected "
                                 f"{record.size[1]}x{record.size[0]} uint8")
        store.add(item.index, *runs_of(frame, self.floor))

    def close(self) -> RecordingSummary:
        """Write every queued frame, finish the videos and ``take.toml``; returns the summary.

        A camera that delivered no frame at all is left out of ``take.toml``
        (and its empty folder removed), so the take stays readable.
        """
        if not self.is_open:
            return self.summary
        self.is_open = False
        start = time.perf_counter()
        now = start
        with self._lock:
            items = []
            for name, record in self.records.items():
                if record.lost is None:
                    items += [(name, it) for it in self._release_held(name, self._next[name],
                                                                       now)]
        for name, item in items:
            self._writer_of[name].put(item)
        for writer in self._writers:
            writer.finish()
        for writer in self._writers:
            writer.join()
        for video in self._videos.values():
            video.release()
        for name, store in self._sparse.items():
            try:
                store.close()
            except OSError as err:
                if self.summary.failed is None:
                    self.summary.failed = f"{name}: {err}"
                    self._event(f"recording: cannot write {self.summary.failed}")
        summary = self.summary
        summary.drain_seconds = time.perf_counter() - start
        summary.seconds = time.perf_counter() - self._opened
        summary.mean_lag = self._lag_sum / self._lag_count if self._lag_count else 0.0
        kept = [name for name, r in self.records.items() if r.written]
        for name, record in self.records.items():
            if not record.written:
                target = self.path / (name if self.fmt == "png" else
                                      f"{name}{SPARSE_SUFFIX if self._sparse else '.mkv'}")
                if target.is_dir():
                    shutil.rmtree(target, ignore_errors=True)
                else:
                    target.unlink(missing_ok=True)
        self._write_manifest(kept or list(self.records))
        return summary


class FeedCamera(Camera):
    """One camera of the live pipeline: the synchronised frames of a capture.

    Frame ``index`` is the take's frame index; a camera with no frame in a
    group (dropped, or lost) gets a black image, so the pipeline goes on
    with the others.
    """

    def __init__(self, feed: LiveFeed, name: str, size: tuple[int, int], rate: float) -> None:
        self.feed = feed
        self.name = name
        self.size = size
        self.rate = rate
        self.queue: deque[Group] = deque()
        self._black = np.zeros((size[1], size[0]), np.uint8)
        self._black.flags.writeable = False

    def grab(self) -> Frame | None:
        with self.feed.cond:
            while not self.queue and not self.feed.ended:
                self.feed.cond.wait(0.5)
            if not self.queue:
                return None
            group = self.queue.popleft()
        frame = group.frames.get(self.name)
        if isinstance(frame, SparseFrame):  # its runs go to detection as they are
            return SparseFrame(self.name, group.index, group.index / self.rate, frame.runs,
                               frame.values, frame.size, frame.floor)
        image = self._black if frame is None else frame.image
        return Frame(self.name, group.index, group.index / self.rate, image)


class LatencyStats:
    """A histogram of latencies, 0.1 ms bins up to ``LATENCY_MAX_S`` (the last bin holds
    anything longer), and the longest one: constant memory, one add per frame."""

    BIN_S = 1e-4

    def __init__(self) -> None:
        self.counts = np.zeros(int(round(LATENCY_MAX_S / self.BIN_S)) + 1, np.int64)
        self.max = 0.0
        self._lock = threading.Lock()

    def add(self, seconds: float) -> None:
        if not seconds >= 0:  # NaN: no arrival time
            return
        k = min(int(seconds / self.BIN_S), len(self.counts) - 1)
        with self._lock:
            self.counts[k] += 1
            if seconds > self.max:
                self.max = seconds

    def take(self) -> tuple[np.ndarray, float]:
        """The counts and the longest latency since the last :meth:`take` (s); resets them."""
        with self._lock:
            counts, longest = self.counts.copy(), self.max
            self.counts[:] = 0
            self.max = 0.0
        return counts, longest

    @classmethod
    def quantile(cls, counts: np.ndarray, q: float) -> float:
        """The ``q`` quantile (0-1) of the latencies ``counts`` holds, s (a bin's upper edge;
        inf past ``LATENCY_MAX_S``; NaN if empty)."""
        total = int(counts.sum())
        if not total:
            return math.nan
        k = int(np.searchsorted(np.cumsum(counts), max(1, math.ceil(q * total))))
        return math.inf if k >= len(counts) - 1 else (k + 1) * cls.BIN_S


class LiveFeed:
    """Hands each group to the live pipeline's cameras; if the pipeline falls more than
    ``max_backlog`` groups behind, groups are skipped for it (never for the recording).

    :attr:`latency` collects, for each frame the pipeline finished, the time from its
    group's earliest frame reaching the sync (``Group.arrival``, on ``clock``) to its
    markers written (:class:`AlignedWriter`)."""

    def __init__(self, cameras: Sequence[Camera], rate: float, max_backlog: int = 200,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.cond = threading.Condition()
        self.ended = False
        self.max_backlog = max_backlog
        self.offered = 0
        self.skipped = 0
        self.clock = clock
        self.latency = LatencyStats()
        self.total_latency = LatencyStats()
        """The whole capture's (:attr:`latency` is reset by whoever watches it)."""
        self.delivered: deque[tuple[int, float]] = deque()
        """(index, arrival) of the groups handed to the pipeline, in order, until its writers
        take them."""
        self.cameras = [FeedCamera(self, c.name, c.size, rate) for c in cameras]

    def offer(self, group: Group) -> bool:
        with self.cond:
            self.offered = group.index + 1
            if max(len(c.queue) for c in self.cameras) >= self.max_backlog:
                self.skipped += 1
                return False
            self.delivered.append((group.index, group.arrival))
            for camera in self.cameras:
                camera.queue.append(group)
            self.cond.notify_all()
            return True

    def skip(self, group: Group) -> None:
        """Leave ``group`` out of the live pipeline."""
        with self.cond:
            self.offered = group.index + 1
            self.skipped += 1

    def next_group(self) -> tuple[int, float]:
        """The take frame index of the next group the pipeline finishes, and its arrival."""
        with self.cond:
            return self.delivered.popleft()

    def written(self, arrival: float) -> None:
        """A group that arrived at ``arrival`` (``clock``) has its markers written."""
        seconds = self.clock() - arrival
        self.latency.add(seconds)
        self.total_latency.add(seconds)

    def end(self) -> None:
        with self.cond:
            self.ended = True
            self.cond.notify_all()


class AlignedWriter(MarkerSink):
    """Hands the live pipeline's frames to a writer so that its frame ``i`` is the take's
    frame ``i``: frames the pipeline skipped (:class:`LiveFeed`) are written as missing
    markers.

    :attr:`points` counts the 3D points written; with ``publish_empty=False`` a file
    without any is not published (:meth:`close` aborts the inner writer)."""

    def __init__(self, inner: MarkerWriter, feed: LiveFeed, publish_empty: bool = True) -> None:
        self.inner = inner
        self.feed = feed
        self.publish_empty = publish_empty
        self.frames = 0
        self.points = 0

    def _pad(self, until: int) -> None:
        while self.frames < until:
            names = list(self.inner.names)  # they may have grown during the take
            m = len(names)
            self.inner.write(Markers3D(names, np.full((m, 3), np.nan), np.full(m, np.nan),
                                       np.zeros((m, 0), bool)))
            self.frames += 1

    def write(self, markers: Markers3D) -> None:
        index, arrival = self.feed.next_group()
        self._pad(index)
        self.inner.write(markers)
        self.frames += 1
        self.points += int(np.isfinite(markers.xyz).all(axis=1).sum())
        self.feed.written(arrival)

    def close(self) -> None:
        if not self.points and not self.publish_empty:
            self.inner.abort()
            return
        self._pad(self.feed.offered)
        self.inner.close()

    def abort(self, keep_partial: bool = False) -> None:
        self.inner.abort(keep_partial)


@dataclass
class CaptureReport:
    """Everything about one capture: the recording, the synchronisation, the live feed."""

    recording: RecordingSummary | None
    sync: SyncReport
    groups: int
    seconds: float
    events: list[str] = field(default_factory=list)
    live_offered: int = 0
    live_skipped: int = 0
    max_sync_lag: float = 0.0
    """How far, at most, the groups fell behind real time since the first one, s (a
    source slower than its rate shows here)."""
    stopped_by: str = "end"
    live_latency_ms: tuple[float, float, float] | None = None
    """Live pipeline: p50, p99 and max of the time from a frame's arrival to its markers
    written, ms (see :class:`LiveFeed`)."""

    @property
    def lost(self) -> dict[str, str]:
        """Cameras lost mid-capture -> why."""
        return {c.name: c.ended for c in self.sync.cameras
                if c.ended not in (None, "ended")}  # type: ignore[misc]

    def lines(self) -> list[str]:
        rec = self.recording
        out = []
        if rec is not None:
            out.append(f"take {rec.path}: {rec.n_frames} frames at {rec.rate:g} Hz "
                       f"({self.seconds:.1f} s), {rec.frames_written} written, "
                       f"{sum(c.drops for c in self.sync.cameras)} dropped by cameras, "
                       f"{rec.writer_drops} dropped by the writer")
            out.append(f"writer lag: max {rec.max_lag * 1e3:.0f} ms, mean "
                       f"{rec.mean_lag * 1e3:.1f} ms, queue max {rec.max_queued_frames} frames "
                       f"({rec.max_queued_bytes / 2**20:.0f} MB), drained in "
                       f"{rec.drain_seconds:.2f} s")
        sync = {c.name: c for c in self.sync.cameras}
        for line, name in zip(self.sync.lines(), sync, strict=True):
            written = ""
            if rec is not None:
                record = next(r for r in rec.cameras if r.name == name)
                written = f" [{record.written} on disk]"
            out.append(line + written)
        if self.live_offered:
            out.append(f"live pipeline: {self.live_offered - self.live_skipped} of "
                       f"{self.live_offered} frames"
                       + (f" (skipped {self.live_skipped} it could not keep up with: blank "
                          "rows in the live TRC; 'openmocap process' redoes them all)"
                          if self.live_skipped else "")
                       + ("" if self.live_latency_ms is None else
                          ", latency p50 {:.0f} ms, p99 {:.0f} ms, max {:.0f} ms".format(
                              *self.live_latency_ms)))
        if rec is not None and rec.failed:
            out.append(f"recording FAILED: {rec.failed}")
        return out

    def to_dict(self) -> dict[str, Any]:
        rec = self.recording
        data: dict[str, Any] = {"groups": self.groups, "seconds": round(self.seconds, 3),
                                "stopped_by": self.stopped_by,
                                "max_sync_lag_s": round(self.max_sync_lag, 4)}
        if rec is not None:
            data.update(rate=rec.rate, frames=rec.n_frames, format=rec.fmt,
                        frames_written=rec.frames_written)
            data["writer"] = {"max_lag_s": round(rec.max_lag, 4),
                              "mean_lag_s": round(rec.mean_lag, 5),
                              "max_queued_frames": rec.max_queued_frames,
                              "max_queued_mb": round(rec.max_queued_bytes / 2**20, 1),
                              "drain_s": round(rec.drain_seconds, 3)}
            if rec.failed:
                data["writer"]["failed"] = rec.failed
        cameras = {}
        for c in self.sync.cameras:
            entry: dict[str, Any] = {"received": c.received, "matched": c.matched,
                                     "dropped": c.drops, "duplicated": c.duplicates}
            for key, value in (("rate_hz", c.rate_hz), ("drift_ppm", c.drift_ppm),
                               ("offset_ms", c.offset_ms), ("jitter_ms", c.jitter_ms)):
                if math.isfinite(value):
                    entry[key] = round(value, 4)
            if c.ended not in (None, "ended"):
                entry["lost"] = c.ended
            if rec is not None:
                record = next(r for r in rec.cameras if r.name == c.name)
                entry.update(written=record.written, camera_drops=record.camera_drops,
                             writer_drops=record.writer_drops)
            cameras[c.name] = entry
        data["cameras"] = cameras
        if self.live_offered:
            data["live"] = {"frames": self.live_offered - self.live_skipped,
                            "skipped": self.live_skipped}
            if self.live_latency_ms is not None:
                data["live"].update(zip(("latency_p50_ms", "latency_p99_ms", "latency_max_ms"),
                                        (round(v, 1) for v in self.live_latency_ms),
                                        strict=True))
        data["events"] = list(self.events)
        return data


class LiveCapture:
    """Runs live cameras into a :class:`TakeRecorder` (and a live pipeline).

    Parameters
    ----------
    cameras : opened or not; each is used by its own thread.
    recorder : where the groups go (None: only the live pipeline).
    rate : the take's frame rate.
    mode : ``"index"`` for synchronous cameras, ``"time"`` for free-running ones
        (:class:`~openmocap.cameras.sync.FrameSync`).
    duration, max_frames : stop after this many seconds (``duration * rate`` frames) or
        frames of the take.
    live : build :attr:`feeds` for a :class:`~openmocap.core.Core`. The live pipeline
        gets a group only while it is at most ``live_backlog`` groups behind and the
        capture at most ``live_max_lag`` seconds behind real time (a source that
        slows down when the computer is busy): the recording comes first. By default
        the backlog is 2 s of groups of whole frames, or 10 s of sparse frames (a few
        kB each: a busy spell of the computer delays the live markers without losing
        any).
    max_wait : seconds to wait for a late camera before counting its frame dropped
        (default 5 for synchronous cameras, which never drop one, 0.25 for free-running).
    on_event : one-line messages (a camera lost, the disk falling behind).
    """

    def __init__(self, cameras: Sequence[Camera], recorder: TakeRecorder | None, rate: float, *,
                 mode: str = "index", duration: float | None = None,
                 max_frames: int | None = None, live: bool = False,
                 live_backlog: int | None = None, live_max_lag: float = 0.5,
                 max_wait: float | None = None,
                 on_event: EventCallback | None = None,
                 on_group: Callable[[Group], None] | None = None) -> None:
        self.cameras = list(cameras)
        self.recorder = recorder
        self.rate = float(rate)
        self.duration = duration
        self.max_frames = max_frames
        self.on_event = on_event
        self.on_group = on_group
        limits = [n for n in (max_frames, None if duration is None else
                              max(1, round(duration * self.rate))) if n is not None]
        self.limit = min(limits) if limits else None
        if max_wait is None:  # synchronous cameras never drop a frame: wait for a slow one
            max_wait = 5.0 if mode == "index" else 0.25
        self.sync = FrameSync([c.name for c in self.cameras], rate, mode=mode,
                              max_wait=max_wait, max_groups=self.limit,
                              max_ahead=max(int(self.rate), 10))
        if live_backlog is None:
            sparse = recorder is not None and recorder.floor is not None
            live_backlog = max(1, round(self.rate * (SPARSE_BACKLOG_S if sparse else
                                                     FRAME_BACKLOG_S)))
        self.feed = LiveFeed(self.cameras, rate, live_backlog, self.sync.clock) \
            if live else None
        self.live_max_lag = live_max_lag
        self.events: list[str] = []
        self.groups = 0
        self.max_sync_lag = 0.0
        self.stopped_by = "end"
        self._stop = threading.Event()
        self._running_at_stop: list[str] = []
        self._cut = False
        self._readers = [threading.Thread(target=self._read, args=(c,), daemon=True,
                                          name=f"grab-{c.name}") for c in self.cameras]
        self._dispatcher = threading.Thread(target=self._dispatch, daemon=True,
                                            name="capture-sync")
        self._start = 0.0
        self._first: float | None = None
        self._lock = threading.Lock()

    @property
    def feeds(self) -> list[Camera]:
        """The live pipeline's cameras (one per camera, same names)."""
        if self.feed is None:
            raise ValueError("built without live=True")
        return list(self.feed.cameras)

    def event(self, message: str) -> None:
        with self._lock:
            self.events.append(message)
        log.warning(message)
        if self.on_event is not None:
            self.on_event(message)

    def start(self) -> None:
        self._start = time.perf_counter()
        self._switch = begin_live()  # restored as the dispatcher ends
        for reader in self._readers:
            reader.start()
        self._dispatcher.start()

    def stop(self, why: str = "stopped") -> None:
        """End the capture after the frames already grabbed."""
        if not self._stop.is_set():
            self.stopped_by = why
            self._running_at_stop = [t.name for t in self.sync.tracks.values() if not t.ended]
        self._stop.set()
        self.sync.release()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the capture to end; True if it has."""
        self._dispatcher.join(timeout)
        return not self._dispatcher.is_alive()

    def _read(self, camera: Camera) -> None:
        name = camera.name
        # Recording sparse frames: each image becomes its runs at once, in its camera's
        # thread, so that what waits for the sync, the disk and the live pipeline is a few
        # kB a frame, not the whole image (and detection works on the runs).
        floor = self.recorder.floor if self.recorder is not None else None
        try:
            while not self._stop.is_set():
                frame = camera.grab()
                if frame is None:
                    self.sync.end(name, "ended")
                    return
                if floor is not None and type(frame) is Frame:
                    frame = SparseFrame.from_image(frame.camera, frame.index, frame.timestamp,
                                                   frame.image, floor)
                self.sync.push(frame)
            self.sync.end(name, "ended")
        except Exception as err:  # any failure of one camera is that camera's loss
            reason = f"{type(err).__name__}: {err}"
            self.sync.end(name, reason)
            if self.recorder is not None:
                self.recorder.end_camera(name, reason)
            self.event(f"capture: camera {name} lost: {err}")
        finally:
            try:
                camera.close()
            except Exception as err:  # closing a vanished device may fail too
                log.debug("closing %s: %s", name, err)

    def _dispatch(self) -> None:
        try:
            while True:
                self.sync.wait(0.02)
                if self._stop.is_set() and not any(r.is_alive() for r in self._readers):
                    self._hand(self._trim(self.sync.flush()))
                    return
                self._hand(self._trim(self.sync.pop_ready()))
                if self.recorder is not None and self.recorder.failed:
                    self.stop("recording failed")
                if self.sync.full:
                    self.stop("duration")
                    self.sync.close()
                if self.sync.finished:
                    if not self._stop.is_set():
                        self.stopped_by = "cameras ended"
                    self._stop.set()
                    return
        finally:
            if self.feed is not None:
                self.feed.end()
            end_live(self._switch)

    def _trim(self, groups: list[Group]) -> list[Group]:
        """After a stop, the groups up to the first in which a camera still running at the
        stop has ended (the cameras stop a frame or so apart: a group after that is not
        part of the take, whose length is its shortest camera's); none after it."""
        if not self._stop.is_set():
            return groups
        for k, group in enumerate(groups):
            if self._cut or any(name in group.gone for name in self._running_at_stop):
                self._cut = True
                return groups[:k]
        return groups

    def _hand(self, groups: list[Group]) -> None:
        for group in groups:
            now = time.perf_counter()
            if self._first is None:
                self._first = now - group.time
            if self.recorder is not None:
                for name, frame in group.frames.items():
                    if name not in group.gone:  # a camera that ended has no frames after
                        self.recorder.submit(name, group.index, frame)
            if self.feed is not None:
                behind = now - self._first - group.time
                if behind > self.live_max_lag:  # the computer is short of time: the
                    self.feed.skip(group)       # recording comes first
                else:
                    self.feed.offer(group)
            self.groups += 1
            self.max_sync_lag = max(self.max_sync_lag, now - self._first - group.time)
            if self.on_group is not None:
                self.on_group(group)

    def finish(self) -> CaptureReport:
        """Stop, wait for every thread, close the recording; the capture's report."""
        self.stop()
        for thread in [*self._readers, self._dispatcher]:
            if thread.ident is not None:  # started
                thread.join()
        recording = None if self.recorder is None else self.recorder.close()
        latency = None
        if self.feed is not None:
            counts, longest = self.feed.total_latency.take()
            if counts.any():
                latency = (LatencyStats.quantile(counts, 0.5) * 1e3,
                           LatencyStats.quantile(counts, 0.99) * 1e3, longest * 1e3)
        return CaptureReport(recording, self.sync.report(), self.groups,
                             time.perf_counter() - self._start, list(self.events),
                             0 if self.feed is None else self.feed.offered,
                             0 if self.feed is None else self.feed.skipped,
                             self.max_sync_lag, self.stopped_by, latency)


def write_report(path: str | Path, report: CaptureReport) -> None:
    """The capture's report as TOML (``capture.toml`` in the take)."""
    write_atomic(Path(path), tomli_w.dumps(report.to_dict()).encode())


def remove_take(path: Path) -> None:
    """Remove a take folder this process created (a capture that failed before frame 0)."""
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)


__all__ = [
    "CameraRecord", "CaptureReport", "FeedCamera", "LatencyStats", "LiveCapture", "LiveFeed",
    "RecordingSummary", "TakeRecorder", "check_take_folder", "write_report",
]
