"""Figures for the output formats: per-frame write cost, close cost, IK speed and accuracy,
and what OSC streaming costs the capture thread with a live and a dead receiver.

Run: ``python benchmarks/bench_outputs.py`` (prints a table; the machine's load shows).
"""

from __future__ import annotations

import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import ThreadingOSCUDPServer

from openmocap.motion.bvh_markers import CMU_SCALE
from openmocap.motion.sources import default_motion
from openmocap.output.bvh import from_z_up
from openmocap.output.osc import OSCStreamer
from openmocap.processing import make_writer
from openmocap.skeleton import forward_kinematics
from openmocap.skeleton_ik import solve_ik
from openmocap.types import Markers3D

FRAMES, MARKERS, CAMERAS = 6000, 40, 8


def writers(folder: Path) -> None:
    rng = np.random.default_rng(0)
    names = [f"M{i:03d}" for i in range(MARKERS)]
    frames = []
    for _ in range(200):
        xyz = rng.uniform(-2000, 2000, (MARKERS, 3))
        xyz[rng.random(MARKERS) < 0.1] = np.nan
        frames.append(Markers3D(names, xyz, rng.uniform(0, 1, MARKERS),
                                rng.random((MARKERS, CAMERAS)) < 0.6))
    print(f"writers, {MARKERS} markers, {FRAMES} frames:")
    for fmt in ("trc", "c3d", "csv"):
        writer = make_writer(fmt, folder / f"bench.{fmt}", names, 100.0, "mm")
        start = time.perf_counter()
        for i in range(FRAMES):
            writer.write(frames[i % len(frames)])
        written = time.perf_counter() - start
        start = time.perf_counter()
        writer.close()
        closed = time.perf_counter() - start
        size = (folder / f"bench.{fmt}").stat().st_size
        print(f"  {fmt}: {written / FRAMES * 1e6:6.1f} us/frame, close {closed:5.2f} s, "
              f"{size / 1e6:5.1f} MB")


def inverse_kinematics() -> None:
    from openmocap.labels.bvh import read_bvh
    from openmocap.motion.sources import DEFAULT_MOTION

    motion = default_motion()
    source = Path(__file__).resolve().parents[1] / "openmocap" / "synthetic" / "data"
    bvh = read_bvh(source / DEFAULT_MOTION)
    n = min(300, bvh.n_frames)
    noise = np.random.default_rng(1).normal(0, 0.3, motion.xyz[:n].shape)
    start = time.perf_counter()
    fit = solve_ik(bvh.skeleton, motion.names, from_z_up(motion.xyz[:n] + noise, "y"))
    seconds = time.perf_counter() - start
    truth = forward_kinematics(bvh.skeleton, bvh.motion[:n]) * CMU_SCALE
    error = np.linalg.norm(forward_kinematics(fit.skeleton, fit.motion) - truth, axis=-1)
    print(f"IK, {len(motion.names)} markers ({len(bvh.skeleton)} joints), {n} frames, "
          f"0.3 mm noise: {seconds / n * 1e3:.1f} ms/frame; joint error median "
          f"{np.median(error):.2f} mm, max {error.max():.2f} mm")


def osc() -> None:
    names = [f"M{i:03d}" for i in range(MARKERS)]
    markers = Markers3D(names, np.random.default_rng(2).uniform(0, 2000, (MARKERS, 3)),
                        np.zeros(MARKERS), np.ones((MARKERS, 4), bool))
    received = [0]
    dispatcher = Dispatcher()
    dispatcher.map("/openmocap/frame", lambda *a: received.__setitem__(0, received[0] + 1))
    server = ThreadingOSCUDPServer(("127.0.0.1", 0), dispatcher)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        dead_port = sock.getsockname()[1]
    print(f"OSC, {MARKERS} markers per frame, 2000 frames at 100 Hz:")
    for label, port in (("live receiver", server.server_address[1]), ("dead receiver", dead_port)):
        streamer = OSCStreamer("127.0.0.1", port)
        calls = []
        for i in range(2000):
            start = time.perf_counter()
            streamer(i, markers, None)
            calls.append(time.perf_counter() - start)
            time.sleep(0.01)
        streamer.close()
        calls = np.array(calls) * 1e6
        print(f"  {label}: on_frame median {np.median(calls):.1f} us, 99.9th percentile "
              f"{np.percentile(calls, 99.9):.1f} us, max {calls.max():.0f} us; {streamer.stats}")
    time.sleep(0.5)
    print(f"  live receiver got {received[0]} of 2000 frames")
    server.shutdown()
    streamer = OSCStreamer("127.0.0.1", dead_port, queue_frames=100000)
    start = time.perf_counter()
    for i in range(5000):
        streamer(i, markers, None)
    streamer.close(timeout=60)
    print(f"  sender throughput: {5000 / (time.perf_counter() - start):.0f} frames/s")


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as tmp:
        writers(Path(tmp))
    inverse_kinematics()
    osc()
