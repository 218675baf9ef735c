"""``openmocap stream``: markers and rigid bodies, live, to NatNet clients; and the
``--natnet`` options ``capture`` shares.

``stream TAKE`` processes the take (the offline pipeline, as ``process`` does; with
``--bodies``, each frame's poses from the body solver) and serves its frames once
``--clients`` clients are connected: as fast as the clients read them (each NatNet client
sends a keep-alive after each packet it reads), or at the take's rate with
``--realtime``. ``stream --source ...`` runs the live pipeline as ``capture`` does, on the
same cameras, without recording a take, until ``--duration``, ``--frames`` or Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from openmocap.errors import InputError
from openmocap.output.base import MarkerSink
from openmocap.output.natnet.protocol import FrameEncoder
from openmocap.output.natnet.server import (
    DEFAULT_COMMAND_PORT,
    DEFAULT_DATA_PORT,
    NatNetServer,
    make_frame,
)
from openmocap.types import MM_PER_UNIT, Markers3D

EXIT_OK = 0
LIVE_BACKLOG = 2
"""Frames a live stream's pipeline may fall behind its cameras before it skips some: a
pose that waited in a queue is of no use to a drone's controller (capture, which records
every frame anyway, lets its live TRC fall 200 behind)."""


def add_natnet_arguments(parser: argparse.ArgumentParser, *, required: bool = False) -> None:
    """The NatNet server's options (``stream`` and ``capture``)."""
    group = parser.add_argument_group("NatNet server")
    group.add_argument("--natnet", action="store_true", required=required,
                       help="serve markers and rigid bodies to NatNet clients")
    group.add_argument("--bodies", type=Path, default=None, metavar="FILE",
                       help="bodies.toml: rigid bodies to solve and serve (SPEC section 7)")
    group.add_argument("--multicast", default=None, metavar="GROUP",
                       help="send frames to this multicast group (e.g. 239.255.42.99) "
                            "instead of by unicast to each connected client")
    group.add_argument("--multicast-interface", default=None, metavar="ADDRESS",
                       help="the address of the interface multicast goes out of")
    group.add_argument("--host", default="0.0.0.0", metavar="ADDRESS",
                       help="address to serve on (default 0.0.0.0: every interface)")
    group.add_argument("--port-command", type=int, default=DEFAULT_COMMAND_PORT, metavar="N",
                       help=f"NatNet command port (default {DEFAULT_COMMAND_PORT})")
    group.add_argument("--port-data", type=int, default=DEFAULT_DATA_PORT, metavar="N",
                       help=f"NatNet data port (default {DEFAULT_DATA_PORT})")


def add_parser(subparsers: Any) -> None:
    """Add ``stream`` to the ``openmocap`` command."""
    from openmocap.capture_command import SOURCES

    stream = subparsers.add_parser(
        "stream", help="serve markers and rigid bodies live to NatNet clients",
        description="Serve a take's or live cameras' markers and rigid bodies to NatNet "
                    "clients (NatNet 4.1: Motive's protocol; command port 1510, data port "
                    "1511). Positions in metres, the calibration's axes (Z up).")
    stream.add_argument("take", type=Path, nargs="?", default=None, metavar="TAKE",
                        help="take folder to process and serve (or give --source)")
    stream.add_argument("--source", action="append", default=None, metavar="SOURCE",
                        help=f"live camera source, repeatable: {SOURCES}")
    stream.add_argument("--realtime", action="store_true",
                        help="TAKE: serve at the take's rate (default: as fast as the "
                             "clients read)")
    stream.add_argument("--clients", type=int, default=1, metavar="N",
                        help="TAKE: wait for N clients before the first frame (default 1; "
                             "0: start at once)")
    stream.add_argument("--wait", type=float, default=None, metavar="S",
                        help="TAKE: wait at most S seconds for them (default: as long as "
                             "it takes)")
    stream.add_argument("--calibration", type=Path, default=None)
    stream.add_argument("--labels", type=Path, default=None)
    stream.add_argument("--settings", type=Path, default=None, help="settings TOML file")
    stream.add_argument("--preset", default=None, help="'default' or 'thesis'")
    stream.add_argument("--cameras", type=int, default=None,
                        help="--source synthetic: cameras in the rig (default 4)")
    stream.add_argument("--rate", type=float, default=None, help="--source: frame rate, Hz")
    stream.add_argument("--seed", type=int, default=0, help="--source synthetic: seed")
    stream.add_argument("--duration", type=float, default=None,
                        help="--source: seconds to serve (default: until Ctrl-C)")
    stream.add_argument("--frames", type=int, default=None, help="frames to serve")
    stream.add_argument("--max-backlog", type=int, default=LIVE_BACKLOG, metavar="N",
                        help="--source: frames the pipeline may fall behind before it skips "
                             f"to the newest (default {LIVE_BACKLOG})")
    stream.add_argument("--quiet", action="store_true", help="no progress or summary output")
    add_natnet_arguments(stream, required=True)
    stream.set_defaults(func=run_stream)


