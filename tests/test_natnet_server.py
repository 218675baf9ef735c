"""The NatNet server's packets and its robustness, on real sockets on 127.0.0.1 only.

Multicast is checked by its socket options and packets: nothing is ever sent to a group.
"""

from __future__ import annotations

import contextlib
import socket
import struct
import threading

import numpy as np
import pytest

from openmocap.bodies.model import BodyPoses, RigidBody
from openmocap.errors import InputError
from openmocap.output.natnet import protocol as nn
from openmocap.output.natnet.server import (
    Frame,
    NatNetServer,
    check_multicast_group,
    multicast_socket,
)

natnet = pytest.importorskip("natnet")
from natnet.packet_buffer import PacketBuffer  # noqa: E402
from natnet.version import Version  # noqa: E402

LOOPBACK = "127.0.0.1"
WAIT_S = 30.0
BODY = RigidBody("wand", 7, np.array([[0, 0, 0], [120, 0, 0], [0, 80, 0], [0, 0, 40.0]]))
NAMES = ["wand_1", "wand_2", "wand_3", "wand_4", "Head", "M001"]


def poses(tracked: bool = True) -> BodyPoses:
    return BodyPoses(np.array([7]), ("wand",), np.array([[100.0, -2500.0, 1200.0]]),
                     np.array([[0.0, 0.0, 0.6, 0.8]]), np.array([0.25]), np.array([4]),
                     np.array([tracked]))


def frame_xyz() -> np.ndarray:
    xyz = np.arange(18, dtype=np.float64).reshape(6, 3) * 10.0
    xyz[2] = np.nan  # a body marker unseen
    return xyz


def parse(packet: bytes, kind):  # noqa: ANN001, ANN201 - a natnet parser type
    """``packet`` parsed by the `natnet` package's own reader."""
    buffer = PacketBuffer(packet)
    assert buffer.read_uint16() in (nn.NAT_FRAMEOFDATA, nn.NAT_MODELDEF, nn.NAT_SERVERINFO)
    assert buffer.read_uint16() == len(packet) - 4
    return kind.read_from_buffer(buffer, Version(4, 1))


def test_a_frame_reads_back_with_metres_bodies_markers_and_stamps() -> None:
    encoder = nn.FrameEncoder([BODY], 0.001)
    encoder.declare(NAMES)
    packet = encoder.encode(12, NAMES, frame_xyz(), poses=poses(),
                            assigned=np.array([0, 1, -1, 3, -1, -1]), timestamp=0.12,
                            mid_exposure=111, received=222)
    nn.stamp_transmit(packet, 333)
    frame = parse(bytes(packet), natnet.DataFrame)
    assert frame.prefix.frame_number == 12
    body, = frame.rigid_bodies
    assert body.id_num == 7 and body.tracking_valid
    assert np.allclose(body.pos, [0.1, -2.5, 1.2]) and np.allclose(body.rot, [0, 0, 0.6, 0.8])
    assert np.isclose(body.marker_error, 0.00025)
    # the "all" set holds the named markers (Head, and the body's); M001 is unlabelled
    sets = {s.model_name: np.array(s.marker_pos_list) for s in frame.marker_sets}
    assert list(sets) == ["all", "wand"]
    assert np.allclose(sets["all"][4], [0.12, 0.13, 0.14])
    assert np.allclose(frame.unlabeled_marker_pos, [[0.15, 0.16, 0.17]])
    # the unseen body marker is where the pose puts it
    rotation = nn.quaternion_matrices(np.array([[0, 0, 0.6, 0.8]]))[0]
    expected = rotation @ ((BODY.layout[2] - BODY.pivot) / 1000) + [0.1, -2.5, 1.2]
    assert np.allclose(sets["wand"][2], expected, atol=1e-6)
    labelled = {m.id_num: m for m in frame.labeled_markers}
    assert len(labelled) == 5  # the seen ones
    assert labelled[7 << 16 | 1].model_id == 7 and labelled[7 << 16 | 1].has_model
    assert labelled[6].unlabeled and not labelled[5].unlabeled
    suffix = frame.suffix
    assert (suffix.stamp_camera_mid_exposure, suffix.stamp_data_received,
            suffix.stamp_transmit) == (111, 222, 333)
    assert nn.frame_stamps(bytes(packet)) == (12, 111, 222, 333)
    assert suffix.timestamp == pytest.approx(0.12)


