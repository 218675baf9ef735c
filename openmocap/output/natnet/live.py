"""The application's switch "Stream to NatNet clients": a :class:`NatNetServer` fed by a
live :class:`~openmocap.session.Session`, frame by frame, as ``capture --natnet`` feeds it.

:class:`LiveNatNet` holds no Qt. The session's GUI thread starts and stops it; the
session's capture thread hands it every processed frame (:meth:`LiveNatNet.submit`: the
markers with the session's names, the bodies it solved against and their poses, and the
solver's per-marker assignment). The server sends at once on a non-blocking socket or
queues (dropping the oldest frame when full): the capture never waits for a client.
When the bodies or the markers' names change, the next frame brings a new model (the
clients asking for the model definitions get it, and that frame says the model changed).
Nothing a frame holds can stop the capture: a failure is said once and the frames stop.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from openmocap.errors import InputError
from openmocap.types import Markers3D

# The server (and the capture pipeline it imports) is loaded when serving starts: the
# session, and the window over it, start without it.
if TYPE_CHECKING:
    from openmocap.output.natnet.protocol import FrameEncoder
    from openmocap.output.natnet.server import NatNetServer

DEFAULT_COMMAND_PORT = 1510
DEFAULT_DATA_PORT = 1511

_PORT_NAMES = {"--port-command": "NatNet command port", "--port-data": "NatNet data port",
               "--host": "NatNet host", "--multicast": "NatNet multicast group"}


@dataclass(frozen=True)
class NatNetStatus:
    """What the switch is doing: ``serving`` on ``host`` and its two UDP ports (by unicast
    to each client, or to ``multicast``); ``clients`` connected now; frames ``submitted``
    by the capture, ``frames_sent`` (to one client at least), ``dropped`` from a full
    queue, sends ``refused`` by the kernel; ``error`` the failure that stopped the frames
    (None when none)."""

    serving: bool = False
    host: str = ""
    command_port: int = 0
    data_port: int = 0
    multicast: str | None = None
    clients: int = 0
    submitted: int = 0
    frames_sent: int = 0
    dropped: int = 0
    refused: int = 0
    error: str | None = None


def _same(a: Sequence[object], b: Sequence[object]) -> bool:
    """The same objects in the same order (bodies: a changed set is a new list)."""
    return len(a) == len(b) and all(x is y for x, y in zip(a, b, strict=True))


def _encoder(bodies: Sequence, m_per_unit: float, names: Sequence[str]) -> FrameEncoder:
    """An encoder of ``bodies`` (the solver's marker order) that knows ``names``."""
    from openmocap.output.natnet.protocol import FrameEncoder

    encoder = FrameEncoder(list(bodies), m_per_unit, [m for b in bodies for m in b.markers])
    encoder.declare(list(names))
    return encoder


class LiveNatNet:
    """A session's NatNet server (see the module's description).

    ``say(level, text)`` tells the operator (the session's messages); ``hidden`` is a
    marker name never served (the session's placeholder column).
    """

    def __init__(self, say: Callable[[str, str], None] | None = None,
                 hidden: str | None = None) -> None:
        self._say = say or (lambda level, text: None)
        self._hidden = hidden
        self._lock = threading.Lock()
        self._server: NatNetServer | None = None
        self._bodies: Sequence = ()
        self._error: str | None = None
        self._last = NatNetStatus()

    @property
    def serving(self) -> bool:
        return self._server is not None

    def start(self, *, host: str = "127.0.0.1", command_port: int = DEFAULT_COMMAND_PORT,
              data_port: int = DEFAULT_DATA_PORT, multicast: str | None = None,
              m_per_unit: float = 0.001, bodies: Sequence = (),
              names: Sequence[str] = ()) -> NatNetStatus:
        """Bind the ports and serve (a server already serving is stopped first). The
        model starts with ``bodies`` and the marker ``names`` known now; ``m_per_unit``
        converts the markers' units to metres. An :class:`InputError` (one line: a port in
        use, a bad address) starts nothing."""
        from openmocap.output.natnet.server import NatNetServer

        self.stop()
        names = [n for n in names if n != self._hidden]
        try:
            server = NatNetServer(_encoder(bodies, m_per_unit, names), host=host,
                                  command_port=command_port, data_port=data_port,
                                  multicast_group=multicast)
            server.start()
        except InputError as err:  # "--port-command 1510" -> "NatNet command port 1510"
            flag, _, rest = err.where.partition(" ")
            where = " ".join(filter(None, (_PORT_NAMES.get(flag, flag), rest)))
            raise InputError(where, err.problem) from None
        with self._lock:
            self._server, self._bodies, self._error = server, tuple(bodies), None
        return self.status

    def stop(self) -> NatNetStatus | None:
        """Stop serving (what is queued is sent first, for up to 1 s) and free the ports;
        the last status, or None when nothing was served."""
        with self._lock:
            server, self._server = self._server, None
        if server is None:
            return None
        server.close(timeout=1.0)
        self._last = self._status_of(server, False)
        return self._last

    @property
    def status(self) -> NatNetStatus:
        """Serving or not, the clients connected, the frames sent and lost."""
        server = self._server
        return self._last if server is None else self._status_of(server, True)

    def _status_of(self, server: NatNetServer, serving: bool) -> NatNetStatus:
        stats = server.stats
        return NatNetStatus(serving, server.host, server.command_port, server.data_port,
                            server.multicast_group, len(server.clients) if serving else 0,
                            stats.submitted, stats.frames_sent, stats.dropped, stats.refused,
                            self._error)

    def submit(self, index: int, markers: Markers3D, rate: float, m_per_unit: float,
               bodies: Sequence = (), poses: object | None = None,
               assigned: np.ndarray | None = None) -> None:
        """Serve frame ``index`` (the capture thread, every processed frame): ``markers``
        in calibration units (``m_per_unit`` metres each), ``poses`` (a BodyPoses of
        ``bodies``, mm) and ``assigned`` (per marker, the solver's marker index or -1)
        from the body solver; ``rate`` frames per second. Never raises, never waits."""
        server = self._server
        if server is None or self._error is not None:
            return
        from openmocap.output.natnet.server import make_frame  # loaded: a server runs

        try:
            names = list(markers.names)
            if self._hidden is not None and self._hidden in names:
                keep = [i for i, n in enumerate(names) if n != self._hidden]
                names = [names[i] for i in keep]
                markers = Markers3D(names, markers.xyz[keep], markers.residual[keep],
                                    markers.cameras[keep])
                assigned = None if assigned is None else np.asarray(assigned)[keep]
            known = server.encoder.names
            if not _same(bodies, self._bodies) or known[:len(names)] != names[:len(known)]:
                # new bodies, or columns renamed: a new model from this frame on
                encoder = _encoder(bodies, m_per_unit, names)
                encoder.changed = True
                server.set_encoder(encoder)
                self._bodies = tuple(bodies)
            if server.encoder.m_per_unit != m_per_unit:  # a new calibration's units
                server.encoder.m_per_unit = float(m_per_unit)
            server.submit(make_frame(index, markers, rate, math.nan, poses, assigned))
        except Exception as err:  # the capture goes on; the operator is told once
            self._error = f"NatNet: frames no longer sent ({type(err).__name__}: {err})"
            self._say("error", self._error)
