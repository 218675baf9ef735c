"""The 3D preview (pyqtgraph.opengl): markers and their names, bones, camera frusta, the floor.

Drag to orbit, middle-drag (or Ctrl-drag) to pan, the wheel to zoom: the
controls of :class:`pyqtgraph.opengl.GLViewWidget`.
"""

from __future__ import annotations

import time

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from openmocap.calibration.camera import Calibration
from openmocap.session import Snapshot
from openmocap.types import MM_PER_UNIT

FRUSTUM_MM = 400.0
"""Depth of the drawn camera frusta, mm."""
MARKER_COLOUR = (0.35, 1.0, 0.45, 1.0)
BONE_COLOUR = (0.85, 0.85, 0.9, 1.0)
FRUSTUM_COLOUR = (1.0, 0.7, 0.1, 1.0)


def opengl_available() -> bool:
    """Whether this display can make an OpenGL context (the offscreen platform cannot)."""
    from PySide6.QtGui import QOffscreenSurface, QOpenGLContext

    app = QtGui.QGuiApplication.instance()
    if app is None or QtGui.QGuiApplication.platformName() in ("offscreen", "minimal"):
        return False
    context = QOpenGLContext()
    if not context.create():
        return False
    surface = QOffscreenSurface()
    surface.create()
    ok = context.makeCurrent(surface)
    if ok:
        context.doneCurrent()
    return ok


def _keep_the_lock_in_gl_calls(opengl) -> None:  # noqa: ANN001 - the OpenGL package
    """Make PyOpenGL's calls keep the interpreter lock, and check no errors.

    A ctypes call normally releases the lock, and taking it back from the busy
    capture threads costs a switch interval: with the hundred-odd calls of a
    frame, the preview would wait most of the time. A GL call is short, so
    holding the lock through it costs the capture little. This must run
    before ``OpenGL.GL`` is first imported (that builds the functions).
    """
    import ctypes

    opengl.ERROR_CHECKING = False  # read once, when OpenGL.platform is first imported
    import OpenGL.platform

    OpenGL.platform.PLATFORM.DEFAULT_FUNCTION_TYPE = ctypes.PYFUNCTYPE


def frustum_lines(calibration: Calibration, depth_mm: float = FRUSTUM_MM) -> np.ndarray:
    """(n, 3) segment end points (pairs) outlining each camera's view pyramid, world units."""
    scale = depth_mm / MM_PER_UNIT.get(calibration.units, 1.0)
    segments = []
    for camera in calibration.cameras:
        w, h = camera.size
        corners_px = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float64) - 0.5
        rays = np.linalg.solve(camera.K, np.column_stack([corners_px, np.ones(4)]).T).T
        corners_cam = rays * scale
        R, t = camera.R, camera.tvec
        corners = (corners_cam - t) @ R  # camera -> world: R^T (p - t)
        centre = camera.center
        for k in range(4):
            segments += [centre, corners[k], corners[k], corners[(k + 1) % 4]]
        # A tick on the image's top edge shows which way is up.
        top = (corners[0] + corners[1]) / 2
        segments += [top, top + (top - (corners[2] + corners[3]) / 2) * 0.15]
    return np.array(segments, dtype=np.float64).reshape(-1, 3)


