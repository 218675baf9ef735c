"""Stream -> NatNet ports…: where "Stream to NatNet clients" serves (the address, the
command and data UDP ports, and an optional multicast group), and the status bar's text.

The dialog only edits a :class:`NatNetOptions`; the window starts and stops the server
through :meth:`~openmocap.session.Session.start_natnet` and ``stop_natnet``.
"""

from __future__ import annotations

from dataclasses import dataclass

from PySide6 import QtWidgets

from openmocap.output.natnet.live import DEFAULT_COMMAND_PORT, DEFAULT_DATA_PORT, NatNetStatus


@dataclass
class NatNetOptions:
    """Where the switch serves: ``host`` (127.0.0.1: this machine only; 0.0.0.0: every
    interface), the UDP ports, and ``multicast`` (a group, or None: unicast to each
    client)."""

    host: str = "127.0.0.1"
    command_port: int = DEFAULT_COMMAND_PORT
    data_port: int = DEFAULT_DATA_PORT
    multicast: str | None = None

    def as_kwargs(self) -> dict:
        return {"host": self.host, "command_port": self.command_port,
                "data_port": self.data_port, "multicast": self.multicast}


def status_text(status: NatNetStatus) -> str:
    """The status bar's NatNet indicator: clients and frames sent (empty when off)."""
    if not status.serving:
        return ""
    clients = f"{status.clients} client{'s' * (status.clients != 1)}"
    text = f"NatNet {status.command_port}/{status.data_port}: {clients} · " \
           f"{status.frames_sent:,} frames"
    if status.dropped:
        text += f" · {status.dropped:,} dropped"
    return text + (" · stopped (see messages)" if status.error else "")


class NatNetDialog(QtWidgets.QDialog):
    """Edits ``options`` in place when accepted."""

    def __init__(self, options: NatNetOptions, parent: QtWidgets.QWidget | None = None
                 ) -> None:
        super().__init__(parent)
        self.setWindowTitle("NatNet ports")
        self.setObjectName("natnet_dialog")
        self.options = options
        self.host = QtWidgets.QLineEdit(options.host)
        self.host.setToolTip("127.0.0.1: clients on this machine only; 0.0.0.0: every "
                             "interface (clients on the network)")
        self.command_port = QtWidgets.QSpinBox()
        self.data_port = QtWidgets.QSpinBox()
        for box, value in ((self.command_port, options.command_port),
                           (self.data_port, options.data_port)):
            box.setRange(1, 65535)
            box.setValue(value)
        self.multicast = QtWidgets.QLineEdit(options.multicast or "")
        self.multicast.setPlaceholderText("none: unicast to each client")
        self.multicast.setToolTip("Send frames to this group (e.g. 239.255.42.99) instead")
        form = QtWidgets.QFormLayout(self)
        form.addRow("Address", self.host)
        form.addRow("Command port", self.command_port)
        form.addRow("Data port", self.data_port)
        form.addRow("Multicast group", self.multicast)
        buttons = QtWidgets.QDialogButtonBox(QtWidgets.QDialogButtonBox.StandardButton.Ok
                                             | QtWidgets.QDialogButtonBox.StandardButton.Cancel)
        buttons.accepted.connect(self.accept)
        buttons.rejected.connect(self.reject)
        form.addRow(buttons)

    def accept(self) -> None:
        self.options.host = self.host.text().strip() or "127.0.0.1"
        self.options.command_port = self.command_port.value()
        self.options.data_port = self.data_port.value()
        self.options.multicast = self.multicast.text().strip() or None
        super().accept()
