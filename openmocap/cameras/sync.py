"""Grouping live cameras' frames into synchronised sets, and counting what went wrong.

Frame ``i`` of a take holds every camera's exposure of one instant (SPEC
section 1). Synthetic and playback cameras are synchronous by construction:
their frame ``i`` is the same instant, so :class:`FrameSync` groups them by
``index`` (``mode="index"``). Cameras without a sync cable run free, each on
its own clock, with frames time-stamped on arrival: ``mode="time"`` lays a
slot every ``1 / rate`` seconds and gives each camera the frame nearest the
slot within ``tolerance`` periods (half a period by default).

Per camera it counts

- drops: slots with no frame from a camera that was still running;
- duplicates: extra frames, several in one slot (a camera running fast, or a
  backend delivering a frame twice), or a frame index seen again;

and measures the rate each camera actually ran at and its drift against the
rig's clock (the slot clock follows the mean of the cameras' timestamps, so
drift is relative to the rig, in parts per million).

A camera that stalls does not hold the others up: a slot is given up on
``max_wait`` seconds (wall clock) after a later frame of another camera
arrived. A camera that ends or is lost (:meth:`FrameSync.end`) is left out
of later slots without counting drops.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from openmocap.types import Frame

MODES = ("time", "index")


@dataclass
class Group:
    """One slot: ``frames[name]`` is that camera's frame, or None (dropped, or camera gone).

    ``index`` counts slots from 0; ``time`` is seconds since slot 0; ``arrival`` is when
    its earliest frame reached :meth:`FrameSync.push` (the sync's clock, s; NaN if none).
    ``gone`` names the cameras whose frame is None because they had ended or were lost (not
    counted as drops; the others' None frames are drops).
    """

    index: int
    time: float
    frames: dict[str, Frame | None]
    arrival: float = math.nan
    gone: frozenset[str] = frozenset()


@dataclass
class CameraSync:
    """One camera's synchronisation figures."""

    name: str
    received: int = 0
    matched: int = 0
    drops: int = 0
    duplicates: int = 0
    preroll: int = 0
    """Frames before the rig's first slot (the other cameras were not running yet)."""
    last_group: int | None = None
    ended: str | None = None
    """Why the camera left: None while it runs, ``"ended"``, or the loss."""
    rate_hz: float = math.nan
    drift_ppm: float = math.nan
    offset_ms: float = math.nan
    jitter_ms: float = math.nan
    """Mean and standard deviation of (frame time - slot time)."""


@dataclass
class SyncReport:
    mode: str
    rate: float
    groups: int
    cameras: list[CameraSync] = field(default_factory=list)

    def lines(self) -> list[str]:
        """One line per camera, for a summary."""
        out = []
        for c in self.cameras:
            text = (f"{c.name}: {c.matched} frames, {c.drops} dropped, "
                    f"{c.duplicates} duplicated")
            if self.mode == "time" and math.isfinite(c.rate_hz):
                text += f", ran at {c.rate_hz:.3f} Hz"
            if self.mode == "time" and math.isfinite(c.drift_ppm):
                text += f", drift {c.drift_ppm:+.0f} ppm, offset {c.offset_ms:+.2f} ms"
            if c.ended and c.ended != "ended":
                text += f"; lost after group {c.last_group}: {c.ended}"
            out.append(text)
        return out


class _Track:
    """One camera's pending frames and running statistics."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.stats = CameraSync(name)
        self.pending: deque[tuple[Frame, float]] = deque()  # (frame, wall-clock arrival)
        self.ended = False
        self.first_t = math.nan
        self.last_t = math.nan
        self.last_index: int | None = None
        self.consumed = 0  # frames taken into slots (matched or duplicates), for the rate
        self._sums = [0.0] * 5  # n, sum x, sum y, sum xx, sum xy (x: slot time, y: offset)
        self._sum_yy = 0.0

    def add(self, x: float, y: float) -> None:
        s = self._sums
        s[0] += 1
        s[1] += x
        s[2] += y
        s[3] += x * x
        s[4] += x * y
        self._sum_yy += y * y

    def finish(self) -> CameraSync:
        stats = self.stats
        n, sx, sy, sxx, sxy = self._sums
        if self.consumed > 1 and self.last_t > self.first_t:
            stats.rate_hz = (self.consumed - 1) / (self.last_t - self.first_t)
        if n:
            stats.offset_ms = 1e3 * sy / n
            stats.jitter_ms = 1e3 * math.sqrt(max(self._sum_yy / n - (sy / n) ** 2, 0.0))
        spread = n * sxx - sx * sx
        if n > 2 and spread > 1e-12:
            stats.drift_ppm = 1e6 * (n * sxy - sx * sy) / spread
        return stats


class FrameSync:
    """Groups frames pushed by several camera threads into :class:`Group` slots.

    Parameters
    ----------
    cameras : camera names, in take order.
    rate : frames per second of the slots.
    mode : ``"time"`` (free-running cameras, timestamps in seconds on a clock
        the cameras share) or ``"index"`` (synchronous cameras).
    tolerance : half-width of a slot, in periods (0.5: nearest within half a period).
    max_wait : seconds to wait for a stalled camera before giving up on a slot.
    max_groups : make no more groups than this (the capture's length).
    max_ahead : index mode only: :meth:`push` waits while its camera has this many
        frames waiting for the others (synchronous sources are driven by one clock, so
        one that runs ahead is only a thread the others must catch up with); None: never.
    clock : wall clock for ``max_wait`` (``time.monotonic``).

    Push from any thread (:meth:`push`, :meth:`end`); take groups from one
    (:meth:`pop_ready`, :meth:`wait`).
    """

    def __init__(self, cameras: Sequence[str], rate: float, *, mode: str = "time",
                 tolerance: float = 0.5, max_wait: float = 0.25,
                 max_groups: int | None = None, max_ahead: int | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if not rate > 0:
            raise ValueError(f"rate must be positive, got {rate}")
        if not 0 < tolerance <= 0.5:
            raise ValueError(f"tolerance must be in (0, 0.5] periods, got {tolerance}")
        if len(set(cameras)) != len(cameras) or not cameras:
            raise ValueError(f"cameras must be distinct names, got {list(cameras)}")
        self.mode = mode
        self.rate = float(rate)
        self.period = 1.0 / self.rate
        self.half = tolerance * self.period
        self.max_wait = max_wait
        self.clock = clock
        self.tracks = {name: _Track(name) for name in cameras}
        self.groups = 0
        self.max_groups = max_groups
        self.max_ahead = max_ahead if mode == "index" else None
        self._released = False
        self._slot: float | None = None  # time mode: slot time; index mode: slot index
        self._origin = 0.0
        self._first_arrival: float | None = None
        self._cond = threading.Condition()

    @property
    def cameras(self) -> list[str]:
        return list(self.tracks)

    @property
    def full(self) -> bool:
        """``max_groups`` groups were made."""
        return self.max_groups is not None and self.groups >= self.max_groups

    @property
    def finished(self) -> bool:
        """Every camera ended and every frame grouped, or the groups are :attr:`full`."""
        with self._cond:
            return self.full or all(t.ended and not t.pending for t in self.tracks.values())

    def push(self, frame: Frame) -> None:
        """Hand over a camera's frame (``frame.camera`` names the camera)."""
        with self._cond:
            track = self.tracks[frame.camera]
            while (self.max_ahead is not None and not self._released and not track.ended
                   and len(track.pending) >= self.max_ahead):
                self._cond.wait(0.1)
            if track.ended:
                return
            now = self.clock()
            track.stats.received += 1
            if self._first_arrival is None:
                self._first_arrival = now
            if self.mode == "index" and track.last_index is not None \
                    and frame.index <= track.last_index:
                track.stats.duplicates += 1
                return
            track.last_index = frame.index
            track.pending.append((frame, now))
            self._cond.notify_all()

    def end(self, camera: str, reason: str = "ended") -> None:
        """No more frames from ``camera``: it ended, or was lost (``reason`` says how)."""
        with self._cond:
            track = self.tracks[camera]
            if not track.ended:
                track.ended = True
                track.stats.ended = reason
            self._cond.notify_all()

    def release(self) -> None:
        """Let every :meth:`push` through from now on (``max_ahead`` no longer applies)."""
        with self._cond:
            self._released = True
            self._cond.notify_all()

    def wait(self, timeout: float) -> None:
        """Block until a frame or an end arrives, or ``timeout`` seconds pass."""
        with self._cond:
            self._cond.wait(timeout)

    def pop_ready(self) -> list[Group]:
        """The groups that are complete now, in order."""
        out = []
        with self._cond:
            now = self.clock()
            while self._ready(now):
                out.append(self._emit())
            if out:
                self._cond.notify_all()  # pushers waiting for room
        return out

    def close(self) -> None:
        """End every camera and forget the frames not yet grouped (they are not counted)."""
        with self._cond:
            self._released = True
            for track in self.tracks.values():
                track.stats.received -= len(track.pending)
                track.pending.clear()
                if not track.ended:
                    track.ended = True
                    track.stats.ended = "ended"
            self._cond.notify_all()

    def flush(self) -> list[Group]:
        """End every camera and return all the groups left."""
        for name in self.tracks:
            self.end(name)
        return self.pop_ready()

    def report(self) -> SyncReport:
        with self._cond:
            return SyncReport(self.mode, self.rate, self.groups,
                              [t.finish() for t in self.tracks.values()])

    # Internals (hold the lock) --------------------------------------------------
    def _key(self, frame: Frame) -> float:
        return frame.timestamp if self.mode == "time" else float(frame.index)

    def _edge(self) -> float:
        """Frames at or beyond this key belong to later slots."""
        assert self._slot is not None
        return self._slot + self.half if self.mode == "time" else self._slot + 1

    def _ready(self, now: float) -> bool:
        tracks = list(self.tracks.values())
        if self.full or not any(t.pending for t in tracks):
            return False
        if self._slot is None and not self._start(tracks, now):
            return False
        edge = self._edge()
        past = [self._arrival_past(t, edge) for t in tracks]
        if all(t.ended or arrival is not None for t, arrival in zip(tracks, past, strict=True)):
            return True
        # Give up on a stalled camera max_wait after another camera's frame for a later
        # slot arrived.
        arrivals = [a for a in past if a is not None]
        return bool(arrivals) and now - min(arrivals) > self.max_wait

    def _arrival_past(self, track: _Track, edge: float) -> float | None:
        """Wall-clock arrival of ``track``'s first frame at or beyond ``edge``, if any."""
        for frame, arrival in track.pending:
            if self._key(frame) >= edge:
                return arrival
        return None

    def _start(self, tracks: list[_Track], now: float) -> bool:
        """Lay the first slot once every camera has sent a frame (or ``max_wait`` passed)."""
        assert self._first_arrival is not None
        if not all(t.pending or t.ended for t in tracks) and \
                now - self._first_arrival <= self.max_wait:
            return False
        firsts = [self._key(t.pending[0][0]) for t in tracks if t.pending]
        self._slot = max(firsts)
        self._origin = self._slot
        low = self._slot - self.half if self.mode == "time" else self._slot
        for track in tracks:
            while track.pending and self._key(track.pending[0][0]) < low:
                track.pending.popleft()
                track.stats.preroll += 1
        return True

    def _emit(self) -> Group:
        assert self._slot is not None
        slot = self._slot
        low, high = (slot - self.half, slot + self.half) if self.mode == "time" \
            else (slot, slot + 1)
        frames: dict[str, Frame | None] = {}
        matched = []
        gone = []
        arrival = math.inf
        index = self.groups
        elapsed = (slot - self._origin) if self.mode == "time" \
            else (slot - self._origin) * self.period
        for track in self.tracks.values():
            stats = track.stats
            while track.pending and self._key(track.pending[0][0]) < low:
                track.pending.popleft()
                stats.duplicates += 1
            candidates = []
            while track.pending and self._key(track.pending[0][0]) < high:
                frame, came = track.pending.popleft()
                candidates.append(frame)
                arrival = min(arrival, came)
            if not candidates:
                frames[track.name] = None
                if not track.ended or track.pending:
                    stats.drops += 1
                else:
                    gone.append(track.name)
                continue
            if math.isnan(track.first_t):
                track.first_t = candidates[0].timestamp
            track.last_t = candidates[-1].timestamp
            track.consumed += len(candidates)
            best = min(candidates, key=lambda f: abs(self._key(f) - slot))
            stats.duplicates += len(candidates) - 1
            stats.matched += 1
            stats.last_group = index
            frames[track.name] = best
            matched.append(best.timestamp)
            if self.mode == "time":
                track.add(elapsed, best.timestamp - slot)
        if self.mode == "time":
            self._slot = (sum(matched) / len(matched) if matched else slot) + self.period
        else:
            self._slot = slot + 1
        self.groups += 1
        return Group(index, elapsed, frames, arrival if matched else math.nan, frozenset(gone))

