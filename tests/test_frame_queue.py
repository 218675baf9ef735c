"""The queue between a camera's thread and the capture thread (real threads)."""

from __future__ import annotations

import threading
import time

from openmocap.controllers import FrameQueue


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
