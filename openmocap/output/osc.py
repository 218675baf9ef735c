"""Live marker streaming over OSC (Open Sound Control) on UDP, with python-osc.

Each frame goes out as one OSC bundle (time tag "immediately") holding::

    /openmocap/frame  INDEX(int) TIME(float, s; -1 if unknown) COUNT(int)
    /openmocap/marker NAME(str) X(float) Y(float) Z(float)     one per marker seen
    /openmocap/body   NAME(str) ID(int) X Y Z(float, mm) QX QY QZ QW(float)
                      RESIDUAL(float, mm) MARKERS(int) TRACKED(int, 1 or 0)
                                                             one per rigid body, if any

Coordinates are in the calibration's units (mm by default), world axes (Z
up); markers missing in the frame are not sent. Rigid bodies (``poses``, a
:class:`~openmocap.bodies.model.BodyPoses`) come after the markers, every defined body
in every frame: the pivot's position in mm, the rotation body -> world (scalar last),
the mean marker residual and the number of markers used; a body not tracked is sent
with ``TRACKED`` 0, at the origin with the identity rotation and residual 0. A receiver
that handles the messages one by one needs nothing else: OSC servers (python-osc's among
them) dispatch a bundle's messages in order.

:class:`OSCStreamer` is a ``Core.run`` ``on_frame(i, markers, views)``
callback that never blocks: it puts the frame in a small bounded queue and
returns; a sender thread builds and sends the packets. When the queue is full
(the network or the receiver cannot keep up) the oldest waiting frame is
dropped, so a live view stays current; a send that fails (no receiver, no
route) is counted and skipped. Losing the receiver never slows or stops the
capture.
"""

from __future__ import annotations

import math
import queue
import socket
import struct
import threading
from dataclasses import dataclass

import numpy as np
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder
from pythonosc.udp_client import UDPClient

from openmocap.errors import InputError
from openmocap.types import CameraView, Markers3D

DEFAULT_HOST = "localhost"
DEFAULT_PORT = 9000
QUEUE_FRAMES = 8
_BODY_VALUES = np.dtype([("id", ">i4"), ("pose", ">f4", (8,)), ("markers", ">i4"),
                         ("tracked", ">i4")])
"""A body message's arguments after its name: id, x y z qx qy qz qw residual, markers,
tracked (big-endian, as OSC)."""
_BODY_BYTES = _BODY_VALUES.itemsize
_STOP = object()


@dataclass
class StreamStats:
    """Frames handed to the streamer, sent, dropped for want of room, and failed sends."""

    queued: int = 0
    sent: int = 0
    dropped: int = 0
    failed: int = 0


def _pose_rows(poses) -> list[tuple]:  # noqa: ANN001 - a BodyPoses or None
    """Per body: name, id, x, y, z, qx, qy, qz, qw, residual, markers, tracked (an
    untracked body at the origin, identity rotation, residual 0)."""
    if poses is None:
        return []
    tracked = np.asarray(poses.tracked, bool)
    position = np.where(tracked[:, None], np.asarray(poses.position, np.float64), 0.0)
    quaternion = np.where(tracked[:, None], np.asarray(poses.quaternion, np.float64),
                          [0.0, 0.0, 0.0, 1.0])
    residual = np.where(tracked, np.asarray(poses.residual, np.float64), 0.0)
    return [(name, int(i), *p, *q, float(r), int(m), int(t)) for name, i, p, q, r, m, t in zip(
        poses.names, np.asarray(poses.ids).tolist(), position.tolist(), quaternion.tolist(),
        residual.tolist(), np.asarray(poses.markers).tolist(), tracked.tolist(), strict=True)]


_BODY_TYPES = "si" + "f" * 8 + "ii"


