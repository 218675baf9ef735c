"""A NatNet server: what Motive serves, for the clients people already run (ROS drivers,
Crazyswarm2, Unity and Unreal plug-ins, MATLAB, Python clients).

Two UDP sockets:

- the **command port** (1510 by default) answers a connect (ping) with the server
  description, a model-definition request with the model definitions, a frame request
  with the latest frame, ``Bitstream`` commands with the version it speaks (4.1), and
  notes each client's keep-alives; a disconnect message forgets the client, and so does
  :attr:`NatNetServer.client_timeout` seconds of silence. Anything else -- an unknown
  message, a packet whose header does not match its length, a flood -- is counted in
  :attr:`ServerStats.malformed` or ``ignored`` and otherwise ignored: never answered, so
  the port cannot be used to reflect traffic at someone else.
- the **data port** (1511) sends each frame: by unicast to every connected client (the
  default; to the address its connect came from, where NatNet clients listen in
  unicast), or, opt-in, to one multicast group (then the socket binds an ephemeral port,
  so that local clients may bind the data port to listen).

Sending never blocks the capture: the data socket is non-blocking, and a send the
kernel refuses (a client whose socket buffer is full, an unreachable address) is counted
and skipped, never waited for. :meth:`NatNetServer.submit` sends the frame at once, from
the capture's thread (encoding 50 markers and 3 bodies takes ~0.2 ms), when no frame is
waiting and the sender thread is idle (``inline``, the default: a hand-over to another
thread costs milliseconds of waiting for the interpreter lock while a live pipeline
runs); otherwise it puts the frame in a bounded queue that a sender thread empties.
When the queue is full the oldest waiting frame is dropped (counted).

A take served "as fast as clients can take them" (``paced``) waits instead for the
clients' keep-alives: each NatNet client sends one after each packet it reads, so each
connected client has a few frames of credit, refilled by what it sends; a client silent
for :data:`PACE_SILENCE_S` is not waited for.
"""

from __future__ import annotations

import contextlib
import errno
import ipaddress
import math
import queue
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from openmocap.errors import InputError
from openmocap.output.natnet import protocol as nn

DEFAULT_COMMAND_PORT = 1510
DEFAULT_DATA_PORT = 1511
QUEUE_FRAMES = 16
CLIENT_TIMEOUT_S = 10.0
"""A client that sends nothing for this long is forgotten (NatNet clients keep alive)."""
PACE_WINDOW = 4
"""Frames a paced take may send to a client ahead of its keep-alives."""
PACE_SILENCE_S = 0.5
"""A paced take does not wait for a client silent for this long."""
RECEIVE_BYTES = 2048
_STOP = object()


@dataclass
class Client:
    """One connected client: where it listens, when it last spoke, what it was sent."""

    address: tuple[str, int]
    connected: float
    last_seen: float
    credit: int = PACE_WINDOW
    sent: int = 0
    refused: int = 0


@dataclass
class ServerStats:
    """What the server did: frames submitted, dropped from the queue, sent (packets),
    refused by the kernel, and command packets answered, ignored or malformed."""

    submitted: int = 0
    dropped: int = 0
    frames_sent: int = 0
    packets_sent: int = 0
    refused: int = 0
    too_large: int = 0
    commands: int = 0
    ignored: int = 0
    malformed: int = 0
    connects: int = 0
    disconnects: int = 0
    timeouts: int = 0


@dataclass
class Frame:
    """One frame handed to the server (copied: the capture may reuse its arrays).

    ``xyz`` (M, 3) in the markers' units, NaN where missing; ``poses`` a BodyPoses or
    None; ``assigned`` (M,) the body solver's marker index per marker, or None;
    ``arrival`` when the frame's camera data reached the host (``time.monotonic()`` s;
    NaN: unknown, the frame's encoding time is used); ``timestamp`` the frame's time, s.
    """

    index: int
    names: list[str]
    xyz: np.ndarray
    timestamp: float
    arrival: float = math.nan
    poses: object | None = None
    assigned: np.ndarray | None = None
    submitted: float = field(default_factory=time.monotonic)


def check_multicast_group(group: str) -> str:
    """``group`` if it is an IPv4 multicast address (224.0.0.0/4), else :class:`InputError`."""
    try:
        address = ipaddress.IPv4Address(group)
    except ValueError:
        raise InputError("--multicast", f"{group!r} is not an IPv4 address") from None
    if not address.is_multicast:
        raise InputError("--multicast", f"{group} is not a multicast group (224.0.0.0/4)")
    return str(address)


