"""Grouping free-running and synchronous cameras' frames; drops, duplicates, drift."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from openmocap.cameras.sync import FrameSync
from openmocap.types import Frame

IMAGE = np.zeros((2, 2), np.uint8)


def frame(camera: str, index: int, t: float) -> Frame:
    return Frame(camera, index, t, IMAGE)


class Clock:
    """A wall clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def feed(sync: FrameSync, streams: dict[str, list[float]]) -> None:
    """Push every camera's timestamps in time order."""
    events = sorted((t, name, i) for name, times in streams.items() for i, t in enumerate(times))
    for t, name, i in events:
        sync.push(frame(name, i, t))


def matched(groups, name: str) -> list[int | None]:
    return [None if g.frames[name] is None else g.frames[name].index for g in groups]


def test_index_mode_groups_synchronous_cameras_by_frame_index() -> None:
    sync = FrameSync(["a", "b"], 100.0, mode="index")
    for i in range(10):
        sync.push(frame("a", i, i / 100))
    assert sync.pop_ready() == []  # b has sent nothing: wait for it
    for i in range(10):
        sync.push(frame("b", i, i / 100))
    groups = sync.pop_ready()
    assert [g.index for g in groups] == list(range(9))  # frame 9 waits for frame 10 ...
    groups += sync.flush()  # ... or the end
    assert matched(groups, "a") == matched(groups, "b") == list(range(10))
    assert [g.time for g in groups] == pytest.approx([i / 100 for i in range(10)])
    report = sync.report()
    assert [(c.matched, c.drops, c.duplicates) for c in report.cameras] == [(10, 0, 0)] * 2
    assert sync.finished


def test_index_mode_counts_a_skipped_index_as_a_drop_and_a_repeat_as_a_duplicate() -> None:
    sync = FrameSync(["a", "b"], 100.0, mode="index")
    for i in range(6):
        sync.push(frame("a", i, i / 100))
    for i in (0, 1, 2, 2, 4, 5):  # b skips 3 and repeats 2
        sync.push(frame("b", i, i / 100))
    groups = sync.flush()
    assert matched(groups, "b") == [0, 1, 2, None, 4, 5]
    b = sync.report().cameras[1]
    assert (b.drops, b.duplicates, b.received) == (1, 1, 6)


def test_time_mode_matches_the_nearest_frame_within_half_a_period() -> None:
    rng = np.random.default_rng(1)
    a = list(np.arange(100) / 100 + rng.uniform(-0.002, 0.002, 100))
    b = list(np.arange(100) / 100 + 0.003 + rng.uniform(-0.002, 0.002, 100))
    sync = FrameSync(["a", "b"], 100.0)
    feed(sync, {"a": a, "b": b})
    groups = sync.flush()
    assert matched(groups, "a") == matched(groups, "b") == list(range(100))
    report = sync.report()
    for camera in report.cameras:
        assert (camera.drops, camera.duplicates) == (0, 0)
        assert camera.rate_hz == pytest.approx(100, rel=0.01)
        assert abs(camera.drift_ppm) < 200
    a_stats, b_stats = report.cameras
    assert b_stats.offset_ms - a_stats.offset_ms == pytest.approx(3.0, abs=0.5)
    assert "a: 100 frames, 0 dropped, 0 duplicated, ran at" in report.lines()[0]


def test_time_mode_counts_drops_and_duplicates() -> None:
    a = [i / 100 for i in range(50)]
    b = [i / 100 + 0.001 for i in range(50) if i not in (10, 11, 30)]  # three dropped
    b += [0.2041]  # frame 20 delivered twice
    sync = FrameSync(["a", "b"], 100.0)
    feed(sync, {"a": a, "b": sorted(b)})
    groups = sync.flush()
    assert len(groups) == 50
    missing = [g.index for g in groups if g.frames["b"] is None]
    assert missing == [10, 11, 30]
    b_stats = sync.report().cameras[1]
    assert (b_stats.drops, b_stats.duplicates, b_stats.matched) == (3, 1, 47)
    assert groups[20].frames["b"].timestamp == pytest.approx(0.201)  # the nearer one


def test_drift_between_free_running_cameras_is_measured() -> None:
    fast = [i / 100.1 for i in range(300)]  # 1000 ppm fast
    slow = [i / 99.9 for i in range(300)]  # 1000 ppm slow
    sync = FrameSync(["fast", "slow"], 100.0)
    feed(sync, {"fast": fast, "slow": slow})
    sync.flush()
    fast_stats, slow_stats = sync.report().cameras
    assert fast_stats.rate_hz == pytest.approx(100.1, abs=0.01)
    assert slow_stats.rate_hz == pytest.approx(99.9, abs=0.01)
    assert fast_stats.drift_ppm == pytest.approx(-1000, rel=0.1)  # ahead of the rig's clock
    assert slow_stats.drift_ppm == pytest.approx(1000, rel=0.1)
    assert "drift -1" in sync.report().lines()[0]