def frame_bundle(index: int, time: float, names: list[str], xyz: np.ndarray,
                 prefix: str = "/openmocap", poses=None):  # noqa: ANN001 # -> OscBundle
    """The OSC bundle of one frame, built message by message with python-osc: ``xyz``
    (m, 3), NaN rows are left out; ``poses`` a BodyPoses (None: no bodies).
    (:class:`FrameEncoder` makes the same bytes faster.)"""
    seen = np.flatnonzero(np.isfinite(xyz).all(axis=1))
    bundle = OscBundleBuilder(IMMEDIATELY)
    frame = OscMessageBuilder(f"{prefix}/frame")
    frame.add_arg(int(index), OscMessageBuilder.ARG_TYPE_INT)
    frame.add_arg(float(time), OscMessageBuilder.ARG_TYPE_FLOAT)
    frame.add_arg(len(seen), OscMessageBuilder.ARG_TYPE_INT)
    bundle.add_content(frame.build())
    address = f"{prefix}/marker"
    for k, (x, y, z) in zip(seen.tolist(), xyz[seen].tolist(), strict=True):
        message = OscMessageBuilder(address)
        message.add_arg(names[k], OscMessageBuilder.ARG_TYPE_STRING)
        for value in (x, y, z):
            message.add_arg(value, OscMessageBuilder.ARG_TYPE_FLOAT)
        bundle.add_content(message.build())
    for row in _pose_rows(poses):
        message = OscMessageBuilder(f"{prefix}/body")
        for kind, value in zip(_BODY_TYPES, row, strict=True):
            message.add_arg(value, kind)
        bundle.add_content(message.build())
    return bundle.build()


class _Packet:
    """Datagram bytes in the form python-osc's clients send (``content.dgram``)."""

    def __init__(self, dgram: bytes) -> None:
        self.dgram = dgram


