"""The 3D preview (pyqtgraph.opengl): markers and their names, bones, camera frusta, the floor,
and each tracked rigid body's axes (x red, y green, z blue) with its name.

Drag to orbit, middle-drag (or Ctrl-drag) to pan, the wheel to zoom: the
controls of :class:`pyqtgraph.opengl.GLViewWidget`. Shift-click a marker to select it
(or unselect it) for a new rigid body.
"""

from __future__ import annotations

import time

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from openmocap.bodies.model import BodyPoses
from openmocap.calibration.camera import Calibration
from openmocap.session import PICK_PX, Snapshot
from openmocap.types import MM_PER_UNIT

FRUSTUM_MM = 400.0
"""Depth of the drawn camera frusta, mm."""
MARKER_COLOUR = (0.35, 1.0, 0.45, 1.0)
BONE_COLOUR = (0.85, 0.85, 0.9, 1.0)
FRUSTUM_COLOUR = (1.0, 0.7, 0.1, 1.0)
SELECTED_COLOUR = (1.0, 0.25, 0.85, 1.0)
AXIS_MM = 250.0
"""Length of the drawn axes of a rigid body, mm."""
AXIS_COLOURS = np.array([(1.0, 0.2, 0.2, 1.0), (0.2, 1.0, 0.2, 1.0), (0.3, 0.5, 1.0, 1.0)])
"""x, y, z."""


