"""NatNet latency, live: 8 synthetic cameras at 100 Hz filming 3 rigid bodies and 50 markers.

It runs what ``openmocap stream --source synthetic --bodies FILE --natnet`` runs, in this
process: the cameras' grab threads, the frame sync, the live pipeline (detection,
correspondence, 3D tracking), the body solver and the NatNet server, with one NatNet
client on 127.0.0.1 reading every frame (nothing is sent anywhere else). The scene: the
three similar 4-marker bodies of :func:`openmocap.synthetic.bodies.body_flight` (12
markers) and 38 more markers drifting slowly through the same 3 x 3 x 2 m volume.

It prints, over ``--seconds`` (default 60), p50 / p99 / max of:

- **camera -> socket**: from a frame's delivery by its camera (the sync's arrival time of
  the frame's first camera frame) to its NatNet packet leaving the socket (``sendto``
  returned) -- detection, reconstruction, body solving, the queue, encoding, sending;
- **server's own part**: from the frame's markers and poses handed to the server to its
  packet leaving the socket;
- **client, from the stamps**: what a NatNet client computes from the packet alone,
  (transmit - camera data received) / clock frequency -- Motive's "software latency";
- **client, on receipt**: the client's clock (the same host's) when the packet is read,
  minus the packet's camera-data-received stamp.

Run: python benchmarks/natnet_latency.py [--seconds 60] [--cameras 8] [--rate 100]
"""

from __future__ import annotations

import argparse
import logging
import socket
import struct
import threading
import time

import numpy as np

from openmocap.bodies.solve import BodySolver
from openmocap.cameras.synthetic import synthetic_rig_cameras
from openmocap.core import Core, warm_up
from openmocap.output.natnet import protocol as nn
from openmocap.output.natnet.command import LIVE_BACKLOG, NatNetSink
from openmocap.output.natnet.server import NatNetServer
from openmocap.recording import LatencyStats, LiveCapture
from openmocap.settings import Settings
from openmocap.synthetic.bodies import body_flight
from openmocap.synthetic.take import first_frame_labels
from openmocap.types import MarkerTable

LOOPBACK = "127.0.0.1"
N_MARKERS = 50


def scene(rate: float, n_frames: int, seed: int = 0) -> tuple[MarkerTable, list]:
    """The bodies' flight and enough drifting markers to make ``N_MARKERS`` (mm, Z up)."""
    flight = body_flight(3, n_frames=n_frames, rate=rate, seed=seed)
    body_xyz = np.asarray(flight.motion.xyz, np.float64)
    extra = N_MARKERS - body_xyz.shape[1]
    rng = np.random.default_rng(seed + 1)
    lo = np.nanmin(body_xyz.reshape(-1, 3), axis=0)
    hi = np.nanmax(body_xyz.reshape(-1, 3), axis=0)
    t = np.arange(n_frames)[:, None, None] / rate
    centre = rng.uniform(lo, hi, (1, extra, 3))
    amplitude = rng.uniform(50, 250, (1, extra, 3))
    period = rng.uniform(3, 9, (1, extra, 3))
    phase = rng.uniform(0, 2 * np.pi, (1, extra, 3))
    drift = centre + amplitude * np.sin(2 * np.pi * t / period + phase)
    names = list(flight.motion.names) + [f"marker{k + 1:02d}" for k in range(extra)]
    table = MarkerTable(names, np.concatenate([body_xyz, drift], axis=1), rate)
    return table, flight.bodies


class CountingSolver(BodySolver):
    """The body solver, counting the body-frames it tracked."""

    solved = tracked = 0

    def solve(self, xyz, names=None):  # noqa: ANN001, ANN201 - BodySolver's
        poses, assigned = super().solve(xyz, names)
        self.solved += len(poses.tracked)
        self.tracked += int(np.sum(poses.tracked))
        return poses, assigned


