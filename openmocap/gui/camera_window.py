"""One camera's window: the live image, its POIs, their labels and the tracker's gates.

A left click near a POI asks for its label (the main window opens the
semantic selection); a right click near a labelled POI clears its label; a shift-click
selects (or unselects) the 3D marker there, for a new rigid body.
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
SELECTED_COLOUR = QtGui.QColor(255, 64, 217)
TEXT_COLOUR = QtGui.QColor(140, 255, 160)
POI_RADIUS_PX = 6.0
"""Radius of the POI rings on screen, whatever the zoom."""


def _pen(colour: QtGui.QColor, width: float = 1.0,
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
        self.selected = np.empty((0, 2))
        self.font = QtGui.QFont("Sans", 8)
        self._texts: dict[str, QtGui.QStaticText] = {}
        # One-pixel solid pens: Qt's fast path for outlines (wider or dashed ones are
        # stroked, several times slower).
        self.pens = {
            "poi": _pen(POI_COLOUR), "label": _pen(LABEL_COLOUR),
            "coast": _pen(COAST_COLOUR), "gate": _pen(GATE_COLOUR),
            "highlight": _pen(HIGHLIGHT_COLOUR, 3.0), "text": _pen(TEXT_COLOUR),
            "selected": _pen(SELECTED_COLOUR),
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
        painter.setBrush(QtCore.Qt.BrushStyle.NoBrush)
        xy, measured = state.xy, state.measured
        r = POI_RADIUS_PX / scale
        # Every ring of a kind is one path, drawn in one call.
        rings = [("gate", xy[state.gates > 0], state.gates[state.gates > 0]),
                 ("poi", state.pois.xy, np.full(len(state.pois), r)),
                 ("label", xy[measured], np.full(int(measured.sum()), 1.25 * r)),
                 ("coast", xy[~measured], np.full(int((~measured).sum()), 1.25 * r))]
        if len(self.selected):
            rings.append(("selected", self.selected, np.full(len(self.selected), 1.7 * r)))
        if self.highlight is not None:
            rings.append(("highlight", np.array([self.highlight], dtype=np.float64),
                          np.array([2 * r])))
        for pen, centres, radii in rings:
            if len(centres):
                painter.setPen(self.pens[pen])
                painter.drawPath(_rings_path(centres, radii))
        if state.labels:
            # Names in screen pixels, so that they keep their size when zooming.
            point = QtCore.QPointF
            t = transform
            affine = np.array([[t.m11(), t.m12()], [t.m21(), t.m22()]])
            at = xy @ affine + np.array([t.dx(), t.dy()])
            painter.save()
            painter.resetTransform()
            painter.setFont(self.font)
            painter.setPen(self.pens["text"])
            for name, (x, y) in zip(state.labels, at.tolist(), strict=True):
                painter.drawStaticText(point(x + POI_RADIUS_PX + 2, y - 14), self._text(name))
            painter.restore()


_RING = np.exp(2j * np.pi * np.arange(25) / 24)
"""A circle as a closed polygon of 24 sides (the first vertex repeated)."""


def _rings_path(centres: np.ndarray, radii: np.ndarray) -> QtGui.QPainterPath:
    """One path of circles, centres (n, 2) and radii (n,) in item coordinates."""
    points = centres[:, 0:1] + 1j * centres[:, 1:2] + radii[:, None] * _RING
    connect = np.ones(points.shape, dtype=bool)
    connect[:, -1] = False  # no segment from one circle to the next
    return pg.arrayToQPath(points.real.ravel(), points.imag.ravel(), connect.ravel(),
                           finiteCheck=False)


def _shrink(image: np.ndarray, step: int) -> np.ndarray:
    """(h, w) uint8 -> (h // step, w // step), each pixel the brightest of its block, so that
    a marker one pixel across still shows."""
    h, w = image.shape
    rows = image[: h - h % step : step]
    for k in range(1, step):
        rows = np.maximum(rows, image[k : h - h % step : step])
    out = rows[:, : w - w % step : step]
    for k in range(1, step):
        out = np.maximum(out, rows[:, k : w - w % step : step])
    return np.ascontiguousarray(out)


class CameraWindow(QtWidgets.QWidget):
    """Shows :class:`~openmocap.session.CameraState` s; emits clicks in image pixels."""

    poi_clicked = QtCore.Signal(str, float, float)
    """(camera, x, y) px: a left click."""
    clear_clicked = QtCore.Signal(str, float, float)
    """(camera, x, y) px: a right click."""
    select_clicked = QtCore.Signal(str, float, float)
    """(camera, x, y) px: a shift-click (left button)."""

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

    def set_selection(self, xy: np.ndarray) -> None:
        """Ring the selected markers at (k, 2) px (redrawn only when they moved)."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        if xy.shape != self.overlay.selected.shape or not np.array_equal(xy, self.overlay.selected):
            self.overlay.selected = xy
            self.overlay.update()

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
        shift = bool(event.modifiers() & QtCore.Qt.KeyboardModifier.ShiftModifier)
        if event.button() == QtCore.Qt.MouseButton.LeftButton and shift:
            event.accept()
            self.select_clicked.emit(self.name, x, y)
        elif event.button() == QtCore.Qt.MouseButton.LeftButton:
            event.accept()
            self.poi_clicked.emit(self.name, x, y)
        elif event.button() == QtCore.Qt.MouseButton.RightButton:
            event.accept()
            self.clear_clicked.emit(self.name, x, y)