def _bind(sock: socket.socket, host: str, port: int, flag: str) -> None:
    """Bind ``sock``, or one line naming the port: in use, or not ours to take."""
    try:
        sock.bind((host, port))
    except OSError as err:
        sock.close()
        if err.errno == errno.EADDRINUSE:
            raise InputError(f"{flag} {port}", "the UDP port is in use (another NatNet "
                                               "server, or Motive, on this host?)") from None
        if err.errno in (errno.EACCES, errno.EPERM):
            raise InputError(f"{flag} {port}", "no permission to use the port") from None
        if err.errno == errno.EADDRNOTAVAIL:
            raise InputError("--host", f"{host} is not an address of this host") from None
        raise InputError(f"{flag} {port}", err.strerror or str(err)) from None


def multicast_socket(interface: str = "0.0.0.0", ttl: int = 1) -> socket.socket:
    """A UDP socket set up to send to a multicast group: the outgoing ``interface``'s
    address (0.0.0.0: the kernel's choice), ``ttl`` hops (1: this network only), our own
    packets looped back (so that clients on this host hear them too). Nothing is sent."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, int(ttl))
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(interface))
    return sock


class NatNetServer:
    """Serves frames to NatNet clients (see the module's description).

    ``start()`` binds both ports (an :class:`InputError` naming a port in use) and starts
    the command and sender threads; ``submit(frame)`` queues a frame; ``close()`` stops.
    ``encoder`` is the :class:`~openmocap.output.natnet.protocol.FrameEncoder` that makes
    the packets (its model is what clients are told). ``latency`` collects, per frame,
    the time from its arrival to the last of its packets leaving the socket.
    """

    def __init__(self, encoder: nn.FrameEncoder | None = None, *, host: str = "0.0.0.0",
                 command_port: int = DEFAULT_COMMAND_PORT, data_port: int = DEFAULT_DATA_PORT,
                 multicast_group: str | None = None, multicast_interface: str | None = None,
                 multicast_ttl: int = 1, queue_frames: int = QUEUE_FRAMES,
                 client_timeout: float = CLIENT_TIMEOUT_S, paced: bool = False,
                 inline: bool = True) -> None:
        for flag, port in (("--port-command", command_port), ("--port-data", data_port)):
            if not 0 <= port < 65536:
                raise InputError(flag, f"must be 0-65535, got {port}")
        if command_port and command_port == data_port:
            raise InputError("--port-data", f"must differ from the command port {command_port}")
        self.encoder = encoder or nn.FrameEncoder()
        self.host = host
        self.command_port, self.data_port = int(command_port), int(data_port)
        self.multicast_group = None if multicast_group is None else \
            check_multicast_group(multicast_group)
        self.multicast_interface = multicast_interface or (
            host if host not in ("", "0.0.0.0") else "0.0.0.0")
        self.multicast_ttl = int(multicast_ttl)
        self.client_timeout = float(client_timeout)
        self.paced = paced
        self.inline = inline
        self._send_lock = threading.Lock()
        self.stats = ServerStats()
        from openmocap.recording import LatencyStats  # not at import: the CLI's parser

        self.latency = LatencyStats()
        """Per frame: from its arrival (camera data reaching the host) to its last packet
        leaving the socket."""
        self.serve_latency = LatencyStats()
        """Per frame: from its submission (markers and poses ready) to its last packet
        leaving the socket -- the server's own part of :attr:`latency`."""
        self.clients: dict[tuple[str, int], Client] = {}
        self._cond = threading.Condition()
        self._queue: queue.Queue = queue.Queue(maxsize=queue_frames)
        self._command: socket.socket | None = None
        self._data: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._stopping = threading.Event()
        self._model_packet = nn.model_definitions(self.encoder.model)
        self._model = self.encoder.model
        self._last_frame: bytes | None = None

    # life -------------------------------------------------------------------------------

    def start(self) -> NatNetServer:
        """Bind the ports and start serving (the actual ports, if 0 was asked, are in
        :attr:`command_port` and :attr:`data_port`)."""
        return self.bind().serve()

    def bind(self) -> NatNetServer:
        """Bind the ports (an :class:`InputError` naming one in use), not answering yet:
        what clients send waits in the socket until :meth:`serve`."""
        command = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        _bind(command, self.host, self.command_port, "--port-command")
        if self.multicast_group is None:
            data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            try:
                _bind(data, self.host, self.data_port, "--port-data")
            except InputError:
                command.close()
                raise
            self.data_port = data.getsockname()[1]
        else:
            data = multicast_socket(self.multicast_interface, self.multicast_ttl)
            if not self.data_port:
                command.close()
                data.close()
                raise InputError("--port-data", "multicast needs a data port, not 0")
        data.setblocking(False)
        command.settimeout(0.2)
        self.command_port = command.getsockname()[1]
        self._command, self._data = command, data
        return self

    def serve(self) -> NatNetServer:
        """Start answering clients and sending frames (after :meth:`bind`)."""
        self._threads = [threading.Thread(target=self._serve_commands, daemon=True,
                                          name="natnet-commands"),
                         threading.Thread(target=self._send_frames, daemon=True,
                                          name="natnet-sender")]
        for thread in self._threads:
            thread.start()
        return self

    def close(self, timeout: float = 1.0) -> None:
        """Send what is queued (for up to ``timeout`` s), then stop and close the ports."""
        if self._stopping.is_set():
            return
        try:
            self._queue.put(_STOP, timeout=timeout)
        except queue.Full:
            self._put_dropping_oldest(_STOP)
        self._stopping.set()
        with self._cond:
            self._cond.notify_all()
        for thread in self._threads:
            thread.join(timeout)
        for sock in (self._command, self._data):
            if sock is not None:
                sock.close()

    def __enter__(self) -> NatNetServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def alive(self) -> bool:
        """Whether both threads run."""
        return bool(self._threads) and all(t.is_alive() for t in self._threads)

    def destinations(self) -> list[tuple[str, int]]:
        """Where the next frame goes: the multicast group's data port, or every client."""
        if self.multicast_group is not None:
            return [(self.multicast_group, self.data_port)]
        with self._cond:
            return list(self.clients)

    def declare(self, names: Sequence[str]) -> None:
        """Tell the model every marker name now (a take's), before any client asks for it."""
        self.encoder.declare(names)
        self._model = self.encoder.model
        self._model_packet = nn.model_definitions(self._model)

    def set_encoder(self, encoder: nn.FrameEncoder) -> None:
        """Serve ``encoder``'s model from the next frame on (a live session's bodies or
        names changed); clients asking for the model definitions get it at once. Frames
        still queued, made for the old model, are dropped (counted)."""
        with self._send_lock:  # not while a frame is being encoded
            self.encoder = encoder
            self._model = encoder.model
            self._model_packet = nn.model_definitions(encoder.model)
            stop = False
            with contextlib.suppress(queue.Empty):
                while True:
                    if self._queue.get_nowait() is _STOP:
                        stop = True
                    else:
                        self.stats.dropped += 1
            if stop:
                self._put_dropping_oldest(_STOP)

    def server_info(self) -> bytes:
        """The server description packet this server answers a connect with."""
        return nn.server_info(data_port=self.data_port, multicast_group=self.multicast_group)

    # frames -----------------------------------------------------------------------------

    def submit(self, frame: Frame) -> None:
        """Queue ``frame`` for sending. Never blocks, unless the server is ``paced`` (a
        take served as fast as its clients read): then it waits for their keep-alives."""
        if self._stopping.is_set():
            return
        self.stats.submitted += 1
        if not self.paced:
            if self.inline and self._queue.empty() and self._send_lock.acquire(blocking=False):
                try:  # nothing waits and the sender is idle: send now, from here
                    if self._queue.empty():
                        self._send(frame)
                        return
                finally:
                    self._send_lock.release()
            self._put_dropping_oldest(frame)
            return
        self._wait_for_credit()
        while not self._stopping.is_set():
            try:
                self._queue.put(frame, timeout=0.2)
                return
            except queue.Full:
                continue

    def _wait_for_credit(self) -> None:
        with self._cond:
            while not self._stopping.is_set():
                now = time.monotonic()
                waiting = [c for c in self.clients.values()
                           if c.credit <= 0 and now - c.last_seen < PACE_SILENCE_S]
                if not waiting:
                    break
                self._cond.wait(0.05)
            for client in self.clients.values():
                client.credit -= 1

    def wait_for_clients(self, n: int, timeout: float | None = None) -> bool:
        """Wait until ``n`` clients are connected (or ``timeout`` s); whether they are."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while len(self.clients) < n and not self._stopping.is_set():
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cond.wait(0.2 if left is None else min(left, 0.2))
            return len(self.clients) >= n

    def _put_dropping_oldest(self, item: object) -> None:
        while True:
            try:
                self._queue.put_nowait(item)
                return
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    if self._queue.get_nowait() is not _STOP:
                        self.stats.dropped += 1

    def _send_frames(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            with self._send_lock:
                self._send(item)

    def _send(self, item: Frame) -> None:
        """Encode ``item`` and send it to every destination (hold :attr:`_send_lock`)."""
        data = self._data
        assert data is not None
        try:
            packet = self.encoder.encode(
                item.index, item.names, item.xyz, poses=item.poses, assigned=item.assigned,
                timestamp=item.timestamp, mid_exposure=_ticks(item.arrival, item.submitted),
                received=_ticks(item.arrival, item.submitted))
        except nn.PacketError:
            self.stats.too_large += 1
            return
        if self.encoder.model is not self._model:  # new named markers: a new model
            self._model = self.encoder.model
            self._model_packet = nn.model_definitions(self._model)
        self._last_frame = bytes(packet)
        sent = 0
        for address in self.destinations():
            nn.stamp_transmit(packet, time.monotonic_ns())
            try:
                data.sendto(packet, address)
            except OSError:  # a full socket buffer, an unreachable client: skip it
                self.stats.refused += 1
                with self._cond:
                    client = self.clients.get(address)
                    if client is not None:
                        client.refused += 1
                continue
            sent += 1
            with self._cond:
                client = self.clients.get(address)
                if client is not None:
                    client.sent += 1
        self.stats.packets_sent += sent
        if sent:
            self.stats.frames_sent += 1
            now = time.monotonic()
            arrival = item.submitted if math.isnan(item.arrival) else item.arrival
            self.latency.add(now - arrival)
            self.serve_latency.add(now - item.submitted)

    # commands ---------------------------------------------------------------------------

    def _serve_commands(self) -> None:
        command = self._command
        assert command is not None
        last_sweep = time.monotonic()
        while not self._stopping.is_set():
            try:
                packet, address = command.recvfrom(RECEIVE_BYTES)
            except TimeoutError:
                packet = None
            except OSError:
                if self._stopping.is_set():
                    return
                continue  # e.g. an ICMP error reported on the socket: not a request
            now = time.monotonic()
            if packet is not None:
                try:
                    self._answer(packet, address, now)
                except Exception:  # nothing a client sends may stop the server  # noqa: BLE001
                    self.stats.malformed += 1
            if now - last_sweep > 0.5:
                last_sweep = now
                self._forget_silent(now)

    def _forget_silent(self, now: float) -> None:
        with self._cond:
            for address, client in list(self.clients.items()):
                if now - client.last_seen > self.client_timeout:
                    del self.clients[address]
                    self.stats.timeouts += 1
            self._cond.notify_all()

    def _answer(self, packet: bytes, address: tuple[str, int], now: float) -> None:
        try:
            kind, payload = nn.parse_header(packet)
        except nn.PacketError:
            self.stats.malformed += 1
            return
        command = self._command
        assert command is not None
        with self._cond:
            client = self.clients.get(address)
            if client is not None:
                client.last_seen = now
                client.credit = min(client.credit + 1, PACE_WINDOW)
                self._cond.notify_all()
        if kind == nn.NAT_CONNECT:
            self.stats.commands += 1
            command.sendto(self.server_info(), address)  # before any frame reaches it
            if client is None:
                with self._cond:
                    self.clients[address] = Client(address, now, now)
                    self.stats.connects += 1
                    self._cond.notify_all()
        elif kind == nn.NAT_KEEPALIVE:
            pass
        elif client is None:  # requests from clients that did not connect: not answered
            self.stats.ignored += 1
        elif kind == nn.NAT_REQUEST_MODELDEF:
            self.stats.commands += 1
            command.sendto(self._model_packet, address)
        elif kind == nn.NAT_REQUEST_FRAMEOFDATA:
            self.stats.commands += 1
            if self._last_frame is not None:
                command.sendto(self._last_frame, address)
        elif kind == nn.NAT_REQUEST:
            self.stats.commands += 1
            command.sendto(self._request(payload), address)
        elif kind == nn.NAT_DISCONNECT:
            self.stats.disconnects += 1
            with self._cond:
                self.clients.pop(address, None)
                self._cond.notify_all()
        else:
            self.stats.ignored += 1

    def _request(self, payload: bytes) -> bytes:
        """The answer to a ``NAT_REQUEST`` command string."""
        text = payload.split(b"\0", 1)[0].decode("utf-8", "replace").strip()
        name, _, value = text.partition(",")
        if name.lower() == "bitstream":
            if not value:
                return nn.response("Bitstream," + ".".join(map(str, nn.NATNET_VERSION[:2])))
            asked = value.strip().split(".")[:2]
            ok = asked == [str(v) for v in nn.NATNET_VERSION[:2]]
            return nn.response(0 if ok else -1)
        return nn.message(nn.NAT_UNRECOGNIZED_REQUEST)


def _ticks(arrival: float, fallback: float) -> int:
    """``arrival`` (monotonic s; NaN: ``fallback``) in host-clock ticks."""
    return int(round((fallback if math.isnan(arrival) else arrival) * nn.CLOCK_HZ))


def make_frame(index: int, markers, rate: float, arrival: float = math.nan,  # noqa: ANN001
               poses: object | None = None, assigned: Sequence[int] | None = None) -> Frame:
    """A :class:`Frame` of ``markers`` (a Markers3D), copied, at ``index / rate`` s."""
    return Frame(int(index), list(markers.names), np.array(markers.xyz, np.float64),
                 index / rate if rate else 0.0, arrival, poses,
                 None if assigned is None else np.array(assigned, np.int64))
