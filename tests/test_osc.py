"""Live OSC streaming: a real python-osc server on loopback, a lost receiver, a stuck network."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import ThreadingOSCUDPServer

from openmocap.calibration.io import load_calibration
from openmocap.cameras.playback import PlaybackCamera
from openmocap.core import Core
from openmocap.labels.labels_file import read_labels
from openmocap.output.osc import FrameEncoder, OSCStreamer, frame_bundle
from openmocap.output.trc import TRCWriter, read_trc
from openmocap.take import open_take
from openmocap.types import Markers3D

NAMES = ["Head", "LeftWrist", "RightWrist"]


class Receiver:
    """A python-osc UDP server on 127.0.0.1 that records what it receives."""

    def __init__(self, port: int = 0) -> None:
        self.frames: list[tuple] = []
        self.markers: list[tuple] = []
        self.lock = threading.Lock()
        dispatcher = Dispatcher()
        dispatcher.map("/openmocap/frame", self._on("frames"))
        dispatcher.map("/openmocap/marker", self._on("markers"))
        self.server = ThreadingOSCUDPServer(("127.0.0.1", port), dispatcher)
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def _on(self, kind: str):
        def handler(address: str, *args: object) -> None:
            with self.lock:
                getattr(self, kind).append(args)
        return handler

    def wait_for_frames(self, indices: range, patience: float = 20.0) -> None:
        """Wait until the frames ``indices`` arrived (UDP on loopback; ``patience`` only
        bounds a failure, it measures nothing)."""
        deadline = time.monotonic() + patience
        while time.monotonic() < deadline:
            with self.lock:
                if set(indices) <= {f[0] for f in self.frames}:
                    return
            time.sleep(0.01)

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    server = Receiver()
    yield server
    server.close()


def free_port() -> int:
    """A UDP port nobody listens on (bound, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def frame(i: int) -> Markers3D:
    xyz = np.array([[1000.0 + i, 2000.5, 1700.25], [np.nan] * 3, [-300.0, 40.0 * i, 900.0]])
    if i % 5 == 0:
        xyz[2] = np.nan
    return Markers3D(NAMES, xyz, np.zeros(3), np.ones((3, 4), dtype=bool))


def test_the_fast_encoder_makes_python_osc_bundles() -> None:
    rng = np.random.default_rng(0)
    names = ["Head", "a much longer marker name", "x", "émoji✓"]
    encoder = FrameEncoder()
    for i in range(5):
        xyz = rng.uniform(-3000, 3000, (4, 3))
        xyz[rng.random(4) < 0.3] = np.nan
        assert encoder.encode(i, i / 120, names, xyz) == frame_bundle(i, i / 120, names,
                                                                      xyz).dgram


def test_a_real_server_receives_every_frame(receiver: Receiver) -> None:
    streamer = OSCStreamer("127.0.0.1", receiver.port, queue_frames=64, rate=100.0)
    for i in range(40):
        streamer(i, frame(i), None)
    streamer.close()
    receiver.wait_for_frames(range(40))
    assert streamer.stats.sent == 40 and streamer.stats.dropped == 0
    assert sorted(f[0] for f in receiver.frames) == list(range(40))
    by_index = {f[0]: f for f in receiver.frames}
    assert by_index[7][1] == pytest.approx(0.07) and by_index[7][2] == 2
    assert by_index[10][2] == 1  # RightWrist missing too: only the seen markers are sent
    markers = sorted(receiver.markers, key=lambda m: (m[0], m[1], m[2]))
    assert len(markers) == 40 + 32
    heads = sorted(m for m in receiver.markers if m[0] == "Head")
    np.testing.assert_allclose(np.array([m[1:] for m in heads]),
                               [[1000.0 + i, 2000.5, 1700.25] for i in range(40)], rtol=1e-7)
    assert not any(m[0] == "LeftWrist" for m in receiver.markers)


def test_default_host_is_localhost(receiver: Receiver) -> None:
    with OSCStreamer(port=receiver.port, queue_frames=16) as streamer:
        assert streamer.host == "localhost"
        streamer.send(3, frame(3), 0.5)
    receiver.wait_for_frames(range(3, 4))
    assert receiver.frames == [(3, 0.5, 2)]


def test_capture_streams_through_on_frame(small_take: Path, tmp_path: Path) -> None:
    """Core.run calls the streamer per frame; a live receiver gets them all, a dead one costs
    the capture nothing: every frame is still written."""
    take = open_take(small_take)
    rig = load_calibration(take.calibration_path)
    labels = read_labels(take.labels_path)

    def run(streamer: OSCStreamer, output: Path) -> None:
        core = Core([PlaybackCamera(take, name) for name in take.cameras], rig, labels)
        core.run([TRCWriter(output, core.names, take.rate, rig.units)], streamer)

    live = Receiver()
    try:
        with OSCStreamer("127.0.0.1", live.port, queue_frames=1000) as streamer:
            run(streamer, tmp_path / "live.trc")
        live.wait_for_frames(range(30))
        assert sorted(f[0] for f in live.frames) == list(range(30))
        assert live.frames[0][1] == 0.0 and max(f[1] for f in live.frames) == pytest.approx(0.29)
    finally:
        live.close()

    with OSCStreamer("127.0.0.1", free_port()) as dead:
        run(dead, tmp_path / "dead.trc")
        assert dead.alive
    assert dead.stats.queued == 30
    assert dead.stats.sent + dead.stats.failed + dead.stats.dropped == 30
    assert read_trc(tmp_path / "dead.trc").n_frames == 30


class StuckNetwork:
    """A client whose send blocks until released: the worst a receiver or network can do."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.entered = threading.Event()
        self.packets = 0

    def send(self, packet: object) -> None:
        self.entered.set()
        self.release.wait()
        self.packets += 1


def test_a_stuck_sender_never_blocks_the_caller() -> None:
    network = StuckNetwork()
    streamer = OSCStreamer(client=network, queue_frames=4)
    streamer.send(0, frame(0))
    assert network.entered.wait(10.0)  # the sender thread is now stuck in send
    for i in range(1, 2001):
        streamer(i, frame(i), None)  # returns at once every time, or this test hangs
    assert streamer.stats.queued == 2001
    assert streamer.stats.dropped == 2001 - 1 - 4  # only the newest 4 wait
    network.release.set()
    streamer.close(timeout=10.0)
    assert not streamer.alive
    assert network.packets == 5 and streamer.stats.sent == 5


def test_the_stream_resumes_when_a_receiver_appears() -> None:
    port = free_port()
    streamer = OSCStreamer("127.0.0.1", port, queue_frames=1000)
    for i in range(100):
        streamer.send(i, frame(i))
    late = Receiver(port)
    try:
        for i in range(100, 110):
            streamer.send(i, frame(i))
        streamer.close(timeout=10.0)
        late.wait_for_frames(range(100, 110))
        assert {f[0] for f in late.frames} >= set(range(100, 110))
        assert streamer.stats.queued == 110 and streamer.stats.dropped == 0
    finally:
        late.close()
