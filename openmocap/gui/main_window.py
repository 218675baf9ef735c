"""The main window (thesis figure 4.11): menu and toolbar, camera windows, the 3D preview,
the status bar, and a message bar for what went wrong.

Every action calls the :class:`~openmocap.session.Session`; the window only
shows what the session holds. Actions that need a file take it as an
argument (tests pass one) and ask with a file dialog otherwise.
"""

from __future__ import annotations

import time
from pathlib import Path

from PySide6 import QtCore, QtGui, QtWidgets

from openmocap.errors import InputError, UnusableResult
from openmocap.gui.camera_window import CameraWindow
from openmocap.gui.label_dialog import LabelDialog
from openmocap.gui.natnet_dialog import NatNetDialog, NatNetOptions, status_text
from openmocap.gui.parameters import ParametersPanel
from openmocap.gui.preview3d import Preview3D
from openmocap.session import PICK_PX, Job, Message, Session, Snapshot

DISPLAY_HZ = 30.0
"""The 3D preview redraws at most this often (capture runs at the cameras' full rate)."""
CAMERA_HZ = 15.0
"""Each camera window redraws at most this often (in turn, not all in one tick)."""
STATUS_MS = 250
MESSAGE_COLOURS = {"error": ("#5a1515", "#ffd6d6"), "warning": ("#5a4a10", "#fff2c0"),
                   "info": ("#15401f", "#d6ffdf")}


