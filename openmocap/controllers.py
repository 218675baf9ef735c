"""The threads of a capture, as in the original (thesis section 4.8).

- One :class:`VideoController` per camera: grab -> detect -> track, and hand
  the result to a bounded queue.
- One :class:`CaptureController`: takes the same frame index from every
  camera's queue, reconstructs, writes, and publishes the latest frame for a
  preview.

Queues block when full, so offline processing never drops a frame; a
preview reads :attr:`CaptureController.latest` at its own pace and so skips
frames instead of slowing the capture.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from openmocap.cameras.base import Camera
from openmocap.labels.labels_file import bind_labels
from openmocap.output.base import MarkerWriter
from openmocap.reconstruction.base import Reconstructor
from openmocap.tracking.base import Detector, Tracker2D
from openmocap.types import POIs, Markers3D, Tracked2D

QUEUE_FRAMES = 32
_END = None


@dataclass
class CameraResult:
    """One camera's processed frame."""

    camera: str
    index: int
    timestamp: float
    pois: POIs
    tracked: Tracked2D


@dataclass
class StageTimes:
    """Seconds spent in each stage, summed over frames (and cameras)."""

    grab: float = 0.0
    detect: float = 0.0
    track: float = 0.0
    reconstruct: float = 0.0
    write: float = 0.0

    def add(self, other: StageTimes) -> None:
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(self, name) + getattr(other, name))


@dataclass
class Signals:
    """``stop``: end the sources gracefully (every grabbed frame is still written);
    ``abort``: an error happened, stop everything now."""

    stop: threading.Event = field(default_factory=threading.Event)
    abort: threading.Event = field(default_factory=threading.Event)


def _put(q: queue.Queue, item: object, abort: threading.Event) -> bool:
    while not abort.is_set():
        try:
            q.put(item, timeout=0.1)
            return True
        except queue.Full:
            continue
    return False


class VideoController(threading.Thread):
    """Grab, detect and track for one camera until its source ends or ``stop`` is set."""

    def __init__(
        self,
        camera: Camera,
        detector: Detector,
        tracker: Tracker2D,
        names: list[str],
        clicks: dict[str, tuple[float, float]],
        bind_distance: float,
        signals: Signals,
    ) -> None:
        super().__init__(name=f"video-{camera.name}", daemon=True)
        self.camera = camera
        self.detector = detector
        self.tracker = tracker
        self.names = names
        self.clicks = clicks
        self.bind_distance = bind_distance
        self.signals = signals
        self.queue: queue.Queue = queue.Queue(maxsize=QUEUE_FRAMES)
        self.times = StageTimes()
        self.frames = 0
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            with self.camera:
                self._loop()
        except BaseException as err:  # reported by the core in the calling thread
            self.error = err
            self.signals.abort.set()
        finally:
            _put(self.queue, _END, self.signals.abort)

    def _loop(self) -> None:
        clock = time.perf_counter
        dt = 1.0 / self.camera.rate
        while not self.signals.stop.is_set() and not self.signals.abort.is_set():
            t0 = clock()
            frame = self.camera.grab()
            t1 = clock()
            if frame is None:
                return
            pois = self.detector.detect(frame.image)
            t2 = clock()
            if self.frames == 0:
                tracked = self._start(pois, dt)
            else:
                tracked = self.tracker.update(pois)
            t3 = clock()
            self.times.grab += t1 - t0
            self.times.detect += t2 - t1
            self.times.track += t3 - t2
            self.frames += 1
            result = CameraResult(frame.camera, frame.index, frame.timestamp, pois, tracked)
            if not _put(self.queue, result, self.signals.abort):
                return

    def _start(self, pois: POIs, dt: float) -> Tracked2D:
        bound = bind_labels(self.clicks, pois.xy, self.bind_distance)
        xy = np.full((len(self.names), 2), np.nan)
        measured = np.zeros(len(self.names), dtype=bool)
        for i, name in enumerate(self.names):
            if name in bound:
                xy[i] = pois.xy[bound[name]]
                measured[i] = True
                pois.labels[bound[name]] = name
        self.tracker.start(self.names, xy, dt)
        return Tracked2D(list(self.names), xy, measured)


class CaptureController(threading.Thread):
    """Gather every camera's frame i, reconstruct it and hand it to the writers."""

    def __init__(
        self,
        videos: list[VideoController],
        reconstructor: Reconstructor,
        writers: list[MarkerWriter],
        signals: Signals,
        on_frame: Callable[[int, Markers3D, list[CameraResult]], None] | None = None,
    ) -> None:
        super().__init__(name="capture", daemon=True)
        self.videos = videos
        self.reconstructor = reconstructor
        self.writers = writers
        self.signals = signals
        self.on_frame = on_frame
        self.times = StageTimes()
        self.frames = 0
        self.latest: tuple[Markers3D, list[CameraResult]] | None = None
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._loop()
        except BaseException as err:
            self.error = err
            self.signals.abort.set()

    def _get(self, video: VideoController) -> CameraResult | None:
        while not self.signals.abort.is_set():
            try:
                return video.queue.get(timeout=0.1)
            except queue.Empty:
                continue
        return None

    def _loop(self) -> None:
        clock = time.perf_counter
        while True:
            results = [self._get(v) for v in self.videos]
            if any(r is None for r in results):
                # One source ended (the take ends at the shortest camera): let the
                # others stop and unblock them.
                self.signals.stop.set()
                for video in self.videos:
                    _drain(video.queue)
                return
            indices = {r.index for r in results}  # type: ignore[union-attr]
            if len(indices) != 1:
                raise RuntimeError(f"cameras out of step: frame indices {sorted(indices)}")
            t0 = clock()
            markers = self.reconstructor.reconstruct([r.tracked for r in results])  # type: ignore[union-attr]
            t1 = clock()
            for writer in self.writers:
                writer.write(markers)
            t2 = clock()
            self.times.reconstruct += t1 - t0
            self.times.write += t2 - t1
            self.frames += 1
            self.latest = (markers, results)  # type: ignore[assignment]
            if self.on_frame is not None:
                self.on_frame(self.frames - 1, markers, results)  # type: ignore[arg-type]


def _drain(q: queue.Queue) -> None:
    while True:
        try:
            q.get_nowait()
        except queue.Empty:
            return