# the pieces capture shares ------------------------------------------------------------


def open_server(args: argparse.Namespace, m_per_unit: float = 0.001, *,
                paced: bool = False, names: list[str] | None = None, solve: bool = True,
                serve: bool = True) -> tuple[NatNetServer, Any]:
    """A started :class:`NatNetServer` on the ports asked for (an :class:`InputError`
    naming a port in use) serving the bodies of ``--bodies`` (read and checked), and
    their solver (None without bodies, or without ``solve``). ``serve=False`` binds the
    ports only: :meth:`NatNetServer.serve` answers later."""
    bodies: list = []
    solver = None
    if args.bodies is not None:
        from openmocap.bodies.model import read_bodies

        bodies = read_bodies(args.bodies)
        if solve:
            solver = _solver(bodies, getattr(args, "rate", None) or 100.0)
    encoder = FrameEncoder(bodies, m_per_unit,
                           None if solver is None else list(solver.marker_names))
    if names:
        encoder.declare(names)
    server = NatNetServer(encoder, host=args.host, command_port=args.port_command,
                          data_port=args.port_data, multicast_group=args.multicast,
                          multicast_interface=args.multicast_interface, paced=paced)
    server.bind()
    return (server.serve() if serve else server), solver


def _solver(bodies: list, rate: float) -> Any:
    from openmocap.bodies.solve import BodySolver

    return BodySolver(bodies, rate=rate)


class NatNetSink(MarkerSink):
    """A live pipeline's sink that hands each frame (and its bodies' poses) to a server.

    ``feed`` (a :class:`~openmocap.recording.LiveFeed`) gives each frame's take index and
    arrival: ``owns_feed`` when this sink is the pipeline's only one that takes them,
    else it only looks (put it before the writer that takes them, e.g. the live TRC's
    :class:`~openmocap.recording.AlignedWriter`). ``mm_per_unit`` converts the markers
    to mm for the body ``solver``.
    """

    def __init__(self, server: NatNetServer, rate: float, solver: Any = None,
                 mm_per_unit: float = 1.0, feed: Any = None, owns_feed: bool = False) -> None:
        self.server = server
        self.rate = float(rate)
        self.solver = solver
        self.mm_per_unit = float(mm_per_unit)
        self.feed = feed
        self.owns_feed = owns_feed
        self.frames = 0

    def _next(self) -> tuple[int, float]:
        feed = self.feed
        if feed is None:
            return self.frames, math.nan
        if self.owns_feed:
            return feed.next_group()
        with feed.cond:
            return feed.delivered[0] if feed.delivered else (self.frames, math.nan)

    def write(self, markers: Markers3D) -> None:
        index, arrival = self._next()
        poses = assigned = None
        if self.solver is not None:
            xyz = np.asarray(markers.xyz, np.float64) * self.mm_per_unit
            poses, assigned = self.solver.solve(xyz, np.asarray(markers.names))
        self.server.submit(make_frame(index, markers, self.rate, arrival, poses, assigned))
        self.frames += 1
        if self.owns_feed:
            self.feed.written(arrival)


def summary(server: NatNetServer) -> str:
    """One line: what the server sent, to whom, and what it lost."""
    stats = server.stats
    counts = server.latency.counts
    line = (f"natnet: {stats.frames_sent} of {stats.submitted} frames sent ({stats.packets_sent}"
            f" packets, {stats.connects} client(s) connected, {len(server.clients)} at the "
            f"end); {stats.dropped} dropped for a full queue, {stats.refused} sends refused, "
            f"{stats.malformed} malformed and {stats.ignored} ignored command packets")
    if counts.sum():
        p50, p99 = (server.latency.quantile(counts, q) * 1e3 for q in (0.5, 0.99))
        line += f"; arrival to sent p50 {p50:.1f} ms, p99 {p99:.1f} ms"
    return line


# stream -----------------------------------------------------------------------------------