class MessageBar(QtWidgets.QFrame):
    """The newest message, in colour, until dismissed; earlier ones are in the log."""

    def __init__(self, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self.setObjectName("message_bar")
        self.label = QtWidgets.QLabel()
        self.label.setObjectName("message_text")
        self.label.setWordWrap(True)
        self.label.setTextInteractionFlags(QtCore.Qt.TextInteractionFlag.TextSelectableByMouse)
        close = QtWidgets.QToolButton()
        close.setText("✕")
        close.setAutoRaise(True)
        close.clicked.connect(self.hide)
        layout = QtWidgets.QHBoxLayout(self)
        layout.setContentsMargins(8, 4, 4, 4)
        layout.addWidget(self.label, 1)
        layout.addWidget(close)
        self.level = ""
        self.history: list[Message] = []
        self.hide()

    def show_message(self, message: Message) -> None:
        self.history.append(message)
        # An error stays up until another error (or a dismissal) replaces it.
        if self.isVisible() and self.level == "error" and message.level != "error":
            return
        background, colour = MESSAGE_COLOURS.get(message.level, MESSAGE_COLOURS["info"])
        self.setStyleSheet(f"QFrame#message_bar {{ background: {background}; }} "
                           f"QLabel {{ color: {colour}; }}")
        self.label.setText(message.text)
        self.level = message.level
        self.show()

    def text(self) -> str:
        return self.label.text() if self.isVisible() else ""


class MainWindow(QtWidgets.QMainWindow):
    """The application's window over ``session`` (started by :meth:`start`)."""

    def __init__(self, session: Session, *, display_hz: float = DISPLAY_HZ,
                 camera_hz: float = CAMERA_HZ, opengl: bool = True) -> None:
        super().__init__()
        self.session = session
        self.setWindowTitle("OpenMoCap")
        self.setObjectName("main_window")
        self.resize(1400, 860)
        self.mdi = QtWidgets.QMdiArea()
        self.mdi.setObjectName("mdi")
        self.mdi.setBackground(QtGui.QColor(40, 40, 46))
        self.message_bar = MessageBar()
        central = QtWidgets.QWidget()
        layout = QtWidgets.QVBoxLayout(central)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.setSpacing(0)
        layout.addWidget(self.message_bar)
        layout.addWidget(self.mdi, 1)
        self.setCentralWidget(central)

        self.camera_windows: dict[str, CameraWindow] = {}
        self._subwindows: dict[str, QtWidgets.QMdiSubWindow] = {}
        # The 3D preview (and the OpenGL it loads, a second or so) is added once the window
        # is on screen (see _add_preview).
        self.preview: Preview3D | None = None
        self.preview_window: QtWidgets.QMdiSubWindow | None = None
        self._opengl = opengl
        self._closed = False
        self.label_dialog: LabelDialog | None = None
        self._resume_after_label = False
        self._labelling: tuple[str, tuple[float, float]] | None = None
        self.jobs: list[tuple[Job, QtWidgets.QProgressDialog | None, str]] = []
        self.calibration_dialog = None
        self._status_labels: dict[str, QtWidgets.QLabel] = {}
        self.display_count = 0
        self.camera_period = 1.0 / camera_hz
        self._shown: dict[str, tuple[int, bool]] = {}
        self._preview_shown: tuple[int, bool, int] | None = None
        self._turn = 0

        self._build_actions()
        self._build_menus()
        self._build_toolbar()
        self._build_parameters()
        self._build_status()
        self._sync_camera_windows()
        self.arrange()
        if opengl:
            self.installEventFilter(self)
            QtCore.QTimer.singleShot(1000, self._add_preview)  # should no paint come

        # The 3D preview and the camera windows draw on timers of their own: the preview at
        # display_hz, one camera window per tick of the other, in turn, so that each redraws at
        # camera_hz and no tick draws them all at once.
        self.display_timer = QtCore.QTimer(self)
        self.display_timer.setInterval(int(round(1000.0 / display_hz)))
        self.display_timer.setTimerType(QtCore.Qt.TimerType.PreciseTimer)
        self.display_timer.timeout.connect(self.refresh_preview)
        self.camera_timer = QtCore.QTimer(self)
        self.camera_timer.setTimerType(QtCore.Qt.TimerType.PreciseTimer)
        self.camera_timer.timeout.connect(self.refresh_next_camera)
        self._set_camera_interval()
        self.status_timer = QtCore.QTimer(self)
        self.status_timer.setInterval(STATUS_MS)
        self.status_timer.timeout.connect(self.refresh_status)
        self._update_actions()

    # ----------------------------------------------------------------------------------------
    # Construction

    def _action(self, text: str, slot, shortcut: str | None = None, tip: str = "",
                checkable: bool = False, name: str = "") -> QtGui.QAction:
        action = QtGui.QAction(text, self)
        if shortcut:
            action.setShortcut(QtGui.QKeySequence(shortcut))
        action.setToolTip(tip or text)
        action.setStatusTip(tip or text)
        action.setCheckable(checkable)
        action.setObjectName(name or text)
        action.triggered.connect(lambda checked=False: slot())
        return action

    def _build_actions(self) -> None:
        a = self._action
        self.record_action = a("Start recording", self.toggle_recording, "Ctrl+R",
                               "Start or stop writing the markers to a file", name="record")
        self.pause_action = a("Pause", self.toggle_pause, "Space",
                              "Freeze the cameras on the current frame (to label POIs)",
                              checkable=True, name="pause")
        self.calibrate_action = a("Estimate camera parameters…", self.open_calibration,
                                  "Ctrl+E", name="calibrate")
        self.open_take_action = a("Open take…", self.open_take, "Ctrl+O",
                                  "Reprocess a recorded take folder", name="open_take")
        self.load_names_action = a("Load skeleton or names…", self.load_names, "Ctrl+K",
                                   "A BVH skeleton or a names file: the joint names for labels",
                                   name="load_names")
        self.save_labels_action = a("Save labels…", self.save_labels, "Ctrl+S", name="save_labels")
        self.load_labels_action = a("Load labels…", self.load_labels, "Ctrl+L", name="load_labels")
        self.clear_labels_action = a("Clear all labels", self.clear_labels, name="clear_labels")
        self.save_model_action = a("Save marker model…", self.save_marker_model,
                                   tip="Save the distances between the named markers learned "
                                   "so far (to name markers by in a later session)",
                                   name="save_marker_model")
        self.load_model_action = a("Load marker model…", self.load_marker_model,
                                   tip="Name markers by a saved marker model's distances",
                                   name="load_marker_model")
        self.create_body_action = a("Create rigid body", self.create_body, "Ctrl+B",
                                    "A rigid body of the selected markers (shift-click 3 or "
                                    "more in a camera window or the 3D view)", name="create_body")
        self.rename_body_action = a("Rename rigid body…", self.rename_body, name="rename_body")
        self.delete_body_action = a("Delete rigid body…", self.delete_body, name="delete_body")
        self.clear_selection_action = a("Clear marker selection", self.clear_selection,
                                        name="clear_selection")
        self.load_bodies_action = a("Load bodies…", self.load_bodies,
                                    tip="Track the rigid bodies of a bodies.toml",
                                    name="load_bodies")
        self.save_bodies_action = a("Save bodies…", self.save_bodies,
                                    tip="Save the rigid bodies as a bodies.toml",
                                    name="save_bodies")
        self.settings_action = a("Settings", self.toggle_parameters, "Ctrl+P",
                                 "Show the detection and tracking parameters", checkable=True,
                                 name="settings")
        self.load_settings_action = a("Load settings…", self.load_settings, name="load_settings")
        self.save_settings_action = a("Save settings…", self.save_settings, name="save_settings")
        self.output_action = a("Output folder…", self.choose_output_folder, name="output_folder")
        self.load_calibration_action = a("Load calibration…", self.load_calibration,
                                         name="load_calibration")
        self.save_calibration_action = a("Save calibration…", self.save_calibration,
                                         name="save_calibration")
        self.natnet_action = a("Stream to NatNet clients", self.toggle_natnet, tip="Serve the "
                               "live markers and rigid bodies to NatNet clients (as Motive "
                               "does)", checkable=True, name="natnet")
        self.natnet_ports_action = a("NatNet ports…", self.natnet_ports, name="natnet_ports")
        self.natnet_options = NatNetOptions()
        self.tile_action = a("Arrange windows", self.arrange, name="arrange")
        self.messages_action = a("Messages…", self.show_messages, name="messages")
        self.quit_action = a("Quit", self.close, "Ctrl+Q", name="quit")
        self.about_action = a("About OpenMoCap", self.about, name="about")

    def _build_menus(self) -> None:
        bar = self.menuBar()
        file = bar.addMenu("&File")
        file.addActions([self.open_take_action, self.output_action])
        file.addSeparator()
        file.addActions([self.load_calibration_action, self.save_calibration_action])
        file.addSeparator()
        file.addAction(self.quit_action)
        capture = bar.addMenu("&Capture")
        capture.addActions([self.record_action, self.pause_action, self.calibrate_action])
        labels = bar.addMenu("&Labels")
        labels.addActions([self.load_names_action, self.save_labels_action,
                           self.load_labels_action, self.clear_labels_action])
        labels.addSeparator()
        labels.addActions([self.save_model_action, self.load_model_action])
        bodies = bar.addMenu("&Bodies")
        bodies.addActions([self.create_body_action, self.rename_body_action,
                           self.delete_body_action, self.clear_selection_action])
        bodies.addSeparator()
        bodies.addActions([self.load_bodies_action, self.save_bodies_action])
        stream = bar.addMenu("S&tream")
        stream.addActions([self.natnet_action, self.natnet_ports_action])
        settings = bar.addMenu("&Settings")
        settings.addActions([self.settings_action, self.load_settings_action,
                             self.save_settings_action])
        window = bar.addMenu("&Window")
        window.addActions([self.tile_action, self.messages_action])
        helpmenu = bar.addMenu("&Help")
        helpmenu.addAction(self.about_action)

    def _build_toolbar(self) -> None:
        tools = self.addToolBar("Capture")
        tools.setObjectName("toolbar")
        tools.setMovable(False)
        tools.setToolButtonStyle(QtCore.Qt.ToolButtonStyle.ToolButtonTextOnly)
        tools.addActions([self.record_action, self.pause_action])
        tools.addSeparator()
        tools.addActions([self.calibrate_action, self.open_take_action])
        tools.addSeparator()
        tools.addActions([self.load_names_action, self.save_labels_action,
                          self.load_labels_action])
        tools.addSeparator()
        tools.addAction(self.settings_action)
        # The original's menu also tells the capture time and the algorithms in use.
        self.addToolBarBreak()
        info = self.addToolBar("Session")
        info.setObjectName("session_bar")
        info.setMovable(False)
        self.capture_label = QtWidgets.QLabel()
        self.capture_label.setObjectName("capture_time")
        self.capture_label.setMinimumWidth(230)
        self.capture_label.setStyleSheet("padding: 0 8px;")
        info.addWidget(self.capture_label)
        self.algorithms_label = QtWidgets.QLabel()
        self.algorithms_label.setObjectName("algorithms")
        self.algorithms_label.setStyleSheet("color: #888; padding: 0 8px;")
        info.addWidget(self.algorithms_label)
        self.toolbar = tools
        self.record_button = tools.widgetForAction(self.record_action)

    def _build_parameters(self) -> None:
        self.parameters = ParametersPanel(self.session)
        self.parameters.error.connect(lambda text: self.show_message("error", text))
        dock = QtWidgets.QDockWidget("Parameters", self)
        dock.setObjectName("parameters_dock")
        dock.setWidget(self.parameters)
        dock.visibilityChanged.connect(self.settings_action.setChecked)
        self.addDockWidget(QtCore.Qt.DockWidgetArea.RightDockWidgetArea, dock)
        dock.hide()
        self.parameters_dock = dock

    def _build_status(self) -> None:
        """The status bar's count of the markers shown that carry a name."""
        label = QtWidgets.QLabel()
        label.setObjectName("status_named")
        label.setStyleSheet("padding: 0 6px;")
        label.setToolTip("Markers shown that carry a name, of all the markers shown")
        self.statusBar().addPermanentWidget(label)
        self.named_label = label
        bodies = QtWidgets.QLabel()
        bodies.setObjectName("status_bodies")
        bodies.setStyleSheet("padding: 0 6px;")
        bodies.setToolTip("Rigid bodies tracked in the newest frame, of those defined")
        self.statusBar().addPermanentWidget(bodies)
        self.bodies_label = bodies
        self.natnet_label = QtWidgets.QLabel()
        self.natnet_label.setObjectName("status_natnet")
        self.natnet_label.setStyleSheet("padding: 0 6px;")
        self.natnet_label.setToolTip("NatNet: the ports served, clients connected, frames sent")
        self.statusBar().addPermanentWidget(self.natnet_label)

    def _sync_camera_windows(self) -> None:
        """One window per camera of the session (cameras come and go)."""
        names = [c.name for c in self.session.cameras]
        for name in list(self.camera_windows):
            if name not in names:
                self.camera_windows.pop(name)
                self.mdi.removeSubWindow(self._subwindows.pop(name))
                self.statusBar().removeWidget(self._status_labels.pop(name))
        for cam in self.session.cameras:
            if cam.name in self.camera_windows:
                continue
            window = CameraWindow(cam.name, cam.size)
            window.poi_clicked.connect(self.poi_clicked)
            window.clear_clicked.connect(self.clear_clicked)
            window.select_clicked.connect(self.select_clicked)
            sub = self.mdi.addSubWindow(window)
            sub.setWindowTitle(f"{cam.name} — {cam.size[0]}×{cam.size[1]}")
            sub.show()
            self.camera_windows[cam.name] = window
            self._subwindows[cam.name] = sub
            label = QtWidgets.QLabel()
            label.setObjectName(f"status_{cam.name}")
            label.setStyleSheet("padding: 0 6px;")
            self.statusBar().addPermanentWidget(label)
            self._status_labels[cam.name] = label

    def eventFilter(self, watched: QtCore.QObject, event: QtCore.QEvent) -> bool:  # noqa: N802
        if watched is self and event.type() == QtCore.QEvent.Type.Paint:
            self.removeEventFilter(self)
            QtCore.QTimer.singleShot(0, self._add_preview)
        return False

    def _add_preview(self) -> None:
        """Open the 3D preview's window (once)."""
        if self.preview is not None or not self._opengl or self._closed:
            return
        self.preview = Preview3D(self.session.calibration)
        self.preview_window = self.mdi.addSubWindow(self.preview)
        self.preview_window.setWindowTitle("3D preview")
        self.preview_window.setObjectName("preview_window")
        self.preview.marker_picked.connect(self.marker_picked)
        self.arrange()
        snapshot = self.session.snapshot(images=False, cameras=[])
        if snapshot is not None:
            self._show_preview(snapshot, force=True)

    def arrange(self) -> None:
        """Cameras in a grid on the left, the 3D preview on the right."""
        area = self.mdi.viewport().size()
        if area.width() < 100:
            area = QtCore.QSize(self.width(), self.height() - 120)
        windows = list(self._subwindows.values())
        left = int(area.width() * (0.55 if self._opengl else 1.0))
        n = max(len(windows), 1)
        cols = 1 if n == 1 else 2
        rows = (n + cols - 1) // cols
        w, h = left // cols, area.height() // rows
        for k, sub in enumerate(windows):
            r, c = divmod(k, cols)
            sub.setGeometry(c * w, r * h, w, h)
        if self.preview_window is not None:
            self.preview_window.setGeometry(left, 0, area.width() - left, area.height())
            self.preview_window.show()

    # ----------------------------------------------------------------------------------------
    # Running

    def start(self) -> None:
        """Start the session and the display."""
        self.session.start()
        self.display_timer.start()
        self.camera_timer.start()
        self.status_timer.start()
        self.refresh_status()

    def _set_camera_interval(self) -> None:
        n = max(len(self.camera_windows), 1)
        self.camera_timer.setInterval(max(int(round(1000.0 * self.camera_period / n)), 1))

    def _check_cameras(self, names: list[str]) -> None:
        if set(names) != set(self.camera_windows):
            self._sync_camera_windows()
            self._set_camera_interval()
            self.arrange()

    def refresh_display(self) -> None:
        """Draw the newest frame in every camera window and the 3D preview, now."""
        snapshot = self.session.snapshot()
        if snapshot is None:
            return
        self._check_cameras([c.name for c in snapshot.cameras])
        for state in snapshot.cameras:
            window = self.camera_windows.get(state.name)
            if window is not None:
                window.show_state(state, snapshot.paused)
                window.set_selection(self.session.selection_in(state.name))
                self._shown[state.name] = (state.index, snapshot.paused)
        self._show_preview(snapshot, force=True)
        self.display_count += 1

    def refresh_preview(self) -> None:
        """Draw the newest markers in the 3D preview (a frame already shown is skipped)."""
        if self.preview is None or self.preview.gl is None:
            return
        snapshot = self.session.snapshot(images=False, cameras=[])
        if snapshot is not None:
            self._show_preview(snapshot)

    def _show_preview(self, snapshot: Snapshot, force: bool = False) -> None:
        if self.preview is None:
            return
        key = (snapshot.index, snapshot.paused, id(snapshot.markers))
        if force or key != self._preview_shown:
            self._preview_shown = key
            self.preview.show_snapshot(snapshot, self.session.bodies.selected)

    def refresh_next_camera(self) -> None:
        """Draw the newest frame in the next camera window in turn (skipped when it shows that
        frame already)."""
        names = [c.name for c in self.session.cameras]
        if not names:
            return
        self._check_cameras(names)
        self._turn = (self._turn + 1) % len(names)
        name = names[self._turn]
        window = self.camera_windows.get(name)
        if window is None:
            return
        snapshot = self.session.snapshot(cameras=[name])
        if snapshot is None or not snapshot.cameras:
            return
        state = snapshot.cameras[0]
        key = (state.index, snapshot.paused)
        if key != self._shown.get(name) or window.state is None:
            window.show_state(state, snapshot.paused)
            window.set_selection(self.session.selection_in(name))
            self._shown[name] = key
            self.display_count += 1

    def refresh_status(self) -> None:
        """Status bar (resolution and frames per second), capture time, messages."""
        fps = self.session.fps()
        for cam in self.session.cameras:
            label = self._status_labels.get(cam.name)
            if label is not None:
                label.setText(f"{cam.name}  {cam.size[0]}×{cam.size[1]}  "
                              f"{fps.get(cam.name, 0.0):5.1f} fps")
        poses = self.session.bodies.poses
        defined = len(self.session.bodies.bodies)
        tracked = 0 if poses is None else int(poses.tracked.sum())
        self.bodies_label.setText(f"{tracked}/{defined} bodies" if defined else "")
        self.natnet_label.setText(status_text(self.session.natnet))
        named, shown = self.session.name_counts()
        self.named_label.setText(f"{named}/{shown} named")
        self.named_label.setStyleSheet("padding: 0 6px;" + (
            " color: #cc9;" if named < shown else ""))
        rec = self.session.recording
        preparing = self.session.preparing
        if preparing is not None and rec is None:
            self.capture_label.setText(f"starting: {preparing}…")
            self.capture_label.setStyleSheet("padding: 0 8px; color: #cc9;")
        elif rec is not None:
            minutes, seconds = divmod(rec.seconds, 60.0)
            self.capture_label.setText(f"● REC  {int(minutes):02d}:{seconds:05.2f}  "
                                       f"({rec.frames} frames)")
            self.capture_label.setStyleSheet("color: #ff5050; font-weight: bold; padding: 0 8px;")
        else:
            last = self.session.last_recording
            state = "paused" if self.session.paused else (
                "live" if self.session.running else "stopped")
            text = f"{state}"
            if last is not None:
                minutes, seconds = divmod(last.seconds, 60.0)
                text += f"  ·  last take {int(minutes):02d}:{seconds:05.2f}"
            self.capture_label.setText(text)
            self.capture_label.setStyleSheet("padding: 0 8px; color: "
                                             + ("#393;" if state == "live" else "#996;"))
        algorithms = self.session.algorithms
        self.algorithms_label.setText(
            f"{algorithms['detector']} → {algorithms['tracker']} → "
            f"{algorithms['reconstructor']} → {algorithms['writer']}  ·  calibration: "
            f"{algorithms['calibration']}")
        for message in self.session.messages():
            self._show(message)
        self._poll_jobs()
        self._update_actions()

    def _update_actions(self) -> None:
        recording = self.session.recording is not None
        self.record_action.setText("Stop recording" if recording else "Start recording")
        self.pause_action.setEnabled(not recording)
        self.pause_action.setChecked(self.session.paused)
        self.natnet_action.setChecked(self.session.natnet.serving)
        defined = bool(self.session.bodies.bodies)
        for action in (self.rename_body_action, self.delete_body_action,
                       self.save_bodies_action):
            action.setEnabled(defined)
        for action in (self.load_labels_action, self.clear_labels_action,
                       self.load_calibration_action, self.calibrate_action,
                       self.load_settings_action):
            action.setEnabled(not recording)

    # ----------------------------------------------------------------------------------------
    # Messages

    def show_message(self, level: str, text: str) -> None:
        self._show(Message(level, text))

    def _show(self, message: Message) -> None:
        self.message_bar.show_message(message)
        self.statusBar().showMessage(message.text, 8000)

    def show_messages(self) -> None:
        lines = [f"{time.strftime('%H:%M:%S', time.localtime(m.time))}  {m.level}: {m.text}"
                 for m in self.message_bar.history] or ["No messages."]
        box = QtWidgets.QMessageBox(self)
        box.setWindowTitle("Messages")
        box.setText("\n".join(lines[-40:]))
        box.open()

    def _guard(self, what: str, call) -> object:
        """Run ``call``: its result (True for None); an InputError or OSError becomes a
        message instead of a crash, and None."""
        try:
            result = call()
            return True if result is None else result
        except InputError as err:
            self.show_message("error", str(err))
        except OSError as err:
            where = f"{err.filename}: " if err.filename else ""
            self.show_message("error", f"{what}: {where}{err.strerror or err}")
        return None

    # ----------------------------------------------------------------------------------------
    # Labelling

    def poi_clicked(self, camera: str, x: float, y: float) -> None:
        """Pause, pick the POI under the click in the frozen frame, ask for its name."""
        if self.session.recording is not None:
            self.show_message("warning", "Labels are fixed while recording: stop it first.")
            return
        if self.label_dialog is not None:
            return
        self._resume_after_label = not self.session.paused
        if self._resume_after_label:
            self.session.pause()
            self.refresh_display()
        picked = self.session.pick_poi(camera, (x, y))
        if picked is None:
            self.statusBar().showMessage(f"{camera}: no POI within {PICK_PX:g} px of the click",
                                         4000)
            self._end_labelling()
            return
        _, xy = picked
        where = (float(xy[0]), float(xy[1]))
        current = next((n for n, p in self.session.labels().get(camera, {}).items()
                        if abs(p[0] - where[0]) < 1e-6 and abs(p[1] - where[1]) < 1e-6), None)
        window = self.camera_windows[camera]
        window.set_highlight(where)
        dialog = LabelDialog(camera, where, self.session.unused_names(camera), current, self)
        dialog.finished.connect(self._label_chosen)
        self.label_dialog = dialog
        self._labelling = (camera, where)
        dialog.open()

    def _label_chosen(self, result: int) -> None:
        dialog, labelling = self.label_dialog, self._labelling
        self.label_dialog = None
        if dialog is not None and labelling is not None:
            camera, where = labelling
            self.camera_windows[camera].set_highlight(None)
            if result == QtWidgets.QDialog.DialogCode.Accepted:
                name = dialog.selected_name()
                if self._guard("label", lambda: self.session.assign_label(camera, where, name)):
                    self.statusBar().showMessage(f"{camera}: POI labelled {name}", 4000)
            dialog.deleteLater()
        self._end_labelling()

    def _end_labelling(self) -> None:
        self._labelling = None
        if self._resume_after_label:
            self._resume_after_label = False
            self.session.resume()
        self.refresh_display()

    def clear_clicked(self, camera: str, x: float, y: float) -> None:
        """Clear the label nearest a right click."""
        labels = self.session.labels().get(camera, {})
        if not labels:
            return
        name, where = min(labels.items(), key=lambda kv: (kv[1][0] - x) ** 2 + (kv[1][1] - y) ** 2)
        if (where[0] - x) ** 2 + (where[1] - y) ** 2 > PICK_PX**2:
            return
        if self._guard("label", lambda: self.session.clear_label(camera, name)):
            self.statusBar().showMessage(f"{camera}: label {name} cleared", 4000)
        self.refresh_display()

    def clear_labels(self) -> None:
        self._guard("labels", self.session.clear_labels)

    def _ask_open(self, title: str, filters: str) -> str:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self, title, str(Path.cwd()), filters)
        return path

    def _ask_save(self, title: str, name: str, filters: str) -> str:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(
            self, title, str(self.session.output_folder / name), filters)
        return path

    def load_names(self, path: str | Path | None = None) -> None:
        path = path or self._ask_open("Load a skeleton or a names file",
                                      "Skeleton or names (*.bvh *.txt *.names);;All files (*)")
        if path:
            names = self._guard("names", lambda: self.session.load_names(path))
            if names:
                self.show_message("info", f"{len(names)} joint names from {path}")

    def save_labels(self, path: str | Path | None = None) -> None:
        path = path or self._ask_save("Save labels", "labels.toml", "Labels (*.toml)")
        if path:
            if self._guard("labels", lambda: self.session.save_labels(path)):
                self.show_message("info", f"Labels saved to {path}")

    def load_labels(self, path: str | Path | None = None) -> None:
        path = path or self._ask_open("Load labels", "Labels (*.toml);;All files (*)")
        if path:
            if self._guard("labels", lambda: self.session.load_labels(path)):
                self.show_message("info", f"Labels loaded from {path}")

    def save_marker_model(self, path: str | Path | None = None) -> None:
        path = path or self._ask_save("Save marker model", "marker_model.toml",
                                      "Marker model (*.toml)")
        if path:
            model = self._guard("marker model", lambda: self.session.save_marker_model(path))
            if model is not None:
                self.show_message("info", f"Marker model ({len(model)} markers, "
                                  f"{model.frames} frames) saved to {path}")

    def load_marker_model(self, path: str | Path | None = None) -> None:
        path = path or self._ask_open("Load marker model",
                                      "Marker model (*.toml);;All files (*)")
        if path:
            model = self._guard("marker model", lambda: self.session.load_marker_model(path))
            if model is not None:
                self.show_message("info", f"Marker model ({len(model)} markers) loaded from "
                                  f"{path}")

    # ----------------------------------------------------------------------------------------
    # Rigid bodies

    def select_clicked(self, camera: str, x: float, y: float) -> None:
        """Select (or unselect) the marker under a shift-click in a camera window."""
        picked = self.session.select_marker(camera, (x, y))
        if picked is None:
            self.statusBar().showMessage(f"{camera}: no marker within {PICK_PX:g} px of the "
                                         "click", 4000)
            return
        self._selection_changed(*picked)

    def marker_picked(self, name: str) -> None:
        """Select (or unselect) a marker shift-clicked in the 3D preview."""
        self._selection_changed(name, self.session.select_marker_named(name))

    def _selection_changed(self, name: str, selected: bool) -> None:
        count = len(self.session.bodies.selected)
        self.statusBar().showMessage(f"{name} {'selected' if selected else 'unselected'} "
                                     f"({count} marker{'s' * (count != 1)} selected)", 5000)
        self.refresh_display()

    def clear_selection(self) -> None:
        self.session.bodies.clear_selection()
        self.refresh_display()

    def create_body(self, name: str | None = None) -> None:
        """A rigid body of the selected markers (named body1, body2... unless ``name``)."""
        body = self._guard("rigid body", lambda: self.session.create_body(name))
        if body is not None:
            self.show_message("info", f"Rigid body {body.name} (id {body.id}) of "
                              f"{', '.join(body.markers)}")
        self.refresh_display()

    def _ask_body(self, title: str) -> str | None:
        names = [b.name for b in self.session.bodies.bodies]
        if not names:
            self.show_message("warning", f"{title}: no rigid body is defined yet")
            return None
        if len(names) == 1:
            return names[0]
        name, ok = QtWidgets.QInputDialog.getItem(self, title, "Body:", names, 0, False)
        return name if ok else None

    def rename_body(self, old: str | None = None, new: str | None = None) -> None:
        old = old or self._ask_body("Rename rigid body")
        if not old:
            return
        if new is None:
            new, ok = QtWidgets.QInputDialog.getText(self, "Rename rigid body",
                                                     f"New name of {old}:", text=old)
            if not ok:
                return
        body = self._guard("rigid body", lambda: self.session.rename_body(old, new))
        if body is not None:
            self.show_message("info", f"Rigid body {old} renamed {body.name}")

    def delete_body(self, name: str | None = None) -> None:
        name = name or self._ask_body("Delete rigid body")
        if name and self._guard("rigid body", lambda: self.session.delete_body(name)):
            self.show_message("info", f"Rigid body {name} deleted")

    def load_bodies(self, path: str | Path | None = None) -> None:
        path = path or self._ask_open("Load rigid bodies", "Bodies (*.toml);;All files (*)")
        if path:
            bodies = self._guard("bodies", lambda: self.session.load_bodies(path))
            if bodies:
                self.show_message("info", f"{len(bodies)} rigid bod"
                                  f"{'ies' if len(bodies) != 1 else 'y'} loaded from {path}")

    def save_bodies(self, path: str | Path | None = None) -> None:
        path = path or self._ask_save("Save rigid bodies", "bodies.toml", "Bodies (*.toml)")
        if path:
            bodies = self._guard("bodies", lambda: self.session.save_bodies(path))
            if bodies:
                self.show_message("info", f"{len(bodies)} rigid bod"
                                  f"{'ies' if len(bodies) != 1 else 'y'} saved to {path}")

    # ----------------------------------------------------------------------------------------
    # Capture

    def toggle_recording(self, path: str | Path | None = None) -> None:
        if self.session.recording is not None:
            self.stop_recording()
        else:
            self.start_recording(path)

    def start_recording(self, path: str | Path | None = None) -> None:
        started = self._guard("record", lambda: self.session.start_recording(path))
        if started:
            self.show_message("info", f"Recording to {started}")
        self._update_actions()
        self.refresh_status()

    def stop_recording(self) -> None:
        self.session.stop_recording()
        self.refresh_status()

    def toggle_pause(self) -> None:
        if self.session.paused:
            self.session.resume()
        else:
            self._guard("pause", self.session.pause)
        self._update_actions()
        self.refresh_display()

    def choose_output_folder(self, path: str | Path | None = None) -> None:
        path = path or QtWidgets.QFileDialog.getExistingDirectory(
            self, "Folder for recordings", str(self.session.output_folder))
        if path:
            self.session.output_folder = Path(path)
            self.statusBar().showMessage(f"Recordings go to {path}", 5000)

    def toggle_natnet(self) -> None:
        """Start serving NatNet on :attr:`natnet_options`, or stop; a port in use is one
        line in the message bar, and nothing starts."""
        if self.session.natnet.serving:
            final = self.session.stop_natnet()
            if final is not None:
                self.show_message("info", f"NatNet stopped ({final.frames_sent:,} frames sent)")
        else:
            status = self._guard("NatNet", lambda: self.session.start_natnet(
                **self.natnet_options.as_kwargs()))
            if status:
                where = status.multicast or "unicast"
                self.show_message("info", f"Streaming to NatNet clients on {status.host}: "
                                  f"command port {status.command_port}, data port "
                                  f"{status.data_port} ({where})")
        self._update_actions()
        self.natnet_label.setText(status_text(self.session.natnet))

    def natnet_ports(self, **options: object) -> None:
        """Set where NatNet serves (``host``, ``command_port``, ``data_port``,
        ``multicast``; a dialog asks when none is given); a server running moves there."""
        if options:
            for key, value in options.items():
                if not hasattr(self.natnet_options, key):
                    raise TypeError(f"no NatNet option {key!r}")
                setattr(self.natnet_options, key, value)
        elif not NatNetDialog(self.natnet_options, self).exec():  # cancelled
            return
        if self.session.natnet.serving:
            self.session.stop_natnet()
            self.toggle_natnet()

    # ----------------------------------------------------------------------------------------
    # Settings, calibration, takes

    def toggle_parameters(self) -> None:
        self.parameters_dock.setVisible(not self.parameters_dock.isVisible())

    def load_settings(self, path: str | Path | None = None) -> None:
        path = path or self._ask_open("Load settings", "Settings (*.toml);;All files (*)")
        if path and self._guard("settings", lambda: self.session.load_settings(path)):
            self.parameters.refresh()
            self.show_message("info", f"Settings loaded from {path}")

    def save_settings(self, path: str | Path | None = None) -> None:
        path = path or self._ask_save("Save settings", "settings.toml", "Settings (*.toml)")
        if path:
            self.parameters.flush()
            if self._guard("settings", lambda: self.session.save_settings(path)):
                self.show_message("info", f"Settings saved to {path}")

    def load_calibration(self, path: str | Path | None = None) -> None:
        path = path or self._ask_open("Load calibration", "Calibration (*.toml);;All files (*)")
        if path and self._guard("calibration", lambda: self.session.load_calibration(path)):
            self.calibration_changed()
            self.show_message("info", f"Calibration loaded from {path}")

    def save_calibration(self, path: str | Path | None = None) -> None:
        path = path or self._ask_save("Save calibration", "calibration.toml",
                                      "Calibration (*.toml)")
        if path and self._guard("calibration",
                                lambda: self.session.save_calibration(path)):
            self.show_message("info", f"Calibration saved to {path}")

    def calibration_changed(self) -> None:
        if self.preview is not None:
            self.preview.set_calibration(self.session.calibration)

    def open_calibration(self):  # -> CalibrationDialog
        from openmocap.gui.calibration_dialog import CalibrationDialog

        if self.calibration_dialog is None:
            self.calibration_dialog = CalibrationDialog(self.session, self)
            self.calibration_dialog.applied.connect(self.calibration_changed)
            self.calibration_dialog.message.connect(self.show_message)
        self.calibration_dialog.show()
        self.calibration_dialog.raise_()
        return self.calibration_dialog

    def open_take(self, path: str | Path | None = None, output: str | Path | None = None
                  ) -> Job | None:
        """Reprocess a take folder in the background (a progress dialog can cancel it)."""
        path = path or QtWidgets.QFileDialog.getExistingDirectory(
            self, "Open a take folder", str(Path.cwd()))
        if not path:
            return None
        job = self.session.process_take(path, output)
        progress = QtWidgets.QProgressDialog(f"Processing {Path(path).name}…", "Cancel", 0, 100,
                                             self)
        progress.setObjectName("take_progress")
        progress.setWindowTitle("Open take")
        progress.setMinimumDuration(300)
        progress.canceled.connect(job.cancel)
        self.jobs.append((job, progress, str(path)))
        return job

    def _poll_jobs(self) -> None:
        for entry in list(self.jobs):
            job, progress, what = entry
            if progress is not None and not job.done:
                progress.setValue(int(100 * job.progress))
                continue
            if not job.done:
                continue
            self.jobs.remove(entry)
            if progress is not None:
                progress.reset()
                progress.deleteLater()
            if isinstance(job.error, UnusableResult):
                self.show_message("warning", f"Open take {what}: {job.error}")
            elif job.error is not None:
                text = str(job.error) if isinstance(job.error, InputError | OSError) else (
                    f"{type(job.error).__name__}: {job.error}")
                self.show_message("error", f"Open take {what}: {text}")
            else:
                result = job.result
                self.show_message(
                    "info", f"Wrote {result.output}: {result.summary.frames} frames, "
                    f"{len(result.summary.names)} markers")
                for warning in result.warnings:
                    self.show_message("warning", f"Open take {what}: {warning}")

    # ----------------------------------------------------------------------------------------

    def about(self) -> None:
        QtWidgets.QMessageBox.about(
            self, "About OpenMoCap",
            "OpenMoCap: open-source optical marker-based motion capture.\n"
            "A Python port of the 2009 C++/Qt program (GPL-3.0-or-later).")

    def closeEvent(self, event: QtGui.QCloseEvent) -> None:  # noqa: N802 - Qt's name
        """Finish any recording (its file is saved), then stop the cameras."""
        self._closed = True
        self.display_timer.stop()
        self.camera_timer.stop()
        self.status_timer.stop()
        if self.calibration_dialog is not None:
            self.calibration_dialog.cancel_jobs()
        for job, _, _ in self.jobs:
            job.cancel()
        self.session.close()
        event.accept()
