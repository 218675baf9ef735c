"""``openmocap stream`` served to the two NatNet clients on PyPI, on loopback.

`natnet` (a community client) and `natnetsdk` (OptiTrack's own Python sample client)
connect by unicast to 127.0.0.1, read the model definitions and every frame of a short
take of three rigid bodies; their bodies' names, ids, positions and rotations must be
those of ``process --bodies``'s ``OUT.bodies.csv``. Nothing is sent to any other address.
"""

from __future__ import annotations

import contextlib
import io
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from openmocap.bodies.csv import read_bodies_csv
from openmocap.bodies.model import read_bodies
from openmocap.cli import main

natnet = pytest.importorskip("natnet")
natnetsdk_client = pytest.importorskip("natnetsdk.NatNetClient")

LOOPBACK = "127.0.0.1"
FRAMES = 40
WAIT_S = 30.0
"""Generous bound on any one wait (a loaded machine); no assertion depends on it."""


def free_udp_ports(n: int) -> list[int]:
    """``n`` UDP ports on 127.0.0.1 free a moment ago."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for sock in socks:
            sock.bind((LOOPBACK, 0))
        return [sock.getsockname()[1] for sock in socks]
    finally:
        for sock in socks:
            sock.close()


class CommunityClient:
    """The `natnet` package's client, recording what it parses."""

    def __init__(self, command_port: int, data_port: int) -> None:
        self.frames: list = []
        self.models: list = []
        self.got = threading.Event()
        self.client = natnet.NatNetClient(server_ip_address=LOOPBACK, local_ip_address=LOOPBACK,
                                          command_port=command_port, data_port=data_port,
                                          use_multicast=False)
        self.client.on_data_frame_received_event.handlers.append(self._frame)
        self.client.on_data_description_received_event.handlers.append(self.models.append)

    def _frame(self, frame) -> None:  # noqa: ANN001
        self.frames.append(frame)
        if frame.prefix.frame_number == FRAMES - 1:
            self.got.set()

    def connect(self) -> None:
        self.client.connect(timeout=WAIT_S)
        self.info = self.client.server_info
        self.client.request_modeldef()
        self.client.run_async()

    def close(self) -> None:
        self.client.shutdown()


class SampleClient:
    """OptiTrack's sample client (`natnetsdk`), its parsed frames and models recorded by
    wrapping its own unpacking methods."""

    def __init__(self, command_port: int, data_port: int) -> None:
        client = natnetsdk_client.NatNetClient()
        client.set_client_address(LOOPBACK)
        client.set_server_address(LOOPBACK)
        client.set_use_multicast(False)
        client.multicast_address = "255.255.255.255"  # unicast: join no multicast group
        client.command_port, client.data_port = command_port, data_port
        client.set_print_level(0)
        self.client = client
        self.frames: list = []
        self.models: list = []
        self.got = threading.Event()
        self.out = io.StringIO()  # the sample client prints every frame
        unpack_frame = client._NatNetClient__unpack_mocap_data  # noqa: SLF001
        unpack_model = client._NatNetClient__unpack_data_descriptions  # noqa: SLF001

        def frame(*args):  # noqa: ANN002, ANN202
            offset, data = unpack_frame(*args)
            self.frames.append(data)
            if data.prefix_data.frame_number == FRAMES - 1:
                self.got.set()
            return offset, data

        def model(*args):  # noqa: ANN002, ANN202
            offset, data = unpack_model(*args)
            self.models.append(data)
            return offset, data

        client._NatNetClient__unpack_mocap_data = frame  # noqa: SLF001
        client._NatNetClient__unpack_data_descriptions = model  # noqa: SLF001

    def connect(self) -> None:
        with contextlib.redirect_stdout(self.out):
            assert self.client.run()
            self.client.send_request(self.client.command_socket, self.client.NAT_REQUEST_MODELDEF,
                                     "", (LOOPBACK, self.client.command_port))

    def close(self) -> None:
        # Its threads block in recvfrom: a shutdown of the sockets wakes them.
        for sock in (self.client.data_socket, self.client.command_socket):
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        with contextlib.redirect_stdout(self.out):
            self.client.shutdown()


