"""A camera's thread and the queue between it and the capture thread (real threads)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from openmocap.cameras.base import Camera
from openmocap.controllers import FrameQueue, Signals, VideoController
from openmocap.tracking.base import DETECT_BATCH
from openmocap.tracking.threshold import ThresholdDetector
from openmocap.types import Frame, POIs


def _wait_for(condition, seconds: float = 5.0) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


def test_every_item_arrives_in_order():
    queue, abort = FrameQueue(4), threading.Event()
    producer = threading.Thread(target=lambda: [queue.put(i, abort) for i in range(2000)])
    producer.start()
    received = [queue.get(abort) for _ in range(2000)]
    producer.join(5)
    assert received == list(range(2000))


def test_batches_arrive_whole_and_in_order():
    queue, abort = FrameQueue(4), threading.Event()
    batches = [list(range(i, i + 7)) for i in range(0, 700, 7)]
    producer = threading.Thread(target=lambda: [queue.put_many(b, abort) for b in batches])
    producer.start()
    received: list[int] = []
    sizes = []
    while len(received) < 700:
        items = queue.get_many(abort)
        assert items is not None and 1 <= len(items) <= 4  # never more than it holds
        sizes.append(len(items))
        received += items
    producer.join(5)
    assert received == list(range(700))
    assert max(sizes) > 1
    abort.set()
    assert queue.get_many(abort) is None


def test_a_full_queue_lets_its_producer_go_on_only_when_half_empty():
    queue, abort = FrameQueue(8), threading.Event()
    put = []

    def produce() -> None:
        for i in range(100):
            if not queue.put(i, abort):
                return
            put.append(i)

    producer = threading.Thread(target=produce)
    producer.start()
    assert _wait_for(lambda: len(put) == 8)
    for _ in range(3):  # 5 left: more than half
        queue.get(abort)
    time.sleep(0.3)
    assert len(put) == 8
    queue.get(abort)  # 4 left: half
    assert _wait_for(lambda: len(put) == 12)  # filled up again in one go
    abort.set()
    producer.join(5)
    assert not producer.is_alive()


def test_abort_releases_a_waiting_producer_and_consumer():
    full, empty, abort = FrameQueue(1), FrameQueue(1), threading.Event()
    assert full.put("a", abort)
    results = {}
    threads = [threading.Thread(target=lambda: results.update(put=full.put("b", abort))),
               threading.Thread(target=lambda: results.update(got=empty.get(abort)))]
    for thread in threads:
        thread.start()
    time.sleep(0.2)
    abort.set()
    for thread in threads:
        thread.join(5)
    assert results == {"put": False, "got": None}


def test_clear_drops_the_items_and_frees_the_producer():
    queue, abort = FrameQueue(2), threading.Event()
    assert queue.put(1, abort) and queue.put(2, abort)
    done = threading.Event()
    producer = threading.Thread(target=lambda: (queue.put(3, abort), done.set()))
    producer.start()
    time.sleep(0.1)
    assert not done.is_set()
    queue.clear()
    assert done.wait(5)
    assert queue.get(abort) == 3


class _Frames(Camera):
    """``n`` frames, each with one bright pixel at x = its index."""

    def __init__(self, n: int, live: bool) -> None:
        self.name, self.size, self.rate, self.live, self.n = "cam", (64, 8), 100.0, live, n
        self.index = 0

    def grab(self) -> Frame | None:
        if self.index >= self.n:
            return None
        image = np.zeros((8, 64), np.uint8)
        image[4, self.index] = 255
        self.index += 1
        return Frame(self.name, self.index - 1, (self.index - 1) / self.rate, image)


class _Counting(ThresholdDetector):
    def __init__(self) -> None:
        self.calls: list[int] = []
        super().__init__()  # which compiles the kernels by calling detect_many
        self.calls.clear()

    def detect_many(self, images: list[np.ndarray]) -> list[POIs]:
        self.calls.append(len(images))
        return super().detect_many(images)


@pytest.mark.parametrize("live", [False, True])
def test_a_take_is_detected_in_batches_and_a_live_camera_frame_by_frame(live: bool):
    n = 2 * DETECT_BATCH + 3
    detector = _Counting()
    video = VideoController(_Frames(n, live), detector, Signals())
    video.start()
    views = [video.queue.get(Signals().abort) for _ in range(n + 1)]
    video.join(5)
    assert views[-1] is None and video.error is None  # the end of the source
    assert [view.index for view in views[:-1]] == list(range(n))
    assert [view.pois.xy[:, 0].tolist() for view in views[:-1]] == [[i] for i in range(n)]
    assert detector.calls == ([1] * n if live else [DETECT_BATCH, DETECT_BATCH, 3])
    assert video.frames == n


class _Short(ThresholdDetector):
    """Drops the last frame's POIs once told to (not while its constructor compiles)."""

    short = False

    def detect_many(self, images: list[np.ndarray]) -> list[POIs]:
        found = super().detect_many(images)
        return found[:-1] if self.short else found


def test_a_detector_that_drops_a_frame_stops_the_run_naming_itself():
    signals, detector = Signals(), _Short()
    detector.short = True
    video = VideoController(_Frames(DETECT_BATCH, live=False), detector, signals)
    video.start()
    video.join(5)
    assert signals.abort.is_set()
    message = f"_Short.detect_many gave {DETECT_BATCH - 1} results for {DETECT_BATCH} frames"
    assert message in str(video.error)
