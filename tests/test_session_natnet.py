"""The application's NatNet switch, headless: ``Session.start_natnet`` serves the live
session on 127.0.0.1 to the `natnet` client from PyPI (the session's marker names, a
body's pose), ``stop_natnet`` stops the traffic and frees the ports, a port in use is one
line and starts nothing, and the model follows the labels and the bodies. Loopback only,
by unicast; no multicast."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from openmocap.errors import InputError
from openmocap.output.natnet.live import LiveNatNet
from openmocap.session import PLACEHOLDER, Session, synthetic_session
from openmocap.types import Markers3D

natnet = pytest.importorskip("natnet")

LOOPBACK = "127.0.0.1"
WAIT = 60.0
"""Seconds any one wait may take on a busy machine (a bound: no assertion depends on it)."""
PELVIS = ["Hips", "LeftHip", "RightHip"]
"""Markers of the walk that keep their distances (one segment of the skeleton)."""


def wait_until(condition: Callable[[], object], what: str) -> None:
    end = time.monotonic() + WAIT
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def frames_after(session: Session, n: int) -> int:
    """Wait for ``n`` more processed frames; the index of the newest."""
    def index() -> int:
        snap = session.snapshot(images=False, cameras=[])
        return -1 if snap is None else snap.index

    first = index()
    wait_until(lambda: index() >= first + n, f"{n} frames")
    return index()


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


def ports_free(ports: list[int]) -> bool:
    """Whether both ports can be bound on 127.0.0.1 (the server let them go)."""
    free_socks: list[socket.socket] = []
    try:
        for port in ports:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            free_socks.append(sock)
            sock.bind((LOOPBACK, port))
        return True
    except OSError:
        return False
    finally:
        for sock in free_socks:
            sock.close()


class Client:
    """The `natnet` package's client on loopback (unicast), recording what it parses."""

    def __init__(self, ports: list[int]) -> None:
        self.frames: list = []
        self.models: list = []
        self.lock = threading.Lock()
        self.client = natnet.NatNetClient(server_ip_address=LOOPBACK, local_ip_address=LOOPBACK,
                                          command_port=ports[0], data_port=ports[1],
                                          use_multicast=False)
        self.client.on_data_frame_received_event.handlers.append(self._frame)
        self.client.on_data_description_received_event.handlers.append(self.models.append)

    def _frame(self, frame) -> None:  # noqa: ANN001
        with self.lock:
            self.frames.append(frame)

    def __enter__(self) -> Client:
        self.client.connect(timeout=WAIT)
        self.client.request_modeldef()
        self.client.run_async()
        return self

    def __exit__(self, *exc: object) -> None:
        self.client.shutdown()

    def received(self) -> list:
        with self.lock:
            return list(self.frames)


def body_markers(frame, body_id: int) -> np.ndarray:  # noqa: ANN001
    """(k, 3) m: the frame's labelled markers sent as body ``body_id``'s, in its order."""
    mine = sorted((m.id_num & 0xFFFF, m.pos) for m in frame.labeled_markers
                  if m.id_num >> 16 == body_id)
    return np.array([p for _, p in mine]).reshape(-1, 3)


@pytest.fixture(scope="module")
def live() -> Iterator[Session]:
    """The application's default session (4 cameras, the walk labelled), running, with a
    body "pelvis" made of three of its markers."""
    session = synthetic_session()
    session.start()
    frames_after(session, 5)
    for _ in range(40):  # a frozen frame that sees the three markers
        session.pause()
        for name in PELVIS:
            session.select_marker_named(name)
        try:
            session.create_body("pelvis")
            break
        except InputError:
            session.bodies.clear_selection()
        finally:
            session.resume()
        frames_after(session, 3)
    else:
        raise AssertionError("the pelvis was never seen")
    yield session
    session.close()


def test_a_client_gets_the_names_and_the_pose_and_nothing_once_switched_off(live: Session
                                                                            ) -> None:
    ports = free_udp_ports(2)
    status = live.start_natnet(LOOPBACK, *ports)
    assert status.serving and (status.command_port, status.data_port) == tuple(ports)
    assert status.host == LOOPBACK and status.multicast is None
    with Client(ports) as client:
        def tracked() -> list:
            return [f for f in client.received() if f.rigid_bodies
                    and f.rigid_bodies[0].tracking_valid]
        wait_until(lambda: len(client.received()) >= 30 and len(tracked()) >= 5 and client.models,
                   "frames with the pelvis tracked")
        status = live.natnet
        assert status.clients == 1 and status.frames_sent >= 30
        assert status.submitted >= status.frames_sent and status.error is None

        # the model: the session's marker names, the body by name and id, its markers
        model = client.models[0]
        names = list(model.marker_sets[0].marker_names)
        assert model.marker_sets[0].name == "all"
        assert set(PELVIS) <= set(names) and len(names) > 10
        assert set(names) <= set(live.snapshot(images=False, cameras=[]).markers.names)
        assert [(d.name, d.id_num) for d in model.rigid_bodies] == [("pelvis", 1)]
        assert [m.name for m in model.rigid_bodies[0].markers] == PELVIS
        # frames: the session's frame numbers, in order; the all set's markers in the
        # model's order (markers named since the model was sent come after them)
        numbers = [f.prefix.frame_number for f in client.received()]
        assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)
        assert all(len(f.marker_sets[0].marker_pos_list) >= len(names)
                   for f in client.received()[-5:])
        # the pose: the pivot is the centroid of the body's markers sent with it (metres)
        for frame in tracked()[-5:]:
            body = frame.rigid_bodies[0]
            assert body.id_num == 1
            mine = body_markers(frame, 1)
            assert len(mine) == 3
            assert np.linalg.norm(mine.mean(axis=0) - body.pos) < 0.001
            assert abs(np.linalg.norm(body.rot) - 1.0) < 1e-5
            all_set = dict(zip(names, frame.marker_sets[0].marker_pos_list, strict=False))
            assert np.allclose(np.array([all_set[n] for n in PELVIS]), mine, atol=1e-6)

        # a body renamed: the model changes with it
        live.rename_body("pelvis", "hips")
        frames_after(live, 3)
        client.client.request_modeldef()
        wait_until(lambda: len(client.models) > 1, "the new model")
        assert [d.name for d in client.models[-1].rigid_bodies] == ["hips"]
        live.rename_body("hips", "pelvis")

        # switched off: the ports are free and no frame after the switch arrives
        final = live.stop_natnet()
        last = live.snapshot(images=False, cameras=[]).index
        assert final is not None and not final.serving and not live.natnet.serving
        assert ports_free(ports)
        frames_after(live, 20)
        # (the frame after the last shown may have been on its way out as it stopped)
        assert max(f.prefix.frame_number for f in client.received()) <= last + 1
        assert live.natnet.frames_sent == final.frames_sent
    assert live.stop_natnet() is None  # off already


