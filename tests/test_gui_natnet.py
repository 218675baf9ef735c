"""Stream -> "Stream to NatNet clients" in the window (Qt's offscreen platform): the action
starts the session's NatNet server on the ports of Stream -> NatNet ports…, the `natnet`
client from PyPI gets frames on 127.0.0.1 (unicast; never multicast), the status bar counts
the clients and frames, the action again stops it, and a port in use is one line in the
message bar and its history."""

from __future__ import annotations

import os

os.environ["QT_QPA_PLATFORM"] = "offscreen"  # before Qt starts: no display needed

import socket  # noqa: E402
import threading  # noqa: E402

import pytest  # noqa: E402

from openmocap.gui.natnet_dialog import NatNetDialog, NatNetOptions  # noqa: E402
from openmocap.session import synthetic_session  # noqa: E402

natnet = pytest.importorskip("natnet")

WAIT_MS = 60_000
LOOPBACK = "127.0.0.1"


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


@pytest.fixture
def window(qtbot):
    from openmocap.gui.main_window import MainWindow

    win = MainWindow(synthetic_session(), opengl=False)
    qtbot.addWidget(win)
    win.show()
    win.start()
    qtbot.waitUntil(lambda: win.session.snapshot(images=False, cameras=[]) is not None,
                    timeout=WAIT_MS)
    yield win
    win.close()


def test_the_stream_action_serves_a_client_and_stops(window, qtbot) -> None:
    session = window.session
    menu = next(a.menu() for a in window.menuBar().actions() if a.text() == "S&tream")
    assert [a.text() for a in menu.actions()] == ["Stream to NatNet clients", "NatNet ports…"]
    assert window.natnet_action.isCheckable() and not window.natnet_action.isChecked()
    ports = free_udp_ports(2)
    window.natnet_ports(host=LOOPBACK, command_port=ports[0], data_port=ports[1])
    assert not session.natnet.serving  # the ports are set; the switch is still off

    window.natnet_action.trigger()
    assert session.natnet.serving and window.natnet_action.isChecked()
    assert window.message_bar.level == "info"
    assert f"command port {ports[0]}, data port {ports[1]} (unicast)" in window.message_bar.text()
    frames: list = []
    lock = threading.Lock()

    def got(frame) -> None:  # noqa: ANN001
        with lock:
            frames.append(frame.prefix.frame_number)

    client = natnet.NatNetClient(server_ip_address=LOOPBACK, local_ip_address=LOOPBACK,
                                 command_port=ports[0], data_port=ports[1],
                                 use_multicast=False)
    client.on_data_frame_received_event.handlers.append(got)
    try:
        client.connect(timeout=WAIT_MS / 1000)
        client.run_async()
        qtbot.waitUntil(lambda: len(frames) >= 10, timeout=WAIT_MS)
        qtbot.waitUntil(lambda: window.natnet_label.text().startswith(
            f"NatNet {ports[0]}/{ports[1]}: 1 client · "), timeout=WAIT_MS)
        with lock:
            assert frames == sorted(frames)

        window.natnet_action.trigger()  # off
        assert not session.natnet.serving and not window.natnet_action.isChecked()
        assert window.natnet_label.text() == ""
        assert window.message_bar.text().startswith("NatNet stopped (")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind((LOOPBACK, ports[0]))  # free again
    finally:
        client.shutdown()


def test_a_port_in_use_is_one_line_in_the_message_history(window) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind((LOOPBACK, 0))
        port = taken.getsockname()[1]
        window.natnet_ports(host=LOOPBACK, command_port=free_udp_ports(1)[0], data_port=port)
        window.natnet_action.trigger()
    assert not window.session.natnet.serving and not window.natnet_action.isChecked()
    last = window.message_bar.history[-1]
    assert last.level == "error" and len(last.text.splitlines()) == 1
    assert f"NatNet data port {port}" in last.text and "in use" in last.text
    assert window.natnet_label.text() == ""


def test_the_ports_dialog_edits_the_options(qtbot) -> None:
    options = NatNetOptions()
    assert (options.host, options.command_port, options.data_port) == (LOOPBACK, 1510, 1511)
    dialog = NatNetDialog(options)
    qtbot.addWidget(dialog)
    dialog.host.setText("0.0.0.0")
    dialog.command_port.setValue(4510)
    dialog.data_port.setValue(4511)
    dialog.accept()
    assert options.as_kwargs() == {"host": "0.0.0.0", "command_port": 4510,
                                   "data_port": 4511, "multicast": None}
