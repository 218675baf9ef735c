"""One camera's window: the live image, its POIs, their labels and the tracker's gates.

A left click near a POI asks for its label (the main window opens the
semantic selection); a right click near a labelled POI clears its label.
"""

from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtGui, QtWidgets

from openmocap.session import CameraState

POI_COLOUR = QtGui.QColor(255, 170, 0)
LABEL_COLOUR = QtGui.QColor(60, 220, 90)
COAST_COLOUR = QtGui.QColor(220, 220, 60)
GATE_COLOUR = QtGui.QColor(80, 160, 255, 120)
HIGHLIGHT_COLOUR = QtGui.QColor(255, 60, 200)
TEXT_COLOUR = QtGui.QColor(140, 255, 160)
POI_RADIUS_PX = 6.0
"""Radius of the POI rings on screen, whatever the zoom."""


def _pen(colour: QtGui.QColor, width: float = 1.5,
         style: QtCore.Qt.PenStyle = QtCore.Qt.PenStyle.SolidLine) -> QtGui.QPen:
    pen = QtGui.QPen(colour, width, style)
    pen.setCosmetic(True)
    return pen


class Overlay(pg.GraphicsObject):
    """POIs, labelled tracks, gates and names of one frame, drawn in one pass.

    One item, not one per marker: each item Qt draws is a call into Python,
    which must take the interpreter lock from the capture threads.
    """

    def __init__(self, size: tuple[int, int]) -> None:
        super().__init__()
        self._rect = QtCore.QRectF(-0.5, -0.5, float(size[0]), float(size[1]))
        self.state: CameraState | None = None
        self.highlight: tuple[float, float] | None = None
        self.font = QtGui.QFont("Sans", 8)
        self._texts: dict[str, QtGui.QStaticText] = {}
        self.pens = {
            "poi": _pen(POI_COLOUR), "label": _pen(LABEL_COLOUR, 2.0),
            "coast": _pen(COAST_COLOUR, 1.0, QtCore.Qt.PenStyle.DashLine),
            "gate": _pen(GATE_COLOUR, 1.0), "highlight": _pen(HIGHLIGHT_COLOUR, 3.0),
            "text": _pen(TEXT_COLOUR),
        }

    def _text(self, name: str) -> QtGui.QStaticText:
        """The name laid out once (drawing laid-out text is several times cheaper)."""
        text = self._texts.get(name)
        if text is None:
            text = QtGui.QStaticText(name)
            text.prepare(QtGui.QTransform(), self.font)
            self._texts[name] = text
        return text

    def set_state(self, state: CameraState | None) -> None:
        self.state = state
        self.update()

    def set_highlight(self, xy: tuple[float, float] | None) -> None:
        self.highlight = xy
        self.update()

    def boundingRect(self) -> QtCore.QRectF:  # noqa: N802 - Qt's name
        return self._rect

    def paint(self, painter: QtGui.QPainter, *args) -> None:
        state = self.state
        if state is None:
            return
        transform = painter.transform()
        scale = max(abs(transform.m11()), 1e-6)  # screen px per image px
        point = QtCore.QPointF
        painter.setBrush(QtCore.Qt.BrushStyle.NoBrush)
        xy, measured = state.xy, state.measured
        if len(xy):
            painter.setPen(self.pens["gate"])
            for (x, y), g in zip(xy.tolist(), state.gates.tolist(), strict=True):
                if g > 0:
                    painter.drawEllipse(point(x, y), g, g)
        r = POI_RADIUS_PX / scale
        painter.setPen(self.pens["poi"])
        for x, y in state.pois.xy.tolist():
            painter.drawEllipse(point(x, y), r, r)
        painter.setPen(self.pens["label"])
        for (x, y), m in zip(xy.tolist(), measured.tolist(), strict=True):
            if m:
                painter.drawEllipse(point(x, y), 1.25 * r, 1.25 * r)
        painter.setPen(self.pens["coast"])
        for (x, y), m in zip(xy.tolist(), measured.tolist(), strict=True):
            if not m:
                painter.drawEllipse(point(x, y), 1.25 * r, 1.25 * r)
        if self.highlight is not None:
            painter.setPen(self.pens["highlight"])
            painter.drawEllipse(point(*self.highlight), 2 * r, 2 * r)
        if state.labels:
            # Names in screen pixels, so that they keep their size when zooming.
            painter.save()
            painter.resetTransform()
            painter.setFont(self.font)
            painter.setPen(self.pens["text"])
            for name, (x, y) in zip(state.labels, xy.tolist(), strict=True):
                at = transform.map(point(x, y))
                painter.drawStaticText(point(at.x() + POI_RADIUS_PX + 2, at.y() - 14),
                                       self._text(name))
            painter.restore()


