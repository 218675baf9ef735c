"""Rigid bodies in the OSC stream (``/openmocap/body``), to a python-osc server on
127.0.0.1: beside NatNet, the other live output carries the poses too."""

from __future__ import annotations

import threading

import numpy as np
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import ThreadingOSCUDPServer

from openmocap.bodies.model import BodyPoses
from openmocap.output.osc import FrameEncoder, OSCStreamer, frame_bundle
from openmocap.types import Markers3D

WAIT_S = 30.0


def poses() -> BodyPoses:
    return BodyPoses(np.array([1, 4]), ("drone1", "tool"),
                     np.array([[10.5, -20.0, 1500.0], [np.nan, np.nan, np.nan]]),
                     np.array([[0.0, 0.0, 0.6, 0.8], [np.nan] * 4]), np.array([0.3, np.nan]),
                     np.array([4, 0]), np.array([True, False]))


def test_the_fast_encoder_makes_python_osc_bundles_with_bodies() -> None:
    xyz = np.array([[1.0, 2.0, 3.0], [np.nan] * 3, [4.0, 5.0, 6.0]])
    names = ["a", "b", "c"]
    want = frame_bundle(7, 0.07, names, xyz, poses=poses()).dgram
    assert FrameEncoder().encode(7, 0.07, names, xyz, poses()) == want
    assert FrameEncoder().encode(7, 0.07, names, xyz) == frame_bundle(7, 0.07, names, xyz).dgram


def test_a_real_server_receives_the_poses_after_the_markers() -> None:
    got: list[tuple] = []
    done = threading.Event()
    dispatcher = Dispatcher()

    def handle(address: str, *args: object) -> None:
        got.append((address, *args))
        if address == "/openmocap/body" and args[0] == "tool":
            done.set()

    dispatcher.map("/openmocap/*", handle)
    server = ThreadingOSCUDPServer(("127.0.0.1", 0), dispatcher)
    port = server.server_address[1]
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05})
    thread.start()
    try:
        with OSCStreamer("127.0.0.1", port) as streamer:
            markers = Markers3D(["drone1_1"], np.array([[1.0, 2.0, 3.0]]), np.zeros(1),
                                np.ones((1, 2), bool))
            streamer.send(3, markers, 0.03, poses())
            assert done.wait(WAIT_S)
    finally:
        server.shutdown()
        server.server_close()
        thread.join()
    addresses = [g[0] for g in got]
    assert addresses.index("/openmocap/marker") < addresses.index("/openmocap/body")
    bodies = {g[1]: g[2:] for g in got if g[0] == "/openmocap/body"}
    drone = bodies["drone1"]
    assert drone[0] == 1 and np.allclose(drone[1:9], [10.5, -20, 1500, 0, 0, 0.6, 0.8, 0.3])
    assert drone[9:] == (4, 1)
    assert bodies["tool"] == (4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0, 0)  # not tracked
