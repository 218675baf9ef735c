"""Starting the application: ``openmocap`` with no arguments runs :func:`run`."""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from openmocap.session import Message, Session, synthetic_session
from openmocap.settings import Settings

GUI_MODE = "tracks"
"""The reconstruction the window starts with, as ``openmocap process``'s: markers matched
across cameras and tracked in 3D, an operator's click naming the track of its POI. (On the
packaged walk, the original's per-camera 2D tracking, "labelled", leaves the wrist labels more
than 20 mm off their markers in about half the frames, as the hands swing past the hips; the
3D tracks never: see ``openmocap demo``.) The parameters panel switches to "labelled"."""
SWITCH_INTERVAL_S = 0.0005
"""The interpreter's thread switch interval while the window runs (Python's default: 5 ms)."""


def default_settings() -> Settings:
    """The application's settings: the package's defaults, with the reconstruction mode
    :data:`GUI_MODE`."""
    settings = Settings()
    if hasattr(settings.reconstruction, "mode"):
        settings.reconstruction.mode = GUI_MODE
    return settings


def default_session() -> tuple[Session, list[Message]]:
    """The attached V100 cameras if any (with ``calibration.toml`` from the current folder),
    else the synthetic rig; and what to tell the user about the choice."""
    notes: list[Message] = []
    found: list = []

    def probe() -> None:
        try:
            from openmocap.cameras.v100 import open_v100_cameras

            found.extend(open_v100_cameras())
        except Exception:  # no driver, no USB backend, no camera: the synthetic rig
            pass
    # The probe (it loads the detection code) and the synthetic rig (built in case no camera
    # answers) take a second or so each: at once.
    thread = threading.Thread(target=probe, name="probe-v100", daemon=True)
    thread.start()
    synthetic = synthetic_session(settings=default_settings(), warm_up=True)
    thread.join()
    cameras = found
    if cameras:
        from openmocap.calibration.io import load_calibration

        path = Path.cwd() / "calibration.toml"
        try:
            calibration = load_calibration(path)
            session = Session(cameras, calibration, default_settings(), warm_up=True)
            session.calibration_source = str(path)
            return session, [Message("info", f"{len(cameras)} V100 cameras, calibration {path}")]
        except Exception as err:
            for camera in cameras:
                camera.close()
            notes.append(Message("warning", f"{len(cameras)} V100 cameras found, but no usable "
                                 f"calibration ({err}): running on the synthetic rig"))
    session = synthetic
    notes.append(Message("info", "No camera attached: running on the synthetic rig (4 cameras "
                         "filming the packaged walk, its markers labelled). Pause and click a "
                         "POI to label it; Ctrl+R records."))
    return session, notes


def _has_display() -> bool:
    if sys.platform != "linux" or os.environ.get("QT_QPA_PLATFORM"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def create_app(session: Session | Callable[[], Session] | None = None,
               argv: list[str] | None = None):
    """(QApplication, started MainWindow) on ``session``: a Session, a function that makes one,
    or None (:func:`default_session`). A session still to be made is made in a background
    thread while Qt loads."""
    notes: list[Message] = []
    made: dict = {}
    maker = None
    if session is None:
        maker = default_session
    elif not isinstance(session, Session):
        factory = session
        maker = lambda: (factory(), [])  # noqa: E731
    thread = None
    if maker is not None:
        def make() -> None:
            try:
                made["result"] = maker()
            except BaseException as err:  # raised again in the calling thread
                made["error"] = err
        thread = threading.Thread(target=make, name="make-session", daemon=True)
        thread.start()

    import pyqtgraph as pg
    from PySide6 import QtWidgets

    from openmocap.gui.main_window import MainWindow

    # The window's drawing calls back into Python many times a frame, and each call waits for
    # the capture threads to hand over the interpreter lock: hand it over sooner.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication(argv or ["openmocap"])
    app.setApplicationName("OpenMoCap")
    app.setOrganizationName("OpenMoCap")
    pg.setConfigOptions(imageAxisOrder="row-major", antialias=False)
    if thread is not None:
        thread.join()
        if "error" in made:
            raise made["error"]
        session, notes = made["result"]
    window = MainWindow(session)
    window.show()
    for note in notes:
        window.show_message(note.level, note.text)
    window.start()
    return app, window


def run(argv: list[str] | None = None) -> int:
    """Open the main window; returns the exit status when it closes."""
    if not _has_display():
        print("openmocap: no display to open the window on (set DISPLAY, or run a command: "
              "'openmocap --help')", file=sys.stderr)
        return 1
    app, window = create_app(argv=argv)
    status = app.exec()
    window.session.close()
    return int(status)