@pytest.mark.parametrize("which, label", [(0, "NatNet command port"), (1, "NatNet data port")])
def test_a_port_in_use_is_one_line_and_starts_nothing(live: Session, which: int,
                                                      label: str) -> None:
    ports = free_udp_ports(2)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind((LOOPBACK, ports[which]))
        with pytest.raises(InputError) as caught:
            live.start_natnet(LOOPBACK, *ports)
    message = str(caught.value)
    assert len(message.splitlines()) == 1
    assert f"{label} {ports[which]}" in message and "in use" in message
    assert not live.natnet.serving and ports_free(ports)


def test_the_model_follows_names_and_bodies_and_unlabelled_markers_go_unlabelled() -> None:
    """LiveNatNet alone (the session's part of it), fed made-up frames."""
    from openmocap.bodies.model import RigidBody

    said: list[tuple[str, str]] = []
    served = LiveNatNet(lambda level, text: said.append((level, text)), PLACEHOLDER)
    ports = free_udp_ports(2)
    served.start(host=LOOPBACK, command_port=ports[0], data_port=ports[1], names=["Hips"])
    xyz = np.array([[1000.0, 0.0, 500.0], [0.0, 200.0, 100.0], [np.nan] * 3])

    def frame(names: list[str]) -> Markers3D:
        m = len(names)
        return Markers3D(names, xyz[:m], np.zeros(m), np.ones((m, 2), bool))

    try:
        with Client(ports) as client:
            wait_until(lambda: client.models and served.status.clients, "the client")
            assert list(client.models[0].marker_sets[0].marker_names) == ["Hips"]
            index = 0

            def serve(names: list[str], bodies: list = ()) -> object:
                """Submit frames until the client got one; the newest it got."""
                nonlocal index
                seen = len(client.received())
                for _ in range(int(WAIT / 0.02)):
                    index += 1
                    served.submit(index, frame(names), 100.0, 0.001, bodies)
                    time.sleep(0.02)
                    if len(client.received()) > seen:
                        return client.received()[-1]
                raise AssertionError("no frame arrived")

            got = serve(["Hips", "M001", PLACEHOLDER])
            assert np.allclose([m.pos for m in got.labeled_markers],
                               [(1.0, 0.0, 0.5), (0.0, 0.2, 0.1)])  # m; no placeholder
            assert np.allclose(got.unlabeled_marker_pos, [(0.0, 0.2, 0.1)])
            # a column renamed (labels changed): a new model (natnet 0.3 reads no 4.1
            # suffix, so not the frame's models-changed flag: the model is asked for again)
            serve(["Head", "Hips", PLACEHOLDER])
            client.client.request_modeldef()
            wait_until(lambda: len(client.models) > 1, "the new model")
            assert list(client.models[-1].marker_sets[0].marker_names) == ["Head", "Hips"]
            # bodies defined: in the model, untracked without poses
            body = RigidBody("drone", 4, np.array([[0.0, 0, 0], [100, 0, 0], [0, 80, 0]]))
            got = serve(["Head", "Hips"], [body])
            assert [(b.id_num, b.tracking_valid) for b in got.rigid_bodies] == [(4, False)]
            client.client.request_modeldef()
            wait_until(lambda: len(client.models) > 2, "the model with the body")
            assert [d.name for d in client.models[-1].rigid_bodies] == ["drone"]
            assert served.status.error is None and not said
    finally:
        served.stop()
    assert not served.serving and ports_free(ports)


def test_a_bad_multicast_group_is_one_line_and_binds_nothing() -> None:
    ports = free_udp_ports(2)
    with pytest.raises(InputError) as caught:  # refused before any socket is made
        LiveNatNet().start(host=LOOPBACK, command_port=ports[0], data_port=ports[1],
                           multicast="10.1.2.3")
    assert str(caught.value) == ("NatNet multicast group: 10.1.2.3 is not a multicast "
                                 "group (224.0.0.0/4)")
    assert ports_free(ports)


def test_closing_the_session_stops_the_server(live: Session) -> None:
    ports = free_udp_ports(2)
    live.start_natnet(LOOPBACK, *ports)
    live.close()
    assert not live.natnet.serving and ports_free(ports)