def test_an_untracked_body_is_sent_invalid_at_the_origin_never_nan() -> None:
    encoder = nn.FrameEncoder([BODY])
    packet = encoder.encode(0, NAMES, np.full((6, 3), np.nan), poses=poses(tracked=False))
    frame = parse(bytes(packet), natnet.DataFrame)
    body, = frame.rigid_bodies
    assert not body.tracking_valid and body.pos == (0, 0, 0) and body.rot == (0, 0, 0, 1)
    assert frame.labeled_markers == () and frame.unlabeled_marker_pos == ()
    assert all(np.isfinite(s.marker_pos_list).all() for s in frame.marker_sets)


def test_model_definitions_and_new_names_change_the_model() -> None:
    encoder = nn.FrameEncoder([BODY])
    encoder.encode(0, NAMES[:5], np.zeros((5, 3)))
    assert encoder.model.marker_sets[0] == ("all", tuple(NAMES[:5]))
    packet = encoder.encode(1, NAMES + ["Chin"], np.zeros((7, 3)))
    frame = parse(bytes(packet), natnet.DataFrame)
    model = parse(nn.model_definitions(encoder.model), natnet.DataDescriptions)
    assert model.marker_sets[0].marker_names == (*NAMES[:5], "Chin")  # M001 is not a label
    assert len(frame.marker_sets[0].marker_pos_list) == 6
    rb, = model.rigid_bodies
    assert (rb.name, rb.id_num, [m.name for m in rb.markers]) == ("wand", 7, list(BODY.markers))


def test_malformed_packets_raise_packet_error_only() -> None:
    for packet in (b"", b"\x00", b"\x07\x00\x10\x00abc"):
        with pytest.raises(nn.PacketError):
            nn.parse_header(packet)
    # OptiTrack's client ends its requests with a NUL its header does not count
    assert nn.parse_header(b"\x0a\x00\x00\x00\x00") == (nn.NAT_KEEPALIVE, b"")
    with pytest.raises(nn.PacketError):
        nn.message(nn.NAT_MESSAGESTRING, bytes(70000))


def test_multicast_socket_options_and_packets_without_sending() -> None:
    with contextlib.closing(multicast_socket(LOOPBACK, ttl=2)) as sock:
        assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 2
        assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP) == 1
        interface = sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)
        assert socket.inet_ntoa(interface) == LOOPBACK
    server = NatNetServer(host=LOOPBACK, multicast_group="239.255.42.99", data_port=1511)
    assert server.destinations() == [("239.255.42.99", 1511)]  # never the clients
    info = server.server_info()
    assert info[:4] == struct.pack("<HH", nn.NAT_SERVERINFO, len(info) - 4)
    assert info[4:13] == b"OpenMoCap" and info[260:268] == bytes([0, 1, 0, 0, 4, 1, 0, 0])
    clock, port, multicast = struct.unpack_from("<QHB", info, 268)
    assert (clock, port, multicast) == (nn.CLOCK_HZ, 1511, 1)
    assert socket.inet_ntoa(info[279:283]) == "239.255.42.99"
    unicast = NatNetServer(host=LOOPBACK, data_port=1511).server_info()
    assert unicast[278] == 0 and unicast[279:283] == bytes(4)
    for bad in ("10.0.0.1", "example", "239.1.2"):
        with pytest.raises(InputError, match="--multicast"):
            check_multicast_group(bad)


class Client:
    """A bare NatNet client on a loopback socket: connect, keep alive, read frames."""

    def __init__(self, server: NatNetServer) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.sock.settimeout(WAIT_S)
        self.server = (LOOPBACK, server.command_port)
        self.frames: list[int] = []

    def send(self, kind: int, payload: bytes = b"") -> None:
        self.sock.sendto(nn.message(kind, payload), self.server)

    def connect(self) -> bytes:
        self.send(nn.NAT_CONNECT, b"Ping\0")
        while True:
            packet, _ = self.sock.recvfrom(65536)
            if packet[:2] == struct.pack("<H", nn.NAT_SERVERINFO):
                return packet

    def read_until(self, last: int, on_frame=None) -> None:  # noqa: ANN001
        while not self.frames or self.frames[-1] < last:
            packet, _ = self.sock.recvfrom(65536)
            if packet[:2] == struct.pack("<H", nn.NAT_FRAMEOFDATA):
                self.frames.append(nn.frame_stamps(packet)[0])
                self.send(nn.NAT_KEEPALIVE)
                if on_frame is not None:
                    on_frame(self.frames[-1])

    def close(self) -> None:
        self.sock.close()