def test_cameras_that_start_late_are_waited_for_and_early_frames_are_preroll() -> None:
    sync = FrameSync(["a", "b"], 100.0)
    feed(sync, {"a": [i / 100 for i in range(40)], "b": [0.3 + i / 100 for i in range(10)]})
    groups = sync.flush()
    assert groups[0].frames["a"].index == 30 and groups[0].frames["b"].index == 0
    a_stats = sync.report().cameras[0]
    assert a_stats.preroll == 30 and a_stats.drops == 0


def test_a_stalled_camera_is_given_up_on_after_max_wait() -> None:
    clock = Clock()
    sync = FrameSync(["a", "b"], 100.0, max_wait=0.25, clock=clock)
    for i in range(5):
        sync.push(frame("a", i, i / 100))
        sync.push(frame("b", i, i / 100))
    assert len(sync.pop_ready()) == 4
    for i in range(5, 40):  # b stalls: it sends nothing more, and is not ended
        clock.now = i / 100
        sync.push(frame("a", i, i / 100))
    clock.now = 0.30
    assert sync.pop_ready() == []  # a's frame for slot 5 came at 0.05 s: wait until 0.30 s
    clock.now = 0.31
    groups = sync.pop_ready()
    assert groups[0].index == 4 and groups[0].frames["b"] is not None
    assert all(g.frames["b"] is None for g in groups[1:])
    assert sync.report().cameras[1].drops == len(groups) - 1
    # Once b is lost, it is left out without more drops.
    sync.end("b", "DeviceGone: unplugged")
    rest = sync.flush()
    b_stats = sync.report().cameras[1]
    assert b_stats.drops == len(groups) - 1 and all(g.frames["b"] is None for g in rest)
    assert b_stats.ended == "DeviceGone: unplugged" and b_stats.last_group == 4
    assert "lost after group 4: DeviceGone" in sync.report().lines()[1]


def test_a_camera_that_never_sends_is_dropped_after_max_wait() -> None:
    clock = Clock()
    sync = FrameSync(["a", "b"], 100.0, max_wait=0.1, clock=clock)
    for i in range(3):
        sync.push(frame("a", i, i / 100))
    assert sync.pop_ready() == []
    clock.now = 0.2
    groups = sync.pop_ready()
    assert [g.frames["b"] for g in groups] == [None, None]


def test_max_groups_and_close() -> None:
    sync = FrameSync(["a"], 100.0, mode="index", max_groups=3)
    for i in range(10):
        sync.push(frame("a", i, i / 100))
    assert len(sync.pop_ready()) == 3 and sync.full and sync.finished
    sync.close()
    assert sync.report().cameras[0].received == 3  # the ungrouped frames are not counted
    sync.push(frame("a", 11, 0.11))  # after the end: ignored
    assert sync.report().cameras[0].received == 3


def test_frames_pushed_from_several_threads_are_all_grouped() -> None:
    names = [f"cam{k}" for k in range(4)]
    sync = FrameSync(names, 100.0, mode="index")

    def camera(name: str) -> None:
        for i in range(500):
            sync.push(frame(name, i, i / 100))
        sync.end(name)

    threads = [threading.Thread(target=camera, args=(n,)) for n in names]
    groups = []
    for thread in threads:
        thread.start()
    while not sync.finished:
        sync.wait(0.01)
        groups += sync.pop_ready()
    for thread in threads:
        thread.join()
    groups += sync.pop_ready()
    assert [g.index for g in groups] == list(range(500))
    assert all(g.frames[n].index == g.index for g in groups for n in names)


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="mode"):
        FrameSync(["a"], 100.0, mode="clock")
    with pytest.raises(ValueError, match="rate"):
        FrameSync(["a"], 0.0)
    with pytest.raises(ValueError, match="tolerance"):
        FrameSync(["a"], 100.0, tolerance=0.8)
    with pytest.raises(ValueError, match="distinct"):
        FrameSync(["a", "a"], 100.0)


def test_a_synchronous_camera_running_ahead_waits_for_the_others() -> None:
    sync = FrameSync(["a", "b"], 100.0, mode="index", max_ahead=5, max_wait=60.0)
    pushed = {"a": 0, "b": 0}

    def camera(name: str) -> None:
        for i in range(30):
            sync.push(frame(name, i, i / 100))
            pushed[name] += 1

    fast = threading.Thread(target=camera, args=("a",))
    fast.start()
    fast.join(0.3)
    assert fast.is_alive() and pushed["a"] == 5  # a waits for b
    slow = threading.Thread(target=camera, args=("b",))
    slow.start()
    groups = []
    while len(groups) < 29:
        sync.wait(0.01)
        groups += sync.pop_ready()
    fast.join(10)
    slow.join(10)
    groups += sync.flush()
    assert [g.index for g in groups] == list(range(30))
    assert sum(c.drops + c.duplicates for c in sync.report().cameras) == 0