def looked_at(calibration: Calibration) -> np.ndarray:
    """(3,) the point nearest every camera's optical axis: the middle of the capture volume."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for camera in calibration.cameras:
        d = camera.R[2]  # the optical axis in world coordinates
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ camera.center
    if len(calibration.cameras) < 2 or abs(np.linalg.det(A)) < 1e-9:
        return np.zeros(3)
    return np.linalg.solve(A, b)


class _Names:
    """Every marker's name, drawn in one pass (one GL item, not one per marker)."""

    def __init__(self, base: type) -> None:
        names = self

        class Item(base):
            def paint(self) -> None:
                names.paint(self)

        self.item = Item()
        self.item.setGLOptions("additive")
        self.names: list[str] = []
        self.xyz = np.zeros((0, 3))
        self.font = QtGui.QFont("Sans", 8)
        self._texts: dict[str, QtGui.QStaticText] = {}
        self.colour = QtGui.QColor(200, 255, 210)

    def _text(self, name: str) -> QtGui.QStaticText:
        text = self._texts.get(name)
        if text is None:
            text = QtGui.QStaticText(name)
            text.prepare(QtGui.QTransform(), self.font)
            self._texts[name] = text
        return text

    def set_data(self, names: list[str], xyz: np.ndarray) -> None:
        self.names, self.xyz = list(names), np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        self.item.update()

    def paint(self, item) -> None:  # noqa: ANN001 - the GL item
        if not self.names:
            return
        item.setupGLState()
        view = item.view()
        w, h = view.width(), view.height()
        mvp = np.array(item.mvpMatrix().data(), dtype=np.float64).reshape(4, 4).T
        clip = np.column_stack([self.xyz, np.ones(len(self.xyz))]) @ mvp.T
        front = clip[:, 3] > 1e-9
        ndc = clip[:, :2] / np.where(front, clip[:, 3], 1.0)[:, None]
        x = (ndc[:, 0] + 1) * 0.5 * w
        y = (1 - ndc[:, 1]) * 0.5 * h
        painter = QtGui.QPainter(view)
        painter.setPen(self.colour)
        painter.setFont(self.font)
        painter.setRenderHints(QtGui.QPainter.RenderHint.TextAntialiasing)
        point = QtCore.QPointF
        for name, px, py, ok in zip(self.names, x.tolist(), y.tolist(), front.tolist(),
                                    strict=True):
            if ok:
                painter.drawStaticText(point(px + 6, py - 15), self._text(name))
        painter.end()