def flood(port: int, stop: threading.Event, sent: list[int]) -> None:
    """Malformed and unanswerable packets at the command port until ``stop`` (at most
    20,000): short, lying sizes, unknown ids, requests from a client never connected."""
    rng = np.random.default_rng(3)
    packets = [b"", b"\x01", b"\xff\xff\xff\xff", struct.pack("<HH", 4, 500) + b"x",
               struct.pack("<HH", 77, 3) + b"abc", nn.message(nn.NAT_REQUEST_MODELDEF),
               nn.message(nn.NAT_REQUEST, b"Bitstream\0"), nn.message(nn.NAT_DISCONNECT)]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for k in range(20_000):
            if stop.is_set():
                break
            packet = packets[k % len(packets)] if k % 3 else rng.bytes(int(rng.integers(1, 600)))
            if packet[:2] == b"\x00\x00":
                continue  # a connect: a real client, which is not this test's flood
            sock.sendto(packet, (LOOPBACK, port))
            sent[0] += 1


def test_disconnects_late_joins_and_a_flood_leave_the_stream_alone() -> None:
    """Client A reads every frame while client C leaves mid-stream (a disconnect message,
    its socket closed), client B joins mid-stream and a flood hits the command port. The capture
    submits frames at most 20 ahead of what A has read (as a camera slower than the
    network would), and never waits on the server."""
    n_frames = 400
    server = NatNetServer(nn.FrameEncoder([BODY]), host=LOOPBACK, command_port=0,
                          data_port=0, queue_frames=n_frames).start()
    a, b, c = Client(server), Client(server), Client(server)
    stop_flood = threading.Event()
    flooded = [0]
    flooder = threading.Thread(target=flood, args=(server.command_port, stop_flood, flooded))
    join_now, b_connected = threading.Event(), threading.Event()
    ahead = threading.Semaphore(20)
    try:
        assert a.connect()[4:13] == b"OpenMoCap"
        c.connect()
        assert server.wait_for_clients(2, WAIT_S)
        c.send(nn.NAT_REQUEST_MODELDEF)
        model, _ = c.sock.recvfrom(65536)
        assert model[:2] == struct.pack("<H", nn.NAT_MODELDEF)

        def on_a(k: int) -> None:
            ahead.release()
            if k == 50:
                c.send(nn.NAT_DISCONNECT)  # C says goodbye and vanishes
                c.close()
                flooder.start()
            if k == 100:
                join_now.set()

        def run_b() -> None:
            join_now.wait(WAIT_S)
            b.connect()
            b_connected.set()
            b.read_until(n_frames - 1)

        joiner = threading.Thread(target=run_b)
        joiner.start()
        reader = threading.Thread(target=a.read_until, args=(n_frames - 1, on_a))
        reader.start()
        xyz = frame_xyz()
        for i in range(n_frames):
            if i == 200:
                assert b_connected.wait(WAIT_S)
            assert ahead.acquire(timeout=WAIT_S)
            server.submit(Frame(i, NAMES, xyz, i / 100, poses=poses(),
                                assigned=np.array([0, 1, -1, 3, -1, -1])))
        reader.join(WAIT_S)
        joiner.join(WAIT_S)
    finally:
        stop_flood.set()
        join_now.set()
        if flooder.is_alive():
            flooder.join(WAIT_S)
        server.close()
        for client in (a, b):
            client.close()
    assert a.frames == list(range(n_frames))
    assert b.frames and b.frames == list(range(b.frames[0], n_frames)) and b.frames[0] < 400
    assert server.stats.dropped == 0 and server.stats.frames_sent == n_frames
    assert flooded[0] > 0 and server.stats.malformed > 0 and server.stats.ignored > 0
    assert server.stats.disconnects == 1 and server.stats.connects == 3
