"""Rigid bodies in the window: shift-click markers in a camera window or the 3D view, Bodies ->
Create rigid body, rename, save and load bodies.toml, and the 3D preview's body axes.

The camera-window test runs on Qt's offscreen platform (pytest-qt); the 3D view needs
OpenGL, so its test runs the window in a fresh interpreter on an Xvfb display, as
test_gui_preview3d does.
"""

from __future__ import annotations

import os

os.environ["QT_QPA_PLATFORM"] = "offscreen"  # before Qt starts: no display needed

import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from PySide6 import QtCore  # noqa: E402

from openmocap.bodies.model import BodyPoses, read_bodies  # noqa: E402
from openmocap.gui.display import virtual_display  # noqa: E402
from openmocap.gui.preview3d import body_axes, pick_on_screen, rotation_matrix  # noqa: E402
from openmocap.session import synthetic_session  # noqa: E402

WAIT_MS = 60_000
PELVIS = ["Hips", "LeftHip", "RightHip"]


def test_body_axes_follow_the_pose_and_skip_untracked_bodies() -> None:
    from scipy.spatial.transform import Rotation

    turn = Rotation.from_euler("zyx", [40.0, -25.0, 70.0], degrees=True)
    quaternion = np.array([turn.as_quat(), [np.nan] * 4])
    assert np.allclose(rotation_matrix(quaternion[:1])[0], turn.as_matrix())
    poses = BodyPoses(np.array([1, 2]), ("seen", "hidden"),
                      np.array([[1000.0, 500.0, 800.0], [np.nan] * 3]), quaternion,
                      np.array([0.3, np.nan]), np.array([4, 0]), np.array([True, False]))
    pos, colour = body_axes(poses, mm_per_unit=10.0, length_mm=150.0)  # a calibration in cm
    assert pos.shape == (6, 3) and colour.shape == (6, 4)
    assert np.allclose(pos[0::2], [100.0, 50.0, 80.0])  # every axis starts at the pivot
    assert np.allclose(pos[1::2] - pos[0::2], 15.0 * turn.as_matrix().T)  # along R's columns
    assert np.argmax(colour[1, :3]) == 0 and np.argmax(colour[3, :3]) == 1  # x red, y green
    untracked = BodyPoses.untracked([])
    assert body_axes(untracked)[0].shape == (0, 3) and body_axes(None)[0].shape == (0, 3)


def test_pick_on_screen_takes_the_nearest_marker_in_front() -> None:
    mvp = np.eye(4)  # clip = world: x, y in [-1, 1] fill a 200 x 100 view
    xyz = np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.0, 0.0, 0.0]])
    assert pick_on_screen(xyz, mvp, (200, 100), (150.0, 26.0)) == 1  # (0.5, 0.5) -> (150, 25)
    assert pick_on_screen(xyz, mvp, (200, 100), (10.0, 10.0)) == -1
    behind = np.array([[0.0, 0.0, 0.0, -1.0]])
    assert pick_on_screen(xyz[:1], np.diag(behind[0]), (200, 100), (100.0, 50.0)) == -1


@pytest.fixture
def window(qtbot):
    from openmocap.gui.main_window import MainWindow

    session = synthetic_session()
    win = MainWindow(session, opengl=False)
    qtbot.addWidget(win)
    win.show()
    win.start()
    qtbot.waitUntil(lambda: all(w.updates > 0 for w in win.camera_windows.values()),
                    timeout=WAIT_MS)
    yield win
    win.close()


def apart_in_a_camera(session, names: list[str]) -> tuple[str, np.ndarray] | None:
    """A camera that used every one of ``names`` in the shown frame and shows no other
    marker within 12 px of them, and their (k, 2) px there."""
    markers = session.snapshot(images=False, cameras=[]).markers
    if any(n not in markers.names for n in names):
        return None
    rows = [markers.names.index(n) for n in names]
    seen = np.isfinite(markers.xyz).all(axis=1)
    if not seen[rows].all():
        return None
    shown = [n for n, ok in zip(markers.names, seen, strict=True) if ok]
    mine = np.array([shown.index(n) for n in names])
    for k, model in enumerate(session.calibration.cameras):
        if not markers.cameras[rows, k].all():
            continue
        xy = model.project(markers.xyz[seen])
        gaps = np.linalg.norm(xy[mine][:, None] - xy[None], axis=-1)
        gaps[np.arange(len(mine)), mine] = np.inf
        if gaps.min() >= 12.0:
            return model.name, xy[mine]
    return None


