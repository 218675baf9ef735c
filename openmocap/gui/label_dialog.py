"""The semantic selection of a POI (thesis figure 4.6): pick a joint name, filtered by typing."""

from __future__ import annotations

from PySide6 import QtCore, QtWidgets


class LabelDialog(QtWidgets.QDialog):
    """Lists ``names`` (the joint names this camera has not used); typing filters them.

    Enter or a double click takes the highlighted name. With no names to
    offer (no skeleton loaded), the typed text is the name.
    """

    def __init__(self, camera: str, xy: tuple[float, float], names: list[str],
                 current: str | None = None, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self.setWindowTitle(f"Label a POI of {camera}")
        self.setObjectName("label_dialog")
        self.names = list(names)
        layout = QtWidgets.QVBoxLayout(self)
        where = f"POI at ({xy[0]:.1f}, {xy[1]:.1f}) px"
        if current:
            where += f", now {current!r}"
        layout.addWidget(QtWidgets.QLabel(where))
        self.filter = QtWidgets.QLineEdit()
        self.filter.setObjectName("label_filter")
        self.filter.setPlaceholderText("type to filter the joint names" if names
                                       else "type a marker name")
        self.filter.setClearButtonEnabled(True)
        layout.addWidget(self.filter)
        self.list = QtWidgets.QListWidget()
        self.list.setObjectName("label_names")
        self.list.addItems(self.names)
        layout.addWidget(self.list)
        buttons = QtWidgets.QDialogButtonBox(
            QtWidgets.QDialogButtonBox.StandardButton.Ok
            | QtWidgets.QDialogButtonBox.StandardButton.Cancel
        )
        buttons.accepted.connect(self.accept)
        buttons.rejected.connect(self.reject)
        layout.addWidget(buttons)
        self.ok_button = buttons.button(QtWidgets.QDialogButtonBox.StandardButton.Ok)
        self.filter.textChanged.connect(self._filter)
        self.filter.returnPressed.connect(self.accept)
        self.list.itemDoubleClicked.connect(lambda _item: self.accept())
        if self.list.count():
            self.list.setCurrentRow(0)
        self.filter.setFocus()
        self.resize(320, 420)
        self._update_ok()

    def _filter(self, text: str) -> None:
        needle = text.strip().lower()
        first = None
        for row in range(self.list.count()):
            item = self.list.item(row)
            hidden = bool(needle) and needle not in item.text().lower()
            item.setHidden(hidden)
            if not hidden and first is None:
                first = row
        current = self.list.currentItem()
        if first is not None and (current is None or current.isHidden()):
            self.list.setCurrentRow(first)
        elif first is None:
            self.list.setCurrentRow(-1)
        self._update_ok()

    def _update_ok(self) -> None:
        self.ok_button.setEnabled(bool(self.selected_name()))

    def visible_names(self) -> list[str]:
        return [self.list.item(r).text() for r in range(self.list.count())
                if not self.list.item(r).isHidden()]

    def selected_name(self) -> str:
        """The highlighted name; the typed text when no listed name matches it."""
        item = self.list.currentItem()
        if item is not None and not item.isHidden():
            return item.text()
        text = self.filter.text().strip()
        return text if text and not self.visible_names() else ""

    def accept(self) -> None:
        if self.selected_name():
            super().accept()

    def keyPressEvent(self, event) -> None:  # noqa: N802 - Qt's name
        # Up and down move through the list while the filter has the focus.
        if event.key() in (QtCore.Qt.Key.Key_Up, QtCore.Qt.Key.Key_Down):
            self.list.setFocus()
            self.list.keyPressEvent(event)
            self.filter.setFocus()
            return
        super().keyPressEvent(event)