class LoopbackClient(threading.Thread):
    """A NatNet client on 127.0.0.1: connects, keeps alive, reads every frame's stamps."""

    def __init__(self, command_port: int) -> None:
        super().__init__(name="natnet-client", daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.settimeout(0.5)
        self.server = (LOOPBACK, command_port)
        self.stamps = LatencyStats()
        self.receipt = LatencyStats()
        self.frames = 0
        self.clock_hz = None
        self.stop = threading.Event()

    def run(self) -> None:
        self.sock.sendto(nn.message(nn.NAT_CONNECT, b"Ping\0"), self.server)
        last_keepalive = time.monotonic()
        while not self.stop.is_set():
            try:
                packet = self.sock.recv(65536)
            except TimeoutError:
                continue
            now = time.monotonic_ns()
            kind = struct.unpack_from("<H", packet)[0]
            if kind == nn.NAT_SERVERINFO:
                self.clock_hz = struct.unpack_from("<Q", packet, 4 + 264)[0]
            elif kind == nn.NAT_FRAMEOFDATA and self.clock_hz:
                _, _, received, transmit = nn.frame_stamps(packet)
                self.stamps.add((transmit - received) / self.clock_hz)
                self.receipt.add((now - received) / self.clock_hz)
                self.frames += 1
            if time.monotonic() - last_keepalive > 0.1:
                self.sock.sendto(nn.message(nn.NAT_KEEPALIVE), self.server)
                last_keepalive = time.monotonic()
        self.sock.close()


def figures(stats: LatencyStats) -> str:
    counts = stats.counts
    p50, p99 = (LatencyStats.quantile(counts, q) * 1e3 for q in (0.5, 0.99))
    return f"p50 {p50:6.2f}  p99 {p99:6.2f}  max {stats.max * 1e3:6.2f} ms  ({counts.sum()} frames)"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--cameras", type=int, default=8)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--backlog", type=int, default=LIVE_BACKLOG,
                        help=f"frames the live pipeline may fall behind before it skips "
                             f"(default {LIVE_BACKLOG}, as stream --source; capture's: 200)")
    args = parser.parse_args()

    logging.getLogger("openmocap").setLevel(logging.ERROR)
    table, bodies = scene(args.rate, n_frames=int(20 * args.rate))
    cameras, calibration = synthetic_rig_cameras(args.cameras, table, rate=args.rate,
                                                 realtime=True)
    for camera in cameras:
        camera.open()
    labels = first_frame_labels(cameras[0].scene)
    capture = LiveCapture(cameras, None, args.rate, mode="index", duration=args.seconds,
                          live=True, live_backlog=args.backlog)
    core = Core(capture.feeds, calibration, labels, Settings(), "the synthetic rig",
                "the synthetic rig")
    warm_up(core.settings, cameras)
    solver = CountingSolver(bodies, rate=args.rate)
    encoder = nn.FrameEncoder(bodies, 0.001, list(solver.marker_names))
    server = NatNetServer(encoder, host=LOOPBACK, command_port=0, data_port=0).start()
    client = LoopbackClient(server.command_port)
    client.start()
    if not server.wait_for_clients(1, 10.0):
        raise SystemExit("the loopback client did not connect")
    sink = NatNetSink(server, args.rate, solver, 1.0, capture.feed, owns_feed=True)
    print(f"natnet latency: {args.cameras} cameras at {args.rate:g} Hz, {len(bodies)} bodies, "
          f"{len(table.names)} markers, {args.seconds:g} s live, one client on {LOOPBACK}, "
          f"live backlog {args.backlog} frames", flush=True)
    errors: list[BaseException] = []

    def run_live() -> None:
        try:
            core.run([sink], keep_partial=True)
        except BaseException as err:  # reported below
            errors.append(err)
            capture.stop("live pipeline failed")

    live = threading.Thread(target=run_live, name="natnet-live", daemon=True)
    capture.start()
    live.start()
    while not capture.wait(0.5):
        pass
    live.join()
    summary = capture.finish()
    server.close(timeout=2.0)
    client.stop.set()
    client.join(2.0)
    if errors:
        raise errors[0]
    tracked = f"{solver.tracked / max(solver.solved, 1):.1%} of the body-frames"
    print(f"frames: {summary.groups} captured, {summary.live_skipped} skipped by the live "
          f"pipeline, {server.stats.frames_sent} sent, {server.stats.dropped} dropped by the "
          f"server's queue, {client.frames} read by the client"
          f"; bodies tracked in {tracked}", flush=True)
    print(f"camera -> socket       {figures(server.latency)}")
    print(f"server's own part      {figures(server.serve_latency)}")
    print(f"client, from stamps    {figures(client.stamps)}")
    print(f"client, on receipt     {figures(client.receipt)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