def test_select_in_a_camera_window_create_rename_save_and_load(window, qtbot,
                                                               tmp_path: Path) -> None:
    session = window.session
    menu = next(a.menu() for a in window.menuBar().actions() if a.text() == "&Bodies")
    assert [a.text() for a in menu.actions() if a.text()] == [
        "Create rigid body", "Rename rigid body…", "Delete rigid body…",
        "Clear marker selection", "Load bodies…", "Save bodies…"]
    assert not window.save_bodies_action.isEnabled()  # nothing to save yet
    for _ in range(60):  # a frame whose pelvis one camera shows clearly
        window.toggle_pause()
        found = apart_in_a_camera(session, PELVIS)
        if found is not None:
            break
        window.toggle_pause()
        qtbot.wait(50)
    else:
        raise AssertionError("no frame shows the pelvis clearly")
    camera_name, xy = found
    camera = window.camera_windows[camera_name]
    viewport = camera.view.viewport()
    shift = QtCore.Qt.KeyboardModifier.ShiftModifier
    for x, y in xy:
        qtbot.mouseClick(viewport, QtCore.Qt.MouseButton.LeftButton, shift,
                         camera.view_to_widget(x + 1.5, y - 1.0))
    assert session.bodies.selected == PELVIS
    assert window.label_dialog is None  # a shift-click selects, it does not label
    assert len(camera.overlay.selected) == 3  # ringed
    assert "RightHip selected (3 markers selected)" in window.statusBar().currentMessage()
    window.create_body_action.trigger()
    assert window.message_bar.text() == "Rigid body body1 (id 1) of Hips, LeftHip, RightHip"
    assert session.bodies.selected == [] and len(camera.overlay.selected) == 0
    window.create_body_action.trigger()  # nothing selected: told why, in one line
    assert window.message_bar.level == "error"
    assert window.message_bar.text().startswith("rigid body: select at least 3 markers")

    window.rename_body("body1", "pelvis")
    assert [b.name for b in session.bodies.bodies] == ["pelvis"]
    window.refresh_status()
    assert window.save_bodies_action.isEnabled()
    window.save_bodies(tmp_path / "bodies.toml")
    assert [b.name for b in read_bodies(tmp_path / "bodies.toml")] == ["pelvis"]
    window.delete_body("pelvis")
    assert session.bodies.bodies == []
    window.load_bodies(tmp_path / "bodies.toml")
    assert [b.markers for b in session.bodies.bodies] == [tuple(PELVIS)]
    assert window.message_bar.history[-1].text.startswith("1 rigid body loaded from")

    bad = tmp_path / "bad.toml"
    bad.write_text('[bodies.drone]\nid = 0\nlayout = [[0,0,0],[1,0,0],[0,1,0]]\n')
    window.load_bodies(bad)
    last = window.message_bar.history[-1]
    assert last.level == "error" and len(last.text.splitlines()) == 1
    assert last.text == f"{bad}: body drone: id must be an integer >= 1, got 0"
    assert [b.name for b in session.bodies.bodies] == ["pelvis"]  # unchanged
    window.toggle_pause()
    qtbot.waitUntil(lambda: "bodies" in window.bodies_label.text(), timeout=WAIT_MS)


