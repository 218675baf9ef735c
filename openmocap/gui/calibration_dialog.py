"""Estimating the camera parameters (thesis figure 4.7), off the GUI thread.

Two methods, one tab each:

- **Differential evolution**, the original's: two cameras, from the markers
  labelled in both; its parameters are the original dialog's.
- **Wand**: every camera, from a wand waved through the volume. The tab
  counts each camera's wand samples live and maps which parts of its image
  they cover (green cells are covered, red ones want more waving). On the
  synthetic rig it can wave a synthetic wand.

Both run as a :class:`~openmocap.session.Job`: a progress bar, Cancel, then
the report (RMS reprojection error per camera) and Apply.
"""

from __future__ import annotations

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from openmocap.calibration.report import Cancelled, coverage
from openmocap.errors import InputError
from openmocap.session import Job, Session

POLL_MS = 200
MAP_SIZE = (128, 96)
"""Coverage map size on screen, px."""


def coverage_image(points: np.ndarray, size: tuple[int, int],
                   out: tuple[int, int] = MAP_SIZE) -> QtGui.QImage:
    """A small picture of ``points`` (n, 2) px in an image of ``size``: covered grid cells
    green, empty ones red, the points white."""
    _, occupied = coverage(points, size)
    rows, cols = occupied.shape
    w, h = out
    r = np.minimum((np.arange(h) * rows) // h, rows - 1)
    c = np.minimum((np.arange(w) * cols) // w, cols - 1)
    cells = occupied[r[:, None], c[None, :]]
    rgb = np.where(cells[..., None], np.array([40, 110, 50], np.uint8),
                   np.array([110, 30, 30], np.uint8)).astype(np.uint8)
    rgb[(np.arange(h) * rows % h) < rows, :] = 70  # grid lines
    rgb[:, (np.arange(w) * cols % w) < cols] = 70
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points):
        x = np.clip((points[:, 0] + 0.5) / size[0] * w, 0, w - 1).astype(int)
        y = np.clip((points[:, 1] + 0.5) / size[1] * h, 0, h - 1).astype(int)
        rgb[y, x] = 235
    rgb = np.ascontiguousarray(rgb)
    return QtGui.QImage(rgb.data, w, h, 3 * w, QtGui.QImage.Format.Format_RGB888).copy()


def bgr_image(bgr: np.ndarray) -> QtGui.QImage:
    """A QImage of an OpenCV (h, w, 3) BGR picture."""
    rgb = np.ascontiguousarray(bgr[..., ::-1])
    h, w = rgb.shape[:2]
    return QtGui.QImage(rgb.data, w, h, 3 * w, QtGui.QImage.Format.Format_RGB888).copy()


class _RunBox(QtWidgets.QWidget):
    """Run / Cancel, a progress bar, the report, Apply: what both methods share."""

    def __init__(self, run_text: str, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self.run_button = QtWidgets.QPushButton(run_text)
        self.cancel_button = QtWidgets.QPushButton("Cancel")
        self.cancel_button.setEnabled(False)
        self.apply_button = QtWidgets.QPushButton("Apply")
        self.apply_button.setEnabled(False)
        self.progress = QtWidgets.QProgressBar()
        self.progress.setRange(0, 100)
        self.report = QtWidgets.QPlainTextEdit()
        self.report.setReadOnly(True)
        self.report.setFont(QtGui.QFontDatabase.systemFont(
            QtGui.QFontDatabase.SystemFont.FixedFont))
        self.report.setMinimumHeight(110)
        self.figure = QtWidgets.QLabel()
        self.figure.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
        buttons = QtWidgets.QHBoxLayout()
        buttons.addWidget(self.run_button)
        buttons.addWidget(self.cancel_button)
        buttons.addWidget(self.progress, 1)
        buttons.addWidget(self.apply_button)
        layout = QtWidgets.QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.addLayout(buttons)
        layout.addWidget(self.report, 1)
        layout.addWidget(self.figure)

    def running(self, on: bool) -> None:
        self.run_button.setEnabled(not on)
        self.cancel_button.setEnabled(on)
        if on:
            self.apply_button.setEnabled(False)
            self.progress.setValue(0)


class CalibrationDialog(QtWidgets.QDialog):
    """Non-modal: capture goes on while it is open (the wand tab needs it)."""

    applied = QtCore.Signal()
    message = QtCore.Signal(str, str)
    """(level, text) for the main window's message bar."""

    def __init__(self, session: Session, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.setObjectName("calibration_dialog")
        self.setWindowTitle("Estimate camera parameters")
        self.resize(720, 640)
        self.job: Job | None = None
        self.job_box: _RunBox | None = None
        self.result = None  # (Calibration, CalibrationReport) of the last run
        self._synthetic_wand = False
        self.tabs = QtWidgets.QTabWidget()
        self.tabs.addTab(self._build_de(), "Differential evolution (2 cameras)")
        self.tabs.addTab(self._build_wand(), "Wand (all cameras)")
        close = QtWidgets.QDialogButtonBox(QtWidgets.QDialogButtonBox.StandardButton.Close)
        close.rejected.connect(self.close)
        layout = QtWidgets.QVBoxLayout(self)
        layout.addWidget(self.tabs, 1)
        layout.addWidget(close)
        self.timer = QtCore.QTimer(self)
        self.timer.setInterval(POLL_MS)
        self.timer.timeout.connect(self.poll)
        self.timer.start()
        self.poll()

    # ----------------------------------------------------------------------------------------
    # Differential evolution

    def _build_de(self) -> QtWidgets.QWidget:
        from openmocap.calibration.differential_evolution import DEParameters

        defaults = DEParameters()
        page = QtWidgets.QWidget()
        layout = QtWidgets.QVBoxLayout(page)
        names = [c.name for c in self.session.cameras]
        pair = QtWidgets.QHBoxLayout()
        self.de_first = QtWidgets.QComboBox()
        self.de_second = QtWidgets.QComboBox()
        self.de_first.addItems(names)
        self.de_second.addItems(names)
        if len(names) > 1:
            self.de_second.setCurrentIndex(1)
        pair.addWidget(QtWidgets.QLabel("Cameras"))
        pair.addWidget(self.de_first)
        pair.addWidget(self.de_second)
        self.de_points = QtWidgets.QLabel()
        self.de_points.setObjectName("de_points")
        pair.addWidget(self.de_points, 1)
        layout.addLayout(pair)

        evolution = QtWidgets.QGroupBox("Differential evolution")
        form = QtWidgets.QFormLayout(evolution)
        self.de_fields: dict[str, QtWidgets.QAbstractSpinBox] = {}

        def spin(key: str, label: str, low: float, high: float, decimals: int,
                 target: QtWidgets.QFormLayout) -> None:
            value = getattr(defaults, key)
            if decimals == 0:
                box: QtWidgets.QAbstractSpinBox = QtWidgets.QSpinBox()
            else:
                box = QtWidgets.QDoubleSpinBox()
                box.setDecimals(decimals)
            box.setRange(low, high)
            box.setValue(value)
            box.setObjectName(f"de_{key}")
            target.addRow(label, box)
            self.de_fields[key] = box

        spin("individuals", "Individuals", 5, 10000, 0, form)
        spin("generations", "Generations", 1, 100000, 0, form)
        spin("mutation", "Differential variation F", 0.01, 2.0, 2, form)
        spin("recombination", "Recombination constant Cr", 0.0, 1.0, 2, form)
        limits = QtWidgets.QGroupBox("Limits")
        form2 = QtWidgets.QFormLayout(limits)
        spin("translation_range", "Translation range (units)", 0.001, 1e7, 3, form2)
        spin("max_rotation_deg", "Maximum rotation (degrees)", 0.1, 180.0, 1, form2)
        spin("min_focal_px", "Minimum focal length (px)", 1.0, 1e6, 1, form2)
        spin("max_focal_px", "Maximum focal length (px)", 1.0, 1e6, 1, form2)
        self.de_refine = QtWidgets.QCheckBox("Refine the best individual by least squares")
        self.de_refine.setObjectName("de_refine")
        self.de_refine.setChecked(defaults.refine)
        form.addRow(self.de_refine)
        groups = QtWidgets.QHBoxLayout()
        groups.addWidget(evolution)
        groups.addWidget(limits)
        layout.addLayout(groups)
        note = QtWidgets.QLabel("Uses the markers labelled in both cameras over the last "
                                "seconds of capture. The result has no metric scale.")
        note.setWordWrap(True)
        note.setStyleSheet("color: #888;")
        layout.addWidget(note)
        self.de_run = _RunBox("Estimate")
        self.de_run.setObjectName("de_run")
        self.de_run.run_button.clicked.connect(self.run_de)
        self.de_run.cancel_button.clicked.connect(self.cancel)
        self.de_run.apply_button.clicked.connect(self.apply)
        layout.addWidget(self.de_run, 1)
        return page

    def de_parameters(self):  # -> DEParameters
        from openmocap.calibration.differential_evolution import DEParameters

        values = {key: box.value() for key, box in self.de_fields.items()}
        return DEParameters(**values, refine=self.de_refine.isChecked())

    def run_de(self) -> Job | None:
        if self.job is not None:
            return None
        pair = (self.de_first.currentText(), self.de_second.currentText())
        try:
            job = self.session.calibrate_de(pair, self.de_parameters())
        except InputError as err:
            self._fail(self.de_run, str(err))
            return None
        return self._started(job, self.de_run)

    # ----------------------------------------------------------------------------------------
    # Wand

    def _build_wand(self) -> QtWidgets.QWidget:
        page = QtWidgets.QWidget()
        layout = QtWidgets.QVBoxLayout(page)
        top = QtWidgets.QHBoxLayout()
        self.collect_button = QtWidgets.QPushButton("Collect wand samples")
        self.collect_button.setCheckable(True)
        self.collect_button.setObjectName("collect_wand")
        self.collect_button.toggled.connect(self.collect)
        top.addWidget(self.collect_button)
        self.synthetic_wand = QtWidgets.QCheckBox("Wave the synthetic wand")
        self.synthetic_wand.setObjectName("synthetic_wand")
        self.synthetic_wand.setToolTip("The synthetic rig films a wand instead of the walk "
                                       "while samples are collected")
        self.synthetic_wand.setVisible(self.session.rig is not None)
        self.synthetic_wand.setChecked(self.session.rig is not None)
        top.addWidget(self.synthetic_wand)
        top.addStretch(1)
        layout.addLayout(top)
        hint = QtWidgets.QLabel("Wave the wand (markers at 0, 180 and 500 mm) through the whole "
                                "volume until every camera's map is green.")
        hint.setWordWrap(True)
        hint.setStyleSheet("color: #888;")
        layout.addWidget(hint)
        grid = QtWidgets.QGridLayout()
        self.wand_counts: dict[str, QtWidgets.QLabel] = {}
        self.wand_maps: dict[str, QtWidgets.QLabel] = {}
        for k, cam in enumerate(self.session.cameras):
            box = QtWidgets.QVBoxLayout()
            count = QtWidgets.QLabel(f"{cam.name}: 0 samples")
            count.setObjectName(f"wand_count_{cam.name}")
            picture = QtWidgets.QLabel()
            picture.setObjectName(f"wand_map_{cam.name}")
            picture.setPixmap(QtGui.QPixmap.fromImage(
                coverage_image(np.empty((0, 2)), cam.size)))
            box.addWidget(count)
            box.addWidget(picture)
            grid.addLayout(box, k // 3, k % 3)
            self.wand_counts[cam.name] = count
            self.wand_maps[cam.name] = picture
        layout.addLayout(grid)
        self.wand_run = _RunBox("Calibrate")
        self.wand_run.setObjectName("wand_run")
        self.wand_run.run_button.clicked.connect(self.run_wand)
        self.wand_run.cancel_button.clicked.connect(self.cancel)
        self.wand_run.apply_button.clicked.connect(self.apply)
        layout.addWidget(self.wand_run, 1)
        return page

    def collect(self, on: bool) -> None:
        """Start collecting wand samples afresh (on the synthetic rig, filming its wand), or
        stop (the samples are kept for :meth:`run_wand`)."""
        rig = self.session.rig
        try:
            if on:
                if rig is not None and self.synthetic_wand.isChecked() and \
                        not self._synthetic_wand:
                    self.session.replace_cameras(rig.wand())
                    self._synthetic_wand = True
                self.session.start_wand_collection()
            else:
                self.session.stop_wand_collection()
                self._back_to_walk()
        except InputError as err:
            self._fail(self.wand_run, str(err))
            self.collect_button.blockSignals(True)
            self.collect_button.setChecked(False)
            self.collect_button.blockSignals(False)
        self.collect_button.setText("Stop collecting" if self.collect_button.isChecked()
                                    else "Collect wand samples")

    def _back_to_walk(self) -> None:
        """After the synthetic wand, the synthetic rig films the walk again."""
        if self._synthetic_wand and self.session.rig is not None:
            self._synthetic_wand = False
            cameras, _, labels = self.session.rig.walk()
            self.session.replace_cameras(cameras, labels)

    def run_wand(self) -> Job | None:
        if self.job is not None:
            return None
        try:
            job = self.session.calibrate_wand()
        except InputError as err:
            self._fail(self.wand_run, str(err))
            return None
        self.collect_button.setChecked(False)
        return self._started(job, self.wand_run)

    def _update_wand(self) -> None:
        samples = self.session.wand_samples()
        if samples is None:
            return
        found = samples.found
        for c, name in enumerate(samples.cameras):
            if name not in self.wand_counts:
                continue
            points = samples.pixels[c][found[c]].reshape(-1, 2)
            share, _ = coverage(points, samples.sizes[c])
            self.wand_counts[name].setText(f"{name}: {int(found[c].sum())} samples, "
                                           f"{100 * share:.0f}% covered")
            self.wand_maps[name].setPixmap(QtGui.QPixmap.fromImage(
                coverage_image(points, samples.sizes[c])))

    # ----------------------------------------------------------------------------------------
    # Jobs

    def _started(self, job: Job, box: _RunBox) -> Job:
        self.job, self.job_box = job, box
        box.running(True)
        box.report.setPlainText(f"{job.name}: running…")
        box.figure.clear()
        return job

    def _fail(self, box: _RunBox, text: str) -> None:
        box.report.setPlainText(text)
        self.message.emit("error", f"Calibration: {text}")

    def cancel(self) -> None:
        if self.job is not None:
            self.job.cancel()

    def cancel_jobs(self) -> None:
        self.cancel()
        self.session.stop_wand_collection(discard=True)

    def poll(self) -> None:
        """Progress of the running job, the wand counts and the number of correspondences."""
        if self.isVisible():
            pair = [self.de_first.currentText(), self.de_second.currentText()]
            if pair[0] != pair[1] and all(pair):
                obs, _, _ = self.session.correspondences(pair)
                self.de_points.setText(f"{obs.shape[1]} labelled points seen by both")
            self._update_wand()
        job, box = self.job, self.job_box
        if job is None or box is None:
            return
        box.progress.setValue(int(round(100 * job.progress)))
        if not job.done:
            return
        self.job = self.job_box = None
        box.running(False)
        if job.error is not None:
            if isinstance(job.error, Cancelled):
                box.report.setPlainText("Cancelled.")
                self.message.emit("info", "Calibration cancelled")
            else:
                text = str(job.error) if isinstance(job.error, InputError) else (
                    f"{type(job.error).__name__}: {job.error}")
                self._fail(box, text)
            return
        calibration, report = job.result
        self.result = (calibration, report)
        box.report.setPlainText(report.text())
        box.figure.setPixmap(QtGui.QPixmap.fromImage(bgr_image(report.figure())).scaledToWidth(
            min(660, max(200, self.width() - 60)),
            QtCore.Qt.TransformationMode.SmoothTransformation))
        box.apply_button.setEnabled(True)
        box.progress.setValue(100)
        self.message.emit("info", f"Calibration ({report.method}): RMS reprojection error "
                          f"{report.rms_px:.3f} px; Apply to use it")

    def apply(self) -> None:
        """Reconstruct with the last result from now on."""
        if self.result is None:
            return
        calibration, report = self.result
        try:
            if self.collect_button.isChecked():
                self.collect_button.setChecked(False)
            self._back_to_walk()
            self.session.stop_wand_collection(discard=True)
            self.session.set_calibration(calibration, report.method)
        except InputError as err:
            self._fail(self.job_box or self.de_run, str(err))
            return
        self.message.emit("info", f"Now using the {report.method} calibration "
                          f"(RMS {report.rms_px:.3f} px)")
        for box in (self.de_run, self.wand_run):
            box.apply_button.setEnabled(False)
        self.applied.emit()

    def closeEvent(self, event: QtGui.QCloseEvent) -> None:  # noqa: N802 - Qt's name
        if self.collect_button.isChecked():
            self.collect_button.setChecked(False)
        self._back_to_walk()
        self.session.stop_wand_collection(discard=True)
        super().closeEvent(event)