@pytest.fixture(scope="module")
def body_take(tmp_path_factory) -> tuple[Path, Path, dict]:
    """A rendered take of three similar bodies, its bodies and ``process --bodies``'s poses."""
    root = tmp_path_factory.mktemp("natnet")
    take = root / "take"
    assert main(["render", str(take), "--bodies", "3", "--cameras", "4",
                 "--frames", str(FRAMES), "--quiet"]) == 0
    bodies = take / "true_bodies.toml"
    out = root / "take.trc"
    assert main(["process", str(take), "--bodies", str(bodies), "-o", str(out),
                 "--quiet"]) == 0
    poses = read_bodies_csv(out.with_name("take.bodies.csv"))
    return take, bodies, poses


def start_stream(take: Path, bodies: Path, ports: list[int], *extra: str) -> subprocess.Popen:
    """``openmocap stream`` in a child process; returns once it waits for its clients."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    child = subprocess.Popen(
        [sys.executable, "-m", "openmocap", "stream", str(take), "--bodies", str(bodies),
         "--natnet", "--host", LOOPBACK, "--port-command", str(ports[0]),
         "--port-data", str(ports[1]), *extra],
        stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env)
    for line in child.stderr:
        if "waiting for" in line:
            return child
    child.wait()
    child.stderr.close()
    raise AssertionError(f"stream ended before serving (status {child.returncode})")


def test_both_pypi_clients_get_the_model_and_every_frame_of_the_bodies(body_take) -> None:
    take, bodies_file, poses = body_take
    bodies = read_bodies(bodies_file)
    ports = free_udp_ports(2)
    child = start_stream(take, bodies_file, ports, "--clients", "2")
    community, sample = CommunityClient(*ports), SampleClient(*ports)
    try:
        community.connect()
        sample.connect()
        assert community.got.wait(WAIT_S) and sample.got.wait(WAIT_S)
        rest = child.stderr.read()
        assert child.wait(WAIT_S) == 0, rest
    finally:
        community.close()
        sample.close()
        if child.poll() is None:
            child.kill()
            child.wait()
        child.stderr.close()
    assert community.info.application_name == "OpenMoCap"
    assert str(community.info.nat_net_protocol_version) == "4.1.0.0"

    # the model definitions: the bodies by name and id, their markers
    model = community.models[0]
    assert [(d.name, d.id_num) for d in model.rigid_bodies] == [(b.name, b.id) for b in bodies]
    assert [[m.name for m in d.markers] for d in model.rigid_bodies] == [
        list(b.markers) for b in bodies]
    for desc, body in zip(model.rigid_bodies, bodies, strict=True):
        offsets = np.array([m.pos for m in desc.markers]) * 1000.0
        assert np.allclose(offsets, body.layout - body.pivot, atol=1e-3)
    sample_model = sample.models[0]
    assert [(d.sz_name.decode(), d.id_num) for d in sample_model.rigid_body_list] == [
        (b.name, b.id) for b in bodies]
    assert [m.marker_set_name.decode() for m in sample_model.marker_set_list] == [
        "all", *[b.name for b in bodies]]

    # every frame, once, in order, with the poses of OUT.bodies.csv
    n = len(bodies)
    want_xyz = np.stack([poses["x"], poses["y"], poses["z"]], -1).reshape(FRAMES, n, 3)
    want_q = np.stack([poses["qx"], poses["qy"], poses["qz"], poses["qw"]], -1).reshape(
        FRAMES, n, 4)
    tracked = poses["tracked"].reshape(FRAMES, n) > 0
    assert tracked.mean() > 0.5 and tracked[-1].all()  # the take is worth comparing
    got = {
        "natnet": [([r.id_num for r in f.rigid_bodies], [r.pos for r in f.rigid_bodies],
                    [r.rot for r in f.rigid_bodies], [r.tracking_valid for r in f.rigid_bodies],
                    f.prefix.frame_number) for f in community.frames],
        "natnetsdk": [([r.id_num for r in f.rigid_body_data.rigid_body_list],
                       [r.pos for r in f.rigid_body_data.rigid_body_list],
                       [r.rot for r in f.rigid_body_data.rigid_body_list],
                       [r.tracking_valid for r in f.rigid_body_data.rigid_body_list],
                       f.prefix_data.frame_number) for f in sample.frames],
    }
    for name, frames in got.items():
        assert [f[4] for f in frames] == list(range(FRAMES)), name
        ids = np.array([f[0] for f in frames])
        xyz = np.array([f[1] for f in frames]) * 1000.0
        q = np.array([f[2] for f in frames])
        valid = np.array([f[3] for f in frames])
        assert (ids == [b.id for b in bodies]).all(), name
        assert (valid == tracked).all(), name
        assert np.allclose(xyz[tracked], want_xyz[tracked], atol=0.01), name  # mm, float32
        assert np.allclose(q[tracked], want_q[tracked], atol=1e-6), name


def test_a_port_in_use_is_one_line_naming_it(body_take, capsys) -> None:
    take, bodies, _ = body_take
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind((LOOPBACK, 0))
        port = taken.getsockname()[1]
        free = free_udp_ports(1)[0]
        for flag, ports in (("--port-command", (port, free)), ("--port-data", (free, port))):
            status = main(["stream", str(take), "--bodies", str(bodies), "--natnet",
                           "--host", LOOPBACK, "--quiet", "--port-command", str(ports[0]),
                           "--port-data", str(ports[1])])
            err = capsys.readouterr().err
            assert status == 2
            assert err.count("\n") == 1 and f"{flag} {port}" in err and "in use" in err, err


def read_live(command: list[str], ports: list[int], n_frames: int = 30,
              cwd: Path | None = None) -> tuple[list, object]:
    """Run ``openmocap COMMAND`` (a live source serving NatNet on ``ports``); ping it until
    it answers, then read ``n_frames`` frames and its model as a bare loopback client.
    Returns the frame numbers and the model (parsed by the `natnet` package)."""
    from openmocap.output.natnet import protocol as nn

    child = subprocess.Popen(
        [sys.executable, "-m", "openmocap", *command, "--quiet", "--natnet", "--host",
         LOOPBACK, "--port-command", str(ports[0]), "--port-data", str(ports[1])],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=cwd)
    server = (LOOPBACK, ports[0])
    frames: list[int] = []
    model = None
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind((LOOPBACK, 0))
            sock.settimeout(0.2)
            for _ in range(int(WAIT_S / 0.2)):  # ping until it serves
                sock.sendto(nn.message(nn.NAT_CONNECT, b"Ping\0"), server)
                with contextlib.suppress(TimeoutError):
                    if sock.recv(65536)[:2] == struct_id(nn.NAT_SERVERINFO):
                        break
            sock.settimeout(WAIT_S)
            while len(frames) < n_frames or model is None:
                packet = sock.recv(65536)
                if packet[:2] == struct_id(nn.NAT_FRAMEOFDATA):
                    frames.append(nn.frame_stamps(packet)[0])
                    if model is None:
                        sock.sendto(nn.message(nn.NAT_REQUEST_MODELDEF), server)
                elif packet[:2] == struct_id(nn.NAT_MODELDEF):
                    model = natnet.DataDescriptions.read_from_buffer(
                        natnet.packet_buffer.PacketBuffer(packet[4:]), natnet.Version(4, 1))
                sock.sendto(nn.message(nn.NAT_KEEPALIVE), server)
        assert child.wait(WAIT_S * 2) == 0
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    return frames, model


def test_capture_natnet_serves_the_live_markers(tmp_path) -> None:
    """``capture --natnet`` on the synthetic rig: a client connecting while it films gets
    the model (the rig's labelled markers) and the frames in order."""
    frames, model = read_live(["capture", "--source", "synthetic", "--cameras", "4",
                               "--duration", "4", "-o", str(tmp_path / "take")],
                              free_udp_ports(2))
    assert frames == sorted(frames) and len(set(frames)) == len(frames)
    assert model.marker_sets[0].name == "all"
    assert len(model.marker_sets[0].marker_names) > 10  # the walk's labelled markers


def test_stream_a_live_source(tmp_path) -> None:
    """``stream --source synthetic``: the live pipeline served, nothing recorded."""
    frames, model = read_live(["stream", "--source", "synthetic", "--cameras", "4",
                               "--duration", "4"], free_udp_ports(2), cwd=tmp_path)
    assert frames == sorted(frames) and len(set(frames)) == len(frames)
    assert len(model.marker_sets[0].marker_names) > 10
    assert not list(tmp_path.iterdir())


def struct_id(kind: int) -> bytes:
    return kind.to_bytes(2, "little")
