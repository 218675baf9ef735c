"""The threads of a capture, as in the original (thesis section 4.8).

- One :class:`VideoController` per camera: grab -> detect (-> track), and
  hand the result to a bounded queue (a take's frames in batches of
  ``DETECT_BATCH``, detected in one call).
- One :class:`CaptureController`: takes the same frame index from every
  camera's queue, (tracks,) reconstructs, writes, and publishes the latest
  frame for a preview.

Where the 2D trackers run depends on ``tracking.feedback``. Off, each runs
in its camera's thread, alone, as the original's did. On (the default), the
capture controller runs them, so that each frame's 3D result can put back a
label that one camera lost or swapped (:func:`~openmocap.tracking.labelled.
Feedback3D`) before the next frame is tracked.

Queues block when full, so offline processing never drops a frame; a
preview reads :attr:`CaptureController.latest` at its own pace and so skips
frames instead of slowing the capture.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from openmocap.cameras.base import Camera
from openmocap.output.base import MarkerSink
from openmocap.reconstruction.base import Reconstructor
from openmocap.reconstruction.triangulation import CameraArrays
from openmocap.tracking.base import DETECT_BATCH, Detector
from openmocap.tracking.labelled import Feedback3D, LabelTracking
from openmocap.types import MM_PER_UNIT, CameraView, Frame, Markers3D, Tracked2D

QUEUE_FRAMES = 32
_END = None

FrameCallback = Callable[[int, Markers3D, list[CameraView]], None]


LIVE_SWITCH_S = 0.0005
"""Python's thread switch interval (s) while live cameras run. A thread waiting for the
interpreter lock waits behind a dozen camera, render and writer threads, each holding it
up to this long: the default 5 ms made the 3D step of 8 cameras 4x slower, the capture
fall behind real time and the live pipeline skip two frames in three
(``benchmarks/soak.py``)."""


def begin_live() -> float | None:
    """Shorten the thread switch interval for a live run; the one to restore
    (:func:`end_live`)."""
    previous = sys.getswitchinterval()
    sys.setswitchinterval(min(previous, LIVE_SWITCH_S))
    return previous


def end_live(previous: float | None) -> None:
    """Restore the switch interval :func:`begin_live` returned (None: nothing to do)."""
    if previous is not None:
        sys.setswitchinterval(previous)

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


class FrameQueue:
    """A bounded FIFO from one producer thread to one consumer thread that wakes the
    producer in batches: once it found the queue full, only when it is half empty again
    (so a camera's thread runs many frames per wake-up, not one)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._low = capacity // 2
        self._items: deque = deque()
        self._cond = threading.Condition(threading.Lock())
        self._producer_waits = False
        self._consumer_waits = False

    def put(self, item: object, abort: threading.Event) -> bool:
        """Append ``item``, waiting while the queue is full; False if ``abort`` was set."""
        return self.put_many([item], abort)

    def put_many(self, items: list, abort: threading.Event) -> bool:
        """Append ``items`` in order (under one hold of the lock while there is room),
        waiting while the queue is full; False if ``abort`` was set."""
        with self._cond:
            for item in items:
                while len(self._items) >= self.capacity:
                    self._producer_waits = True
                    while self._producer_waits:  # until get() or clear() lets it go
                        if abort.is_set():
                            return False
                        self._cond.wait(0.1)
                self._items.append(item)
                if self._consumer_waits:
                    self._consumer_waits = False
                    self._cond.notify_all()
        return True

    def get(self, abort: threading.Event) -> object:
        """The oldest item, waiting while there is none; None if ``abort`` was set."""
        with self._cond:
            self._wait_for_items(abort)
            if not self._items:
                return None
            item = self._items.popleft()
            if self._producer_waits and len(self._items) <= self._low:
                self._producer_waits = False
                self._cond.notify_all()
            return item

    def get_many(self, abort: threading.Event) -> list | None:
        """Every item queued now, oldest first, waiting while there is none (so at least
        one); None if ``abort`` was set."""
        with self._cond:
            self._wait_for_items(abort)
            if not self._items:
                return None
            items = list(self._items)
            self._items.clear()
            if self._producer_waits:
                self._producer_waits = False
                self._cond.notify_all()
            return items

    def _wait_for_items(self, abort: threading.Event) -> None:
        while not self._items:
            if abort.is_set():
                return
            self._consumer_waits = True
            self._cond.wait(0.1)

    def clear(self) -> None:
        """Drop every item (and let a waiting producer go on)."""
        with self._cond:
            self._items.clear()
            self._producer_waits = False
            self._cond.notify_all()


class VideoController(threading.Thread):
    """Grab and detect (and track, given ``tracking``) for one camera until its
    source ends or ``stop`` is set. ``on_grab(frame)`` sees every frame grabbed
    (a recorder); it must not block."""

    def __init__(
        self,
        camera: Camera,
        detector: Detector,
        signals: Signals,
        tracking: LabelTracking | None = None,
        on_grab: Callable[[Frame], None] | None = None,
    ) -> None:
        super().__init__(name=f"video-{camera.name}", daemon=True)
        self.camera = camera
        self.detector = detector
        self.signals = signals
        self.tracking = tracking
        self.on_grab = on_grab
        self.queue = FrameQueue(QUEUE_FRAMES)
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
            self.queue.put(_END, self.signals.abort)

    def _loop(self) -> None:
        clock = time.perf_counter
        # A take is read DETECT_BATCH frames ahead and detected in one call; a live camera
        # frame by frame (a batch would wait for its last frame).
        batch = 1 if self.camera.live else DETECT_BATCH
        signals = self.signals
        while not signals.stop.is_set() and not signals.abort.is_set():
            t0 = clock()
            frames = []
            while len(frames) < batch:
                frame = self.camera.grab()
                if frame is None:
                    break
                if self.on_grab is not None:
                    self.on_grab(frame)
                frames.append(frame)
            t1 = clock()
            if not frames:
                return
            found = self.detector.detect_frames(frames)
            t2 = clock()
            if len(found) != len(frames):
                raise RuntimeError(f"{type(self.detector).__name__}.detect_many gave "
                                   f"{len(found)} results for {len(frames)} frames")
            self.times.grab += t1 - t0
            self.times.detect += t2 - t1
            views = []
            for frame, pois in zip(frames, found, strict=True):
                tracked = None if self.tracking is None else self.tracking.step(pois)
                views.append(CameraView(frame.camera, frame.index, frame.timestamp, pois,
                                        tracked))
            self.times.track += clock() - t2
            self.frames += len(views)
            if not self.queue.put_many(views, signals.abort):
                return
            if len(frames) < batch:  # the source ended
                return


class CaptureController(threading.Thread):
    """Gather every camera's frame i, reconstruct it and hand it to the writers.

    ``tracking`` (one per camera, in calibration order) makes this thread run
    the 2D trackers, with 3D feedback ``feedback_px`` wide.
    """

    def __init__(
        self,
        videos: list[VideoController],
        reconstructor: Reconstructor,
        writers: list[MarkerSink],
        signals: Signals,
        on_frame: FrameCallback | None = None,
        tracking: list[LabelTracking] | None = None,
        feedback_px: float = 4.0,
    ) -> None:
        super().__init__(name="capture", daemon=True)
        self.videos = videos
        self.reconstructor = reconstructor
        self.writers = writers
        self.signals = signals
        self.on_frame = on_frame
        self.tracking = tracking
        self.feedback = None
        if tracking is not None:
            rig = reconstructor.calibration
            self.feedback = Feedback3D(
                CameraArrays.of(rig), tracking, feedback_px,
                tracking[0].dt, MM_PER_UNIT[rig.units],
            )
        self.times = StageTimes()
        self.frames = 0
        self.latest: tuple[Markers3D, list[CameraView]] | None = None
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._loop()
        except BaseException as err:
            self.error = err
            self.signals.abort.set()

    def _loop(self) -> None:
        clock = time.perf_counter
        # Each camera's views, taken from its queue all at once (one hold of its lock).
        taken: list[deque] = [deque() for _ in self.videos]
        while True:
            got = []
            for video, views in zip(self.videos, taken, strict=True):
                if not views:
                    views.extend(video.queue.get_many(self.signals.abort) or [None])
                got.append(views.popleft())
            if any(view is None for view in got):
                # One source ended (the take ends at the shortest camera): let the
                # others stop and unblock them.
                self.signals.stop.set()
                for video in self.videos:
                    video.queue.clear()
                return
            views: list[CameraView] = got  # type: ignore[assignment]
            if len({view.index for view in views}) != 1:
                raise RuntimeError(f"cameras out of step: frames {[v.index for v in views]}")
            t0 = clock()
            if self.tracking is not None:
                for view, tracking in zip(views, self.tracking, strict=True):
                    view.tracked = tracking.step(view.pois)
            if self.feedback is not None:
                self.feedback.before(views)
            t1 = clock()
            markers = self.reconstructor.reconstruct(views)
            if self.feedback is not None:
                self._again(views, markers, self.feedback.after(views, markers))
                self.feedback.remember(markers)
            t2 = clock()
            for writer in self.writers:
                writer.write(markers)
            t3 = clock()
            self.times.track += t1 - t0
            self.times.reconstruct += t2 - t1
            self.times.write += t3 - t2
            self.frames += 1
            self.latest = (markers, views)
            if self.on_frame is not None:
                self.on_frame(self.frames - 1, markers, views)

    def _again(self, views: list[CameraView], markers: Markers3D, gained: np.ndarray) -> None:
        """Triangulate again the markers that feedback gave more cameras."""
        if not gained.any():
            return
        rows = np.flatnonzero(gained)
        names = [markers.names[i] for i in rows]
        subset = [
            CameraView(v.camera, v.index, v.timestamp, v.pois,
                       Tracked2D(names, v.tracked.xy[rows], v.tracked.measured[rows]))  # type: ignore[union-attr]
            for v in views
        ]
        again = self.reconstructor.reconstruct(subset)
        ok = np.isfinite(again.xyz).all(axis=1)  # else keep what the others agreed on
        markers.xyz[rows[ok]] = again.xyz[ok]
        markers.residual[rows[ok]] = again.residual[ok]
        markers.cameras[rows[ok]] = again.cameras[ok]