class FrameEncoder:
    """Encodes frames to the bytes of :func:`frame_bundle`, fast enough for any rig.

    Each message is built once by python-osc with zero arguments, and only
    its numbers change per frame: building hundreds of OSC messages per frame
    in Python would hold the interpreter lock long enough to delay the
    capture thread.
    """

    def __init__(self, prefix: str = "/openmocap") -> None:
        self.prefix = prefix
        frame = OscMessageBuilder(f"{prefix}/frame")
        frame.add_arg(0, OscMessageBuilder.ARG_TYPE_INT)
        frame.add_arg(0.0, OscMessageBuilder.ARG_TYPE_FLOAT)
        frame.add_arg(0, OscMessageBuilder.ARG_TYPE_INT)
        dgram = frame.build().dgram
        self._frame_head = struct.pack(">i", len(dgram)) + dgram[:-12]
        self._bundle_head = OscBundleBuilder(IMMEDIATELY).build().dgram
        self._markers: dict[str, bytes] = {}
        self._bodies: dict[str, bytes] = {}

    def _marker_head(self, name: str) -> bytes:
        head = self._markers.get(name)
        if head is None:
            message = OscMessageBuilder(f"{self.prefix}/marker")
            message.add_arg(name, OscMessageBuilder.ARG_TYPE_STRING)
            for _ in range(3):
                message.add_arg(0.0, OscMessageBuilder.ARG_TYPE_FLOAT)
            dgram = message.build().dgram
            head = self._markers[name] = struct.pack(">i", len(dgram)) + dgram[:-12]
        return head

    def _body_head(self, name: str) -> bytes:
        head = self._bodies.get(name)
        if head is None:
            message = OscMessageBuilder(f"{self.prefix}/body")
            for kind, value in zip(_BODY_TYPES, (name, 0, *[0.0] * 8, 0, 0), strict=True):
                message.add_arg(value, kind)
            dgram = message.build().dgram
            head = self._bodies[name] = struct.pack(">i", len(dgram)) + dgram[:-_BODY_BYTES]
        return head

    def encode(self, index: int, time: float, names: list[str], xyz: np.ndarray,
               poses=None) -> bytes:  # noqa: ANN001 - a BodyPoses or None
        """The datagram of one frame: ``xyz`` (m, 3), NaN rows are left out; ``poses`` a
        BodyPoses (None: no bodies)."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        seen = np.flatnonzero(np.isfinite(xyz).all(axis=1))
        floats = xyz[seen].astype(">f4").tobytes()
        parts = [self._bundle_head, self._frame_head,
                 struct.pack(">ifi", int(index), float(time), len(seen))]
        for j, k in enumerate(seen.tolist()):
            parts.append(self._marker_head(names[k]))
            parts.append(floats[12 * j:12 * j + 12])
        rows = _pose_rows(poses)
        if rows:
            values = np.zeros(len(rows), _BODY_VALUES)
            values["id"] = [r[1] for r in rows]
            values["pose"] = [r[2:10] for r in rows]
            values["markers"] = [r[10] for r in rows]
            values["tracked"] = [r[11] for r in rows]
            packed = values.tobytes()
            for k, row in enumerate(rows):
                parts.append(self._body_head(row[0]))
                parts.append(packed[_BODY_BYTES * k:_BODY_BYTES * (k + 1)])
        return b"".join(parts)


def _resolve(host: str, port: int) -> tuple[str, socket.AddressFamily]:
    """The address to send to, IPv4 first (``localhost`` may also name ``::1``, where an
    IPv4-only receiver would hear nothing)."""
    if not 0 < port < 65536:
        raise InputError("--osc", f"port must be 1-65535, got {port}")
    try:
        found = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except socket.gaierror as err:
        raise InputError("--osc", f"cannot resolve host {host!r}: {err.strerror}") from None
    found.sort(key=lambda info: info[0] != socket.AF_INET)
    family, _, _, _, address = found[0]
    return str(address[0]), family


class OSCStreamer:
    """Streams every frame's markers to ``host:port`` from its own thread.

    Call it as ``streamer(i, markers, views)`` (the ``Core.run`` ``on_frame``
    signature) or :meth:`send`; :meth:`close` stops the thread (also on
    leaving a ``with`` block). ``client`` replaces the UDP client (anything
    with ``send(packet)``), for tests and other transports. ``stats`` counts
    what happened to the frames.
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        queue_frames: int = QUEUE_FRAMES,
        prefix: str = "/openmocap",
        rate: float | None = None,
        client: object | None = None,
    ) -> None:
        if queue_frames < 1:
            raise ValueError(f"queue_frames must be at least 1, got {queue_frames}")
        self.host, self.port, self.prefix, self.rate = host, int(port), prefix, rate
        if client is None:
            address, family = _resolve(host, self.port)
            client = UDPClient(address, self.port, family=family)
        self.client = client
        self.encoder = FrameEncoder(prefix)
        self.stats = StreamStats()
        self._queue: queue.Queue = queue.Queue(maxsize=queue_frames)
        self._lock = threading.Lock()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="osc-sender", daemon=True)
        self._thread.start()

    def __call__(self, index: int, markers: Markers3D,
                 views: list[CameraView] | None = None, poses=None) -> None:  # noqa: ANN001
        time = views[0].timestamp if views else math.nan
        self.send(index, markers, time, poses)

    def send(self, index: int, markers: Markers3D, time: float = math.nan,
             poses=None) -> None:  # noqa: ANN001 - a BodyPoses or None
        """Queue frame ``index`` (at ``time`` s: default ``index / rate``, or -1 without a
        rate), with its bodies' ``poses`` if any, for sending; returns at once, dropping the
        oldest waiting frame if need be."""
        if self._closed:
            return
        if math.isnan(time):
            time = index / self.rate if self.rate else -1.0
        item = (int(index), float(time), markers.names, np.array(markers.xyz, dtype=np.float64),
                poses)
        with self._lock:
            self.stats.queued += 1
            self._put_dropping_oldest(item)

    def _put_dropping_oldest(self, item: object) -> None:
        """Queue ``item`` now, dropping the oldest frames to make room (hold the lock)."""
        while True:
            try:
                self._queue.put_nowait(item)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self.stats.dropped += 1
                except queue.Empty:
                    pass

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            index, time, names, xyz, poses = item
            try:
                self.client.send(_Packet(self.encoder.encode(index, time, names, xyz, poses)))
            except Exception:  # a lost receiver or a bad frame must not end the stream
                self.stats.failed += 1
            else:
                self.stats.sent += 1

    def close(self, timeout: float = 1.0) -> None:
        """Send what is queued (for up to ``timeout`` s), then stop the thread."""
        if self._closed:
            return
        self._closed = True
        try:
            self._queue.put(_STOP, timeout=timeout)
        except queue.Full:  # the sender is stuck: give up the waiting frames
            with self._lock:
                self._put_dropping_oldest(_STOP)
        self._thread.join(timeout)
        close = getattr(self.client, "close", None)
        if close is not None and not self._thread.is_alive():
            close()

    @property
    def alive(self) -> bool:
        """Whether the sender thread runs."""
        return self._thread.is_alive()

    def __enter__(self) -> OSCStreamer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
