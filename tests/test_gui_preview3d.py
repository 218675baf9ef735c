"""``openmocap`` itself under Xvfb: the window opens on the synthetic rig, the 3D preview
draws the markers, bones, frusta and floor, and orbits, pans and zooms.

OpenGL needs a real X display, so the check runs in a fresh interpreter on an
Xvfb display this test starts (.ci/run installs Xvfb and Qt's xcb libraries).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from openmocap.gui.display import virtual_display

CHECK = r'''
import json
import sys

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

app = QtWidgets.QApplication(["openmocap"])
result = {}


def pixels(image):
    image = image.convertToFormat(QtGui.QImage.Format.Format_RGB888)
    w, h = image.width(), image.height()
    data = np.frombuffer(image.constBits(), np.uint8, image.bytesPerLine() * h)
    return data.reshape(h, image.bytesPerLine())[:, : 3 * w].reshape(h, w, 3).astype(int)


def drag(view, button, start, end):
    for kind, at, buttons in ((QtCore.QEvent.Type.MouseButtonPress, start, button),
                              (QtCore.QEvent.Type.MouseMove, end, button),
                              (QtCore.QEvent.Type.MouseButtonRelease, end,
                               QtCore.Qt.MouseButton.NoButton)):
        point = QtCore.QPointF(*at)
        event = QtGui.QMouseEvent(kind, point, view.mapToGlobal(point), button, buttons,
                                  QtCore.Qt.KeyboardModifier.NoModifier)
        QtWidgets.QApplication.sendEvent(view, event)


def check():
    windows = [w for w in app.topLevelWidgets() if w.objectName() == "main_window"]
    window = windows[0] if windows else None
    preview = None if window is None else window.preview
    ready = preview is not None and (preview.gl is None or (
        preview.updates >= 10 and preview.paints >= 10))
    if not ready:
        QtCore.QTimer.singleShot(100, check)
        return
    result["title"] = window.windowTitle()
    result["cameras"] = sorted(window.camera_windows)
    result["camera_updates"] = min(w.updates for w in window.camera_windows.values())
    result["opengl"] = preview.gl is not None
    if preview.gl is not None:
        view = preview.gl
        rgb = pixels(preview.grab_image())
        r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
        result["size"] = [int(rgb.shape[1]), int(rgb.shape[0])]
        result["marker_pixels"] = int(((g > 200) & (r < 170) & (b < 190)).sum())
        result["frustum_pixels"] = int(((r > 200) & (g > 120) & (g < 210) & (b < 90)).sum())
        result["grid_pixels"] = int(((abs(r - g) < 12) & (abs(g - b) < 12) & (r > 60)).sum())
        result["markers"] = len(preview.names.names)
        result["names"] = preview.names.names[:5]
        result["bone_points"] = int(len(preview.bones.pos)) if preview.bones.pos is not None else 0
        result["frustum_points"] = int(len(preview.frusta.pos))
        opts = view.opts
        azimuth, distance = opts["azimuth"], opts["distance"]
        centre = QtGui.QVector3D(opts["center"])
        drag(view, QtCore.Qt.MouseButton.LeftButton, (200, 200), (260, 215))
        result["orbit"] = [azimuth, opts["azimuth"]]
        drag(view, QtCore.Qt.MouseButton.MiddleButton, (200, 200), (240, 230))
        moved = QtGui.QVector3D(opts["center"]) - centre
        result["pan"] = moved.length()
        wheel = QtGui.QWheelEvent(QtCore.QPointF(200, 200), view.mapToGlobal(
            QtCore.QPointF(200, 200)), QtCore.QPoint(0, 0), QtCore.QPoint(0, 240),
            QtCore.Qt.MouseButton.NoButton, QtCore.Qt.KeyboardModifier.NoModifier,
            QtCore.Qt.ScrollPhase.NoScrollPhase, False)
        QtWidgets.QApplication.sendEvent(view, wheel)
        result["zoom"] = [distance, opts["distance"]]
    print(json.dumps(result), flush=True)
    window.close()


QtCore.QTimer.singleShot(0, check)
QtCore.QTimer.singleShot(120_000, app.quit)  # never hang the test
from openmocap.cli import main  # noqa: E402

sys.exit(main([]))
'''


def test_openmocap_opens_on_the_synthetic_rig_with_a_live_3d_preview(tmp_path: Path) -> None:
    if shutil.which("Xvfb") is None:
        if os.environ.get("CI"):
            pytest.fail("Xvfb is not installed, and CI must run this test (.ci/run installs it)")
        pytest.skip("Xvfb is not installed (Debian: apt-get install xvfb xauth and the xcb "
                    "libraries .ci/run lists)")
    script = tmp_path / "check.py"
    script.write_text(CHECK)
    with virtual_display(1400, 900) as env:
        done = subprocess.run([sys.executable, str(script)], env=env, capture_output=True,
                              text=True, timeout=240, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["title"] == "OpenMoCap"
    assert result["cameras"] == ["cam0", "cam1", "cam2", "cam3"]
    assert result["camera_updates"] > 0
    assert result["opengl"], "Xvfb gave no OpenGL context"
    assert result["marker_pixels"] > 30, result  # the markers are drawn
    assert result["frustum_pixels"] > 30, result  # and the cameras
    assert result["grid_pixels"] > 200, result  # and the floor
    assert result["markers"] > 10  # with their names
    assert result["bone_points"] >= 20 and result["bone_points"] % 2 == 0
    assert result["frustum_points"] == 4 * 18  # per camera: 4 sides, 4 edges, the up tick
    before, after = result["orbit"]
    assert abs(after - before) > 5  # dragging orbits
    assert result["pan"] > 1.0  # middle-dragging pans
    before, after = result["zoom"]
    assert after < before  # the wheel zooms in


def test_openmocap_without_a_display_says_so() -> None:
    import os

    env = {k: v for k, v in os.environ.items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM")}
    done = subprocess.run(["openmocap"], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1
    assert "openmocap: no display to open the window on" in done.stderr