def run_stream(args: argparse.Namespace) -> int:
    def say(message: str) -> None:
        if not args.quiet:
            print(message, file=sys.stderr, flush=True)

    if (args.take is None) == (args.source is None):
        raise InputError("stream", "give a TAKE or --source, not both" if args.take
                         else "give a TAKE to serve or a live --source")
    if args.clients < 0:
        raise InputError("--clients", f"must be 0 or more, got {args.clients}")
    if args.frames is not None and args.frames < 1:
        raise InputError("--frames", f"must be at least 1, got {args.frames}")
    if args.take is not None:
        return _stream_take(args, say)
    return _stream_live(args, say)


def _settings(args: argparse.Namespace):  # -> Settings
    from openmocap.capture_command import _settings as capture_settings

    return capture_settings(args)


def _take_poses(path: Path, bodies: list, n_frames: int) -> list:
    """Every frame's BodyPoses from ``OUT.bodies.csv`` (what ``process --bodies`` wrote)."""
    from openmocap.bodies.csv import read_bodies_csv
    from openmocap.bodies.model import BodyPoses

    rows = read_bodies_csv(path)
    n = len(bodies)
    if len(rows["frame"]) != n_frames * n:
        raise InputError(path, f"{len(rows['frame'])} rows for {n_frames} frames of {n} bodies")

    def column(*keys: str) -> np.ndarray:
        return np.stack([rows[k] for k in keys], -1).reshape(n_frames, n, -1)

    position, quaternion = column("x", "y", "z"), column("qx", "qy", "qz", "qw")
    residual, used = column("residual_mm")[..., 0], column("markers")[..., 0]
    tracked = column("tracked")[..., 0] > 0
    ids = np.array([b.id for b in bodies], np.int64)
    names = tuple(b.name for b in bodies)
    return [BodyPoses(ids, names, position[f], quaternion[f], residual[f],
                      np.nan_to_num(used[f]).astype(np.int64), tracked[f])
            for f in range(n_frames)]


def _stream_take(args: argparse.Namespace, say: Callable[[str], None]) -> int:
    from openmocap.bodies.csv import bodies_csv_path
    from openmocap.output.trc import read_trc
    from openmocap.processing import process_take

    if args.source is not None or args.duration is not None:
        raise InputError("--duration" if args.duration is not None else "--source",
                         "is for live streaming, not a TAKE")
    settings = _settings(args)
    bodies = []
    if args.bodies is not None:
        from openmocap.bodies.model import read_bodies

        bodies = read_bodies(args.bodies)  # bad bodies: one line before any processing
    # the ports first: one in use is said at once, not after the processing; clients
    # that connect meanwhile are answered once the take's model is known
    server, _ = open_server(args, paced=not args.realtime, solve=False, serve=False)
    try:
        with tempfile.TemporaryDirectory(prefix="openmocap-stream-") as folder:
            out = Path(folder) / "take.trc"
            result = process_take(args.take, out, calibration=args.calibration,
                                  labels=args.labels, settings=settings, n_frames=args.frames,
                                  bodies=args.bodies)
            table = read_trc(result.output)
            poses = _take_poses(bodies_csv_path(out), bodies, table.n_frames) \
                if bodies else None
    except BaseException:
        server.close()
        raise
    for warning in result.warnings:
        say(f"stream: warning: {warning}")
    server.encoder.m_per_unit = MM_PER_UNIT.get(table.units, 1.0) / 1000.0
    server.declare(table.names)
    server.serve()
    # process --bodies puts the bodies' markers first, as named columns
    body_markers = [m for b in bodies for m in b.markers]
    columns = np.array([body_markers.index(n) if n in body_markers else -1
                        for n in table.names], np.int64)
    try:
        where = args.multicast or f"{args.host} (unicast)"
        say(f"stream: {table.n_frames} frames of {len(table.names)} markers and "
            f"{len(bodies)} bodies ready; NatNet on udp {server.command_port} (commands) and "
            f"{server.data_port} (data), {where}")
        if args.clients:
            say(f"stream: waiting for {args.clients} NatNet client(s)")
            if not server.wait_for_clients(args.clients, args.wait):
                say(f"stream: {len(server.clients)} client(s) after {args.wait:g} s; "
                    "serving anyway")
        with _stop_on_interrupt() as stopped:
            start = time.monotonic()
            for i, xyz in enumerate(table.xyz):
                if stopped():
                    break
                if args.realtime:
                    wait = start + i / table.rate - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                assigned = np.where(np.isfinite(xyz).all(axis=1), columns, -1)
                markers = Markers3D(table.names, xyz, np.full(len(xyz), np.nan),
                                    np.zeros((len(xyz), 0), bool))
                server.submit(make_frame(i, markers, table.rate, time.monotonic(),
                                         None if poses is None else poses[i], assigned))
    finally:
        server.close(timeout=2.0)
    say(summary(server))
    return EXIT_OK