CHECK = r'''
import json
import sys

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from openmocap.bodies.model import RigidBody, write_bodies
from openmocap.gui.main_window import MainWindow
from openmocap.session import synthetic_session

app = QtWidgets.QApplication(["openmocap"])
session = synthetic_session()
window = MainWindow(session)
window.show()
window.start()
result = {"steps": []}
PELVIS = ["Hips", "LeftHip", "RightHip"]
ghost = RigidBody("ghost", 9, np.array([[0.0, 0.0, 0.0], [900.0, 0.0, 0.0], [0.0, 1700.0, 0.0]]))


def pixels(image):
    image = image.convertToFormat(QtGui.QImage.Format.Format_RGB888)
    w, h = image.width(), image.height()
    data = np.frombuffer(image.constBits(), np.uint8, image.bytesPerLine() * h)
    return data.reshape(h, image.bytesPerLine())[:, : 3 * w].reshape(h, w, 3).astype(int)


def axis_pixels():
    rgb = pixels(window.preview.grab_image())
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return int(((r > 200) & (g < 100) & (b < 100)).sum())


def shift_click(view, x, y):
    point = QtCore.QPointF(x, y)
    for kind in (QtCore.QEvent.Type.MouseButtonPress, QtCore.QEvent.Type.MouseButtonRelease):
        event = QtGui.QMouseEvent(kind, point, view.mapToGlobal(point),
                                  QtCore.Qt.MouseButton.LeftButton,
                                  QtCore.Qt.MouseButton.LeftButton
                                  if kind == QtCore.QEvent.Type.MouseButtonPress
                                  else QtCore.Qt.MouseButton.NoButton,
                                  QtCore.Qt.KeyboardModifier.ShiftModifier)
        QtWidgets.QApplication.sendEvent(view, event)


def screen_of(name):
    """Where marker ``name`` is drawn in the 3D view (px), or None."""
    preview = window.preview
    names, xyz = preview._shown_markers
    if name not in names:
        return None
    view = preview.gl
    viewport = view.getViewport()
    mvp = view.projectionMatrix(viewport, viewport) * view.viewMatrix()
    m = np.array(mvp.data(), np.float64).reshape(4, 4).T
    clip = m @ np.append(xyz[names.index(name)], 1.0)
    ndc = clip[:2] / clip[3]
    return (ndc[0] + 1) * 0.5 * view.width(), (1 - ndc[1]) * 0.5 * view.height()


state = {"step": "preview", "tries": 0}


def step():
    preview = window.preview
    s = state["step"]
    if s == "preview":
        if preview is None or preview.gl is None or preview.updates < 5:
            return later()
        result["opengl"] = True
        result["no_body_axes"] = preview.axes_points
        state["step"] = "pick"
    if s in ("pick", "preview"):
        # Shift-click the pelvis markers in the 3D view, on a paused frame that shows them.
        session.pause()
        window.refresh_display()
        where = [screen_of(n) for n in PELVIS]
        if any(w is None for w in where):
            session.resume()
            return later()
        for x, y in where:
            shift_click(preview.gl, x, y)
        if session.bodies.selected != PELVIS and state["tries"] < 20:
            state["tries"] += 1  # another marker drawn over one of them: another frame
            window.clear_selection()
            session.resume()
            return later()
        result["selected"] = session.bodies.selected
        result["ringed"] = int(len(preview.selected.pos))
        window.create_body("pelvis")
        result["message"] = window.message_bar.text()
        session.resume()
        state["step"] = "tracked"
        return later()
    if s == "tracked":
        if preview.axes_points != 6:
            return later()
        result["tracked_axes"] = preview.axes_points
        result["body_names"] = list(preview.body_names.names)
        state["step"] = "grab"
        return later()  # a paint with the axes
    if s == "grab":
        if preview.axes_points != 6:
            state["step"] = "tracked"
            return later()
        result["red_pixels"] = axis_pixels()
        window.preview.grab_image().save("tracked.png")
        write_bodies("ghost.toml", [ghost])
        window.load_bodies("ghost.toml")
        state["step"] = "ghost"
        state["frames"] = session.snapshot(images=False, cameras=[]).index
        return later()
    if s == "ghost":
        snap = session.snapshot(images=False, cameras=[])
        if snap.bodies is None or snap.index < state["frames"] + 20:
            return later()
        result["ghost_tracked"] = bool(snap.bodies.tracked.any())
        result["ghost_axes"] = preview.axes_points
        result["ghost_red_pixels"] = axis_pixels()
        print(json.dumps(result), flush=True)
        window.close()
        app.quit()


def later():
    QtCore.QTimer.singleShot(50, step)


QtCore.QTimer.singleShot(0, step)
QtCore.QTimer.singleShot(120_000, app.quit)  # never hang the test
sys.exit(app.exec())
'''


def test_the_3d_view_selects_markers_and_draws_the_axes_of_tracked_bodies(tmp_path: Path
                                                                          ) -> None:
    if shutil.which("Xvfb") is None:
        if os.environ.get("CI"):
            pytest.fail("Xvfb is not installed, and CI must run this test (.ci/run installs it)")
        pytest.skip("Xvfb is not installed")
    script = tmp_path / "check.py"
    script.write_text(CHECK)
    with virtual_display(1400, 900) as env:
        done = subprocess.run([sys.executable, str(script)], env=env, capture_output=True,
                              text=True, timeout=180, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.strip().splitlines()
    assert lines, done.stderr[-3000:]
    result = json.loads(lines[-1])
    assert result["opengl"] and result["no_body_axes"] == 0
    assert result["selected"] == ["Hips", "LeftHip", "RightHip"]  # shift-clicked in 3D
    assert result["ringed"] == 3
    assert result["message"] == "Rigid body pelvis (id 1) of Hips, LeftHip, RightHip"
    assert result["tracked_axes"] == 6 and result["body_names"] == ["pelvis"]
    assert result["red_pixels"] >= 8, result  # the x axis is drawn
    assert not result["ghost_tracked"] and result["ghost_axes"] == 0
    assert result["ghost_red_pixels"] < 3, result