def rotation_matrix(quaternion: np.ndarray) -> np.ndarray:
    """(B, 3, 3) rotations of (B, 4) unit quaternions x, y, z, w (scalar last)."""
    q = np.asarray(quaternion, np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def body_axes(poses: BodyPoses | None, mm_per_unit: float = 1.0, length_mm: float = AXIS_MM
              ) -> tuple[np.ndarray, np.ndarray]:
    """The axes of each tracked body as line segments: (6T, 3) end points in world units
    (pivot to x, pivot to y, pivot to z per body) and their (6T, 4) colours; nothing for a
    body not tracked."""
    if poses is None:
        return np.zeros((0, 3)), np.zeros((0, 4))
    ok = np.asarray(poses.tracked, bool) & np.isfinite(poses.position).all(axis=1)
    ok &= np.isfinite(poses.quaternion).all(axis=1)
    if not ok.any():
        return np.zeros((0, 3)), np.zeros((0, 4))
    pivot = poses.position[ok] / mm_per_unit
    ends = pivot[:, None] + rotation_matrix(poses.quaternion[ok]).transpose(0, 2, 1) * (
        length_mm / mm_per_unit)  # row k of R^T: the body's axis k in the world
    pos = np.stack([np.repeat(pivot[:, None], 3, axis=1), ends], axis=2).reshape(-1, 3)
    colour = np.tile(np.repeat(AXIS_COLOURS, 2, axis=0), (int(ok.sum()), 1))
    return pos, colour


def pick_on_screen(xyz: np.ndarray, mvp: np.ndarray, size: tuple[float, float],
                   xy: tuple[float, float], radius: float = PICK_PX) -> int:
    """The row of ``xyz`` (n, 3) whose projection by ``mvp`` (4, 4) into a view of ``size``
    (w, h) px is nearest ``xy`` (px, y down), within ``radius`` px; -1 for none."""
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    if not len(xyz):
        return -1
    clip = np.column_stack([xyz, np.ones(len(xyz))]) @ np.asarray(mvp, np.float64).T
    front = (clip[:, 3] > 1e-9) & np.isfinite(clip).all(axis=1)
    ndc = clip[:, :2] / np.where(front, clip[:, 3], 1.0)[:, None]
    w, h = size
    screen = np.column_stack([(ndc[:, 0] + 1) * 0.5 * w, (1 - ndc[:, 1]) * 0.5 * h])
    distance = np.where(front, np.linalg.norm(screen - np.asarray(xy, np.float64), axis=1),
                        np.inf)
    row = int(np.argmin(distance))
    return row if distance[row] <= radius else -1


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
    a benchmark reads them. ``marker_picked(name)``: a marker was shift-clicked.
    """

    marker_picked = QtCore.Signal(str)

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

            def mousePressEvent(self, event) -> None:  # noqa: N802, ANN001 - Qt's
                shift = QtCore.Qt.KeyboardModifier.ShiftModifier
                if (event.button() == QtCore.Qt.MouseButton.LeftButton
                        and event.modifiers() & shift):
                    preview.pick(event.position().x(), event.position().y())
                    event.accept()
                    return
                super().mousePressEvent(event)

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
        self.selected = gl.GLScatterPlotItem(pos=np.zeros((0, 3)), size=16.0,
                                             color=SELECTED_COLOUR, pxMode=True)
        self.selected.setGLOptions("translucent")
        self.axes = gl.GLLinePlotItem(pos=np.zeros((0, 3)), mode="lines", width=3.0,
                                      color=np.zeros((0, 4)), antialias=False)
        from OpenGL import GL

        self.axes.setGLOptions({GL.GL_DEPTH_TEST: False, GL.GL_BLEND: False})  # on top
        for item in (self.grid, self.frusta, self.bones, self.selected, self.markers, self.axes):
            self.gl.addItem(item)
        self.names = _Names(gl.GLGraphicsItem.GLGraphicsItem)
        self.gl.addItem(self.names.item)
        self.body_names = _Names(gl.GLGraphicsItem.GLGraphicsItem)
        self.body_names.colour = QtGui.QColor(255, 230, 120)
        self.gl.addItem(self.body_names.item)
        self.show_names = True
        self._shown_markers: tuple[list[str], np.ndarray] = ([], np.zeros((0, 3)))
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

    def show_snapshot(self, snapshot: Snapshot, selected: list[str] | tuple[str, ...] = ()
                      ) -> None:
        """Draw a frame's markers, bones and rigid bodies; ``selected`` markers ringed."""
        markers = snapshot.markers
        if self.gl is None or markers is None:
            return
        xyz = markers.xyz
        seen = np.isfinite(xyz).all(axis=1)
        self.markers.setData(pos=xyz[seen] if seen.any() else np.zeros((0, 3)))
        self._shown_markers = ([n for n, ok in zip(markers.names, seen, strict=True) if ok],
                               xyz[seen])
        chosen = set(selected)
        ringed = seen & np.array([n in chosen for n in markers.names], bool)
        self.selected.setData(pos=xyz[ringed] if ringed.any() else np.zeros((0, 3)))
        self.show_bodies(snapshot.bodies)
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

    def show_bodies(self, poses: BodyPoses | None) -> None:
        """Draw the axes and the name of each tracked body of ``poses`` (none of the others)."""
        if self.gl is None:
            return
        unit = MM_PER_UNIT.get(self.calibration.units, 1.0)
        pos, colour = body_axes(poses, unit)
        self.axes.setData(pos=pos, color=colour)
        self.axes.setVisible(len(pos) > 0)
        if poses is None or not len(pos):
            self.body_names.set_data([], np.zeros((0, 3)))
            return
        ok = np.asarray(poses.tracked, bool) & np.isfinite(poses.position).all(axis=1)
        ok &= np.isfinite(poses.quaternion).all(axis=1)
        self.body_names.set_data([n for n, k in zip(poses.names, ok, strict=True) if k],
                                 poses.position[ok] / unit)

    @property
    def axes_points(self) -> int:
        """End points of the body axes drawn (6 per tracked body)."""
        if self.gl is None or self.axes.pos is None or not self.axes.visible():
            return 0
        return int(len(self.axes.pos))

    def pick(self, x: float, y: float) -> str | None:
        """Emit ``marker_picked`` for the shown marker nearest view point (x, y) px (within
        :data:`~openmocap.session.PICK_PX`); its name, or None."""
        if self.gl is None:
            return None
        names, xyz = self._shown_markers
        view = self.gl
        viewport = view.getViewport()
        mvp = view.projectionMatrix(viewport, viewport) * view.viewMatrix()
        matrix = np.array(mvp.data(), np.float64).reshape(4, 4).T
        row = pick_on_screen(xyz, matrix, (view.width(), view.height()), (x, y))
        if row < 0:
            return None
        self.marker_picked.emit(names[row])
        return names[row]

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