@contextlib.contextmanager
def _stop_on_interrupt() -> Iterator[Callable[[], bool]]:
    """First Ctrl-C ends the stream after the frame being sent; a second one aborts."""
    presses: list[int] = []

    def handler(signum: int, frame: object) -> None:
        presses.append(signum)
        if len(presses) > 1:
            raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGINT, handler)
    except ValueError:  # not the main thread
        yield lambda: False
        return
    try:
        yield lambda: bool(presses)
    finally:
        signal.signal(signal.SIGINT, previous)


def _stream_live(args: argparse.Namespace, say: Callable[[str], None]) -> int:
    from openmocap.capture_command import _interrupt_stops, _open_rig
    from openmocap.core import Core, warm_up
    from openmocap.recording import LiveCapture

    if args.realtime or args.clients != 1 or args.wait is not None:
        say("stream: --realtime, --clients and --wait are for a TAKE; a live source is "
            "served as it comes")
    for flag, value in (("--duration", args.duration), ("--rate", args.rate)):
        if value is not None and not value > 0:
            raise InputError(flag, f"must be positive, got {value}")
    if args.max_backlog < 1:
        raise InputError("--max-backlog", f"must be at least 1, got {args.max_backlog}")
    if args.cameras is not None and args.cameras < 1:
        raise InputError("--cameras", f"must be at least 1, got {args.cameras}")
    for name in ("size", "exposure", "v100_config", "product_id", "v100_threshold"):
        setattr(args, name, None)
    settings = _settings(args)
    sources = args.source
    if sources == ["synthetic"] and (args.calibration or args.labels):
        raise InputError("--calibration", "the synthetic rig uses its own calibration")
    rig = _open_rig(args, sources, time.perf_counter())
    try:
        if rig.calibration is None or len(rig.cameras) < 2:
            raise InputError("--calibration" if rig.calibration is None else "--source",
                             "live streaming needs a calibration and at least 2 cameras")
        rate = args.rate or rig.cameras[0].rate
        args.rate = rate
        mm = MM_PER_UNIT.get(rig.calibration.units, 1.0)
        server, solver = open_server(args, mm / 1000.0)
    except BaseException:
        rig.close()
        raise
    try:
        capture = LiveCapture(rig.cameras, None, rate, mode=rig.mode, duration=args.duration,
                              max_frames=args.frames, live=True, on_event=say,
                              live_backlog=args.max_backlog)
        core = Core(capture.feeds, rig.calibration, rig.labels, settings,
                    str(args.calibration or "the synthetic rig"),
                    str(args.labels or "the synthetic rig"))
        warm_up(core.settings, rig.cameras)
        sink = NatNetSink(server, rate, solver, mm, capture.feed, owns_feed=True)
        say(f"stream: {len(rig.cameras)} cameras at {rate:g} Hz; NatNet on udp "
            f"{server.command_port} (commands) and {server.data_port} (data); Ctrl-C stops")
        with _interrupt_stops(capture.stop, say):
            try:
                capture.start()
                core.run([sink], keep_partial=True)
                while not capture.wait(0.2):
                    pass
            finally:
                capture.finish()
    finally:
        server.close(timeout=2.0)
        rig.close()
    say(summary(server))
    return EXIT_OK


class CaptureNatNet:
    """``capture --natnet``: a NatNet server fed by the live pipeline, beside the live TRC
    (nothing when ``args.natnet`` is not given). :meth:`open` starts it."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.server: NatNetServer | None = None
        self.solver = None
        self.rate = 100.0
        self.mm = 1.0

    def open(self, calibration: Any, rate: float, live: bool) -> None:
        """Start the server (if ``--natnet``): ``live`` says the live pipeline runs."""
        if not getattr(self.args, "natnet", False):
            return
        if not live:
            raise InputError("--natnet", "needs the live pipeline: a calibration, 2 or more "
                                         "cameras, and no --no-live")
        self.rate = float(rate)
        self.mm = MM_PER_UNIT.get(calibration.units, 1.0)
        self.args.rate = self.rate
        self.server, self.solver = open_server(self.args, self.mm / 1000.0)

    def sinks(self, feed: Any) -> list[MarkerSink]:
        """The sink to put before the live TRC's writer (which takes the feed's groups)."""
        if self.server is None:
            return []
        return [NatNetSink(self.server, self.rate, self.solver, self.mm, feed)]

    def close(self, say: Callable[[str], None] | None = None) -> None:
        if self.server is None:
            return
        self.server.close(timeout=2.0)
        if say is not None:
            say(summary(self.server))
        self.server = None