class Preview3D(QtWidgets.QWidget):
    """The markers of each :class:`~openmocap.session.Snapshot`, live.

    ``paints`` counts the frames OpenGL drew, ``updates`` the snapshots shown:
    a benchmark reads them.
    """

    def __init__(self, calibration: Calibration, parent: QtWidgets.QWidget | None = None
                 ) -> None:
        super().__init__(parent)
        self.setObjectName("preview3d")
        self.setWindowTitle("3D preview")
        self.updates = 0
        self.paints = 0
        self._paint_times: list[float] = []
        layout = QtWidgets.QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        self.gl = None
        problem = None
        try:
            import OpenGL
        except ImportError:
            problem = "The 3D preview needs PyOpenGL: pip install PyOpenGL"
        if problem is None and not opengl_available():
            problem = "The 3D preview needs OpenGL, which this display lacks."
        if problem is not None:
            note = QtWidgets.QLabel(problem)
            note.setObjectName("no_opengl")
            note.setWordWrap(True)
            layout.addWidget(note)
            self.caption = note
            return

        _keep_the_lock_in_gl_calls(OpenGL)
        import pyqtgraph.opengl as gl
        from pyqtgraph.opengl.GLViewWidget import GLViewMixin
        from PySide6.QtOpenGL import QOpenGLWindow

        preview = self

        class _View(GLViewMixin, QOpenGLWindow):
            """pyqtgraph's 3D view in a window of its own, not a QOpenGLWidget: a window
            holding a QOpenGLWidget composes every widget of it through OpenGL on each
            update, which in software OpenGL costs the camera windows most of their frames."""

            def paintGL(self, *args, **kwargs) -> None:  # noqa: N802 - Qt's name
                super().paintGL(*args, **kwargs)
                preview._painted()

        self.gl = _View()
        self.gl.setBackgroundColor((18, 18, 24))
        self.container = QtWidgets.QWidget.createWindowContainer(self.gl, self)
        self.container.setObjectName("preview3d_view")
        self.container.setFocusPolicy(QtCore.Qt.FocusPolicy.ClickFocus)
        self.container.setMinimumSize(200, 150)
        layout.addWidget(self.container, 1)
        self.caption = QtWidgets.QLabel("")
        self.caption.setStyleSheet("color: #ccc; background: #222; padding: 1px 4px;")
        layout.addWidget(self.caption)
        self._gl = gl
        self.grid = gl.GLGridItem()
        self.markers = gl.GLScatterPlotItem(pos=np.zeros((0, 3)), size=9.0,
                                            color=MARKER_COLOUR, pxMode=True)
        self.markers.setGLOptions("translucent")
        self.bones = gl.GLLinePlotItem(pos=np.zeros((0, 3)), mode="lines", width=2.0,
                                       color=BONE_COLOUR, antialias=False)
        self.frusta = gl.GLLinePlotItem(pos=np.zeros((0, 3)), mode="lines", width=1.0,
                                        color=FRUSTUM_COLOUR, antialias=False)
        for item in (self.grid, self.frusta, self.bones, self.markers):
            self.gl.addItem(item)
        self.names = _Names(gl.GLGraphicsItem.GLGraphicsItem)
        self.gl.addItem(self.names.item)
        self.show_names = True
        self.set_calibration(calibration)

    def set_calibration(self, calibration: Calibration) -> None:
        """Frusta and floor grid for this rig; the view looks at the rig's centre."""
        self.calibration = calibration
        if self.gl is None:
            return
        unit = MM_PER_UNIT.get(calibration.units, 1.0)
        lines = frustum_lines(calibration)
        self.frusta.setData(pos=lines)
        centres = np.array([c.center for c in calibration.cameras]).reshape(-1, 3)
        reach = float(np.abs(centres[:, :2]).max()) if len(centres) else 3000.0 / unit
        span = max(2 * reach, 2000.0 / unit)
        step = 500.0 / unit
        size = np.ceil(span / step) * step
        self.grid.setSize(size, size, 1)
        self.grid.setSpacing(step, step, 1)
        middle = looked_at(calibration)
        middle[2] = max(middle[2], 0.0)
        from PySide6.QtGui import QVector3D

        self.gl.setCameraPosition(pos=QVector3D(*(float(v) for v in middle)),
                                  distance=0.75 * span, elevation=22, azimuth=-60)

    def show_snapshot(self, snapshot: Snapshot) -> None:
        markers = snapshot.markers
        if self.gl is None or markers is None:
            return
        xyz = markers.xyz
        seen = np.isfinite(xyz).all(axis=1)
        self.markers.setData(pos=xyz[seen] if seen.any() else np.zeros((0, 3)))
        bones = [(a, b) for a, b in snapshot.bones if seen[a] and seen[b]]
        if bones:
            pairs = np.array(bones).reshape(-1)
            self.bones.setData(pos=xyz[pairs])
        else:
            self.bones.setData(pos=np.zeros((0, 3)))
        self._set_names(markers.names, xyz, seen)
        self.updates += 1
        self.caption.setText(f"frame {snapshot.index}  ·  {int(seen.sum())}/{len(seen)} "
                             f"markers  ·  {self.paint_rate():.0f} fps drawn")

    def _set_names(self, names: list[str], xyz: np.ndarray, seen: np.ndarray) -> None:
        if self.show_names:
            self.names.set_data([n for n, ok in zip(names, seen, strict=True) if ok], xyz[seen])
        else:
            self.names.set_data([], np.zeros((0, 3)))

    def _painted(self) -> None:
        self.paints += 1
        now = time.perf_counter()
        self._paint_times.append(now)
        if len(self._paint_times) > 120:
            del self._paint_times[:60]

    def paint_rate(self, window: float = 1.0) -> float:
        """Frames drawn per second over the last ``window`` seconds."""
        now = time.perf_counter()
        times = [t for t in self._paint_times if now - t <= window]
        if len(times) < 2:
            return 0.0
        return (len(times) - 1) / max(times[-1] - times[0], 1e-9)

    def grab_image(self) -> QtGui.QImage | None:
        """What OpenGL drew last (None without OpenGL)."""
        return None if self.gl is None else self.gl.grabFramebuffer()
