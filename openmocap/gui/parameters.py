"""The parameters panel: detection and tracking settings, applied live."""

from __future__ import annotations

from collections.abc import Callable

from PySide6 import QtCore, QtWidgets

from openmocap.errors import InputError
from openmocap.session import LIVE_SETTINGS, Session

FIELDS = (
    # section, key, label, minimum, maximum, step, decimals (0: an integer)
    ("detection", "threshold", "Threshold (0-255)", 0, 255, 1, 0),
    ("detection", "min_area_pct", "Minimum area (% of image)", 0.0, 100.0, 0.0005, 4),
    ("detection", "max_area_pct", "Maximum area (% of image)", 0.0001, 100.0, 0.05, 4),
    ("tracking", "alpha", "Alpha", 0.01, 2.0, 0.05, 2),
    ("tracking", "beta", "Beta", 0.0, 2.0, 0.05, 2),
    ("tracking", "gate_pct", "Gate (% of image diagonal)", 0.05, 50.0, 0.1, 2),
)
RESTART_DELAY_MS = 400
"""A setting that restarts the core waits this long for the spin box to settle."""


class ParametersPanel(QtWidgets.QWidget):
    """Spin boxes bound to the session's settings; ``error`` reports a refused value."""

    error = QtCore.Signal(str)

    def __init__(self, session: Session, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self.setObjectName("parameters")
        self.session = session
        self.boxes: dict[tuple[str, str], QtWidgets.QAbstractSpinBox] = {}
        self._pending: dict[tuple[str, str], float] = {}
        self._timer = QtCore.QTimer(self)
        self._timer.setSingleShot(True)
        self._timer.setInterval(RESTART_DELAY_MS)
        self._timer.timeout.connect(self._apply_pending)
        form = QtWidgets.QFormLayout(self)
        for section, key, label, low, high, step, decimals in FIELDS:
            if decimals == 0:
                box: QtWidgets.QAbstractSpinBox = QtWidgets.QSpinBox()
            else:
                box = QtWidgets.QDoubleSpinBox()
                box.setDecimals(decimals)
            box.setRange(low, high)
            box.setSingleStep(step)
            box.setKeyboardTracking(False)
            box.setObjectName(f"{section}.{key}")
            form.addRow(label, box)
            self.boxes[(section, key)] = box
            box.valueChanged.connect(self._changer(section, key))
        self.mode = None
        if hasattr(self.session.settings.reconstruction, "mode"):
            from openmocap.settings import RECONSTRUCTION_MODES

            self.mode = QtWidgets.QComboBox()
            self.mode.setObjectName("reconstruction.mode")
            self.mode.addItems(list(RECONSTRUCTION_MODES))
            self.mode.setToolTip("labelled: the original's 2D tracker per camera follows the "
                                 "labels; tracks: markers matched across cameras and tracked "
                                 "in 3D, labels name them")
            self.mode.currentTextChanged.connect(
                lambda text: self._apply("reconstruction", "mode", text))
            form.addRow("Reconstruction", self.mode)
        self.note = QtWidgets.QLabel("Threshold, areas, alpha and beta apply to the next "
                                     "frame; the gate and the mode restart tracking from the "
                                     "current labels.")
        self.note.setWordWrap(True)
        self.note.setStyleSheet("color: #888;")
        form.addRow(self.note)
        self.refresh()

    def refresh(self) -> None:
        """Show the session's values (after loading settings)."""
        for (section, key), box in self.boxes.items():
            value = getattr(getattr(self.session.settings, section), key)
            box.blockSignals(True)
            box.setValue(value)
            box.blockSignals(False)
        if self.mode is not None:
            self.mode.blockSignals(True)
            self.mode.setCurrentText(self.session.settings.reconstruction.mode)
            self.mode.blockSignals(False)

    def _changer(self, section: str, key: str) -> Callable[[float], None]:
        def changed(value: float) -> None:
            if (section, key) in LIVE_SETTINGS:
                self._apply(section, key, value)
            else:
                self._pending[(section, key)] = value
                self._timer.start()
        return changed

    def _apply_pending(self) -> None:
        pending, self._pending = self._pending, {}
        for (section, key), value in pending.items():
            self._apply(section, key, value)

    def flush(self) -> None:
        """Apply a change still waiting for its spin box to settle."""
        if self._timer.isActive():
            self._timer.stop()
            self._apply_pending()

    def _apply(self, section: str, key: str, value: float | str) -> None:
        box = self.boxes.get((section, key))
        if isinstance(box, QtWidgets.QSpinBox):
            value = int(value)
        try:
            self.session.set_setting(section, key, value)
        except InputError as err:
            self.error.emit(str(err))
            self.refresh()