def _shrink(image: np.ndarray, step: int) -> np.ndarray:
    """(h, w) uint8 -> (h // step, w // step), each pixel the brightest of its block, so that
    a marker one pixel across still shows."""
    h, w = image.shape
    h, w = h - h % step, w - w % step
    return image[:h, :w].reshape(h // step, step, w // step, step).max(axis=(1, 3))


class CameraWindow(QtWidgets.QWidget):
    """Shows :class:`~openmocap.session.CameraState` s; emits clicks in image pixels."""

    poi_clicked = QtCore.Signal(str, float, float)
    """(camera, x, y) px: a left click."""
    clear_clicked = QtCore.Signal(str, float, float)
    """(camera, x, y) px: a right click."""

    def __init__(self, name: str, size: tuple[int, int],
                 parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self.name = name
        self.size_px = size
        self.setObjectName(f"camera_{name}")
        self.setWindowTitle(f"{name} ({size[0]}×{size[1]})")
        self.view = pg.GraphicsView()
        self.view.setBackground("k")
        self.box = pg.ViewBox(lockAspect=True, invertY=True, enableMenu=False)
        self.view.setCentralItem(self.box)
        self.image = pg.ImageItem(axisOrder="row-major")
        # Pixel (r, c) has its centre at (x, y) = (c, r): the image's corner is at -0.5.
        self.image.setPos(-0.5, -0.5)
        self.image.setLevels((0, 255))
        self.box.addItem(self.image)
        self.overlay = Overlay(size)
        self.box.addItem(self.overlay)
        self.box.setRange(xRange=(-0.5, size[0] - 0.5), yRange=(-0.5, size[1] - 0.5),
                          padding=0.0)
        self.box.setLimits(xMin=-size[0], xMax=2 * size[0], yMin=-size[1], yMax=2 * size[1])
        self.view.scene().sigMouseClicked.connect(self._clicked)
        self.caption = QtWidgets.QLabel(name)
        self.caption.setObjectName("caption")
        self.caption.setStyleSheet("color: #ccc; background: #222; padding: 1px 4px;")
        layout = QtWidgets.QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.setSpacing(0)
        layout.addWidget(self.view, 1)
        layout.addWidget(self.caption)
        self.state: CameraState | None = None
        self._step = 0
        self.updates = 0
        self.setMinimumSize(200, 160)

    def sizeHint(self) -> QtCore.QSize:  # noqa: N802 - Qt's name
        return QtCore.QSize(400, 320)

    # ----------------------------------------------------------------------------------------

    def show_state(self, state: CameraState, paused: bool = False) -> None:
        """Draw one frame: the image (levels fixed, decimated to the window's size), POIs,
        labels, gates."""
        self.state = state
        image = state.image
        if image is not None:
            step = self._decimation(image.shape[1])
            shown = _shrink(image, step) if step > 1 else image
            self.image.setImage(shown, autoLevels=False, levels=(0, 255))
            if step != self._step:
                # The shown pixels still span the image's coordinates (pixel centres at
                # integers), whatever the shrinking.
                h, w = shown.shape
                self.image.setRect(QtCore.QRectF(-0.5, -0.5, float(w * step), float(h * step)))
                self._step = step
        self.overlay.set_state(state)
        fps = "paused" if paused else f"{state.fps:5.1f} fps"
        self.caption.setText(f"{state.name}  frame {state.index}  ·  {len(state.pois)} POIs  ·  "
                             f"{int(state.measured.sum())}/{len(state.labels)} labels  ·  {fps}")
        self.updates += 1

    def _decimation(self, width: int) -> int:
        """Shrink the image n times when the window shows it at most 1/n of its size
        (n = 2 once the window is narrower than 80 % of the image)."""
        shown = max(self.view.width() * self.devicePixelRatioF(), 1.0)
        return int(min(max(round(width / shown), 1), 4))

    def set_highlight(self, xy: tuple[float, float] | None) -> None:
        """Ring the POI being labelled (None: no ring)."""
        self.overlay.set_highlight(xy)

    # ----------------------------------------------------------------------------------------

    def view_to_widget(self, x: float, y: float) -> QtCore.QPoint:
        """Widget (viewport) coordinates of image pixel (x, y): for tests that click."""
        scene = self.box.mapViewToScene(QtCore.QPointF(x, y))
        return self.view.mapFromScene(scene)

    def _clicked(self, event) -> None:  # noqa: ANN001 - pyqtgraph's MouseClickEvent
        if event.double():
            return
        point = self.box.mapSceneToView(event.scenePos())
        x, y = float(point.x()), float(point.y())
        if event.button() == QtCore.Qt.MouseButton.LeftButton:
            event.accept()
            self.poi_clicked.emit(self.name, x, y)
        elif event.button() == QtCore.Qt.MouseButton.RightButton:
            event.accept()
            self.clear_clicked.emit(self.name, x, y)
