"""The main window with pytest-qt, on Qt's offscreen platform (the 3D view: test_gui_preview3d)."""

from __future__ import annotations

import os

os.environ["QT_QPA_PLATFORM"] = "offscreen"  # before Qt starts: no display needed

from collections.abc import Callable, Iterator  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from PySide6 import QtCore  # noqa: E402

from openmocap.output.trc import read_trc  # noqa: E402
from openmocap.session import Session, synthetic_session  # noqa: E402
from openmocap.settings import Settings  # noqa: E402

WAIT_MS = 60_000
"""How long a test waits for the capture to get somewhere (the machine may be busy)."""


def labelled_mode() -> Settings:
    return Settings.from_dict({"reconstruction": {"mode": "labelled"}})


@pytest.fixture
def open_window(qtbot) -> Iterator[Callable[[Session], object]]:
    """Opens a started main window on a session; closes it (and the session) after the test."""
    from openmocap.gui.main_window import MainWindow

    windows = []

    def make(session: Session) -> MainWindow:
        window = MainWindow(session)
        qtbot.addWidget(window)
        window.show()
        window.start()
        windows.append(window)
        qtbot.waitUntil(lambda: all(w.updates > 0 for w in window.camera_windows.values()),
                        timeout=WAIT_MS)
        return window

    yield make
    for window in windows:
        window.close()


def leading_number(text: str) -> int:
    """The whole number a label's text starts with (0 if none): "120 labelled points" -> 120."""
    word = (text.split() or ["0"])[0]
    return int(word) if word.isdigit() else 0


def frames_after(qtbot, session: Session, n: int) -> None:
    first = session.snapshot(images=False).index
    qtbot.waitUntil(lambda: session.snapshot(images=False).index >= first + n, timeout=WAIT_MS)


def test_the_window_shows_every_camera_and_its_status(open_window, qtbot) -> None:
    window = open_window(synthetic_session(settings=labelled_mode()))
    assert window.windowTitle() == "OpenMoCap"
    assert sorted(window.camera_windows) == ["cam0", "cam1", "cam2", "cam3"]
    assert len(window.mdi.subWindowList()) == 5  # four cameras and the 3D preview
    frames_after(qtbot, window.session, 30)
    qtbot.waitUntil(lambda: all("fps" in label.text() and not label.text().endswith(" 0.0 fps")
                                for label in window._status_labels.values()), timeout=WAIT_MS)
    assert "640×480" in window._status_labels["cam0"].text()
    window.refresh_status()
    named, shown = window.named_label.text().removesuffix(" named").split("/")
    assert int(named) == int(shown) > 5  # the labelled mode's markers are the labels
    labels_menu = next(a.menu() for a in window.menuBar().actions() if a.text() == "&Labels")
    assert {"Save marker model…", "Load marker model…"} <= {a.text() for a in
                                                            labels_menu.actions()}
    assert "threshold → alpha-beta → svd → trc" in window.algorithms_label.text()
    assert window.capture_label.text().startswith("live")
    camera = window.camera_windows["cam0"]
    state = camera.state
    assert state is not None and camera.image.image is not None
    assert len(state.pois) > 5 and state.measured.sum() > 5  # the walk, labelled
    first = camera.updates
    frames_after(qtbot, window.session, 20)
    qtbot.waitUntil(lambda: camera.updates > first, timeout=WAIT_MS)
    assert camera.state.index > state.index  # moving
    window.toggle_pause()
    assert window.session.paused and window.pause_action.isChecked()
    window.toggle_pause()
    assert not window.session.paused


def test_click_a_poi_and_name_it(open_window, qtbot) -> None:
    session = synthetic_session(2, labelled=False, settings=labelled_mode())
    window = open_window(session)
    window.toggle_pause()  # freeze on a frame to label it
    qtbot.waitUntil(lambda: window.camera_windows["cam0"].state.index
                    == session.snapshot(images=False).index, timeout=WAIT_MS)
    camera = window.camera_windows["cam0"]
    x, y = camera.state.pois.xy[0]
    viewport = camera.view.viewport()
    qtbot.mouseClick(viewport, QtCore.Qt.MouseButton.LeftButton,
                     pos=camera.view_to_widget(x + 2, y + 1))
    dialog = window.label_dialog
    assert dialog is not None and dialog.isVisible()
    assert dialog.visible_names() == session.names  # none used yet
    qtbot.keyClicks(dialog.filter, "head")
    assert dialog.visible_names() == [n for n in session.names if "head" in n.lower()]
    assert dialog.selected_name() == "Head"
    qtbot.keyClick(dialog.filter, QtCore.Qt.Key.Key_Return)
    assert window.label_dialog is None
    assert session.labels()["cam0"] == {"Head": (x, y)}
    assert "Head" not in session.unused_names("cam0")
    window.refresh_display()
    assert camera.state.labels == ["Head"]

    window.toggle_pause()  # tracked from now on
    frames_after(qtbot, session, 10)
    window.toggle_pause()
    window.refresh_display()
    where = session.labels()["cam0"]["Head"]
    assert np.isfinite(where).all()
    qtbot.mouseClick(viewport, QtCore.Qt.MouseButton.RightButton,
                     pos=camera.view_to_widget(*where))
    assert session.labels()["cam0"] == {}
    # A click far from any POI opens nothing.
    qtbot.mouseClick(viewport, QtCore.Qt.MouseButton.LeftButton,
                     pos=camera.view_to_widget(-300.0, -300.0))
    assert window.label_dialog is None


def test_save_and_reload_labels(open_window, qtbot, tmp_path: Path) -> None:
    session = synthetic_session(2, settings=labelled_mode())
    window = open_window(session)
    window.toggle_pause()
    path = tmp_path / "labels.toml"
    window.save_labels(path)
    saved = session.labels()
    assert path.is_file() and "Labels saved" in window.message_bar.text()
    window.clear_labels()
    assert not any(session.labels().values())
    window.load_labels(path)
    assert session.labels() == saved and "Labels loaded" in window.message_bar.text()
    window.load_labels(tmp_path / "missing.toml")
    assert "labels file not found" in window.message_bar.text()
    window.message_bar.hide()  # dismissed: an error stays up until then
    window.toggle_pause()
    frames_after(qtbot, session, 30)  # the marker model learns from the named markers
    window.save_marker_model(tmp_path / "model.toml")
    assert (tmp_path / "model.toml").is_file() and "Marker model" in window.message_bar.text()
    window.load_marker_model(tmp_path / "model.toml")
    assert "loaded from" in window.message_bar.text()
    assert session.marker_model_source == str(tmp_path / "model.toml")
    (tmp_path / "bad.toml").write_text("not = [toml")
    window.load_marker_model(tmp_path / "bad.toml")
    assert window.message_bar.level == "error" and "malformed TOML" in window.message_bar.text()


def test_record_and_read_the_trc_back(open_window, qtbot, tmp_path: Path) -> None:
    session = synthetic_session(settings=labelled_mode())
    window = open_window(session)
    window.choose_output_folder(tmp_path)
    window.record_action.trigger()
    assert session.recording is not None and window.record_action.text() == "Stop recording"
    qtbot.waitUntil(lambda: session.recording.frames >= 30, timeout=WAIT_MS)
    window.refresh_status()
    assert window.capture_label.text().startswith("● REC")
    assert not window.pause_action.isEnabled()
    window.record_action.trigger()
    done = session.last_recording
    assert session.recording is None and done is not None and done.done
    assert done.path.parent == tmp_path and done.path.suffix == ".trc"
    table = read_trc(done.path)
    assert table.n_frames == done.frames >= 30 and table.names == session.label_order
    assert np.isfinite(table.xyz).all(axis=2).mean() > 0.6
    window.refresh_status()
    assert f"Saved {done.frames} frames" in window.message_bar.text()
    assert window.record_action.text() == "Start recording"


def test_an_unwritable_output_folder_shows_an_error(open_window, qtbot, tmp_path: Path) -> None:
    session = synthetic_session(2, settings=labelled_mode())
    window = open_window(session)
    blocker = tmp_path / "a_file"
    blocker.write_text("a regular file, so nothing can be made below it (even by root)")
    window.choose_output_folder(blocker / "takes")
    window.record_action.trigger()
    assert "not a folder" in window.message_bar.text()
    assert window.message_bar.level == "error"
    assert session.recording is None and window.record_action.text() == "Start recording"
    frames_after(qtbot, session, 10)  # capture goes on
    window.start_recording(blocker / "take.trc")
    assert "not a folder" in window.message_bar.text() and session.recording is None


def test_the_parameters_panel_applies_live(open_window, qtbot, tmp_path: Path) -> None:
    session = synthetic_session(2, settings=labelled_mode())
    window = open_window(session)
    window.settings_action.trigger()
    assert window.parameters_dock.isVisible()
    panel = window.parameters
    panel.boxes[("detection", "threshold")].setValue(255)
    assert session.settings.detection.threshold == 255
    frames_after(qtbot, session, 40)
    assert all(len(c.pois) == 0 for c in session.snapshot(images=False).cameras)
    panel.boxes[("detection", "threshold")].setValue(90)
    panel.boxes[("tracking", "alpha")].setValue(0.9)
    assert session.settings.tracking.alpha == pytest.approx(0.9)
    segments = session.segments
    panel.boxes[("tracking", "gate_pct")].setValue(3.0)
    panel.flush()
    assert session.settings.tracking.gate_pct == pytest.approx(3.0)
    qtbot.waitUntil(lambda: session.segments > segments, timeout=WAIT_MS)
    panel.boxes[("detection", "min_area_pct")].setValue(60.0)  # above the maximum
    assert "min_area_pct < max_area_pct" in window.message_bar.text()
    assert panel.boxes[("detection", "min_area_pct")].value() < 1.0
    window.save_settings(tmp_path / "settings.toml")
    text = (tmp_path / "settings.toml").read_text()
    assert "threshold = 90" in text and "gate_pct = 3.0" in text


class _Unplugged:
    """Wraps a camera so that it fails after some frames, as an unplugged one does."""

    def __init__(self, camera, after: int) -> None:
        self.camera, self.after, self.grabs = camera, after, 0

    def __call__(self):
        self.grabs += 1
        if self.grabs > self.after:
            raise OSError(5, "Input/output error")
        return self.original()


def test_a_lost_camera_is_a_message_not_a_crash(open_window, qtbot, tmp_path: Path) -> None:
    session = synthetic_session(3, settings=labelled_mode())
    camera = session.cameras[1].camera
    unplug = _Unplugged(camera, 10**9)
    unplug.original = camera.grab
    camera.grab = unplug
    window = open_window(session)
    window.start_recording(tmp_path / "take.trc")
    qtbot.waitUntil(lambda: session.recording.frames >= 10, timeout=WAIT_MS)
    unplug.after = unplug.grabs
    qtbot.waitUntil(lambda: "camera cam1 lost" in window.message_bar.text(), timeout=WAIT_MS)
    qtbot.waitUntil(lambda: sorted(window.camera_windows) == ["cam0", "cam2"], timeout=WAIT_MS)
    assert session.recording is None and read_trc(tmp_path / "take.trc").n_frames >= 10
    history = " | ".join(m.text for m in window.message_bar.history)
    assert "frames saved to" in history and "Input/output error" in history
    frames_after(qtbot, session, 10)


def test_differential_evolution_from_the_dialog(open_window, qtbot) -> None:
    session = synthetic_session(4, keep=[0, 1], settings=labelled_mode())  # two cameras
    window = open_window(session)
    frames_after(qtbot, session, 100)
    window.toggle_pause()
    dialog = window.open_calibration()
    assert dialog.isVisible() and dialog.tabs.count() == 2
    qtbot.waitUntil(lambda: leading_number(dialog.de_points.text()) > 100, timeout=WAIT_MS)
    fields = dialog.de_fields
    for key, value in (("individuals", 40), ("generations", 150), ("max_rotation_deg", 100.0),
                       ("min_focal_px", 500.0), ("max_focal_px", 1100.0)):
        fields[key].setValue(value)
    dialog.de_refine.setChecked(False)
    assert dialog.de_parameters().generations == 150
    qtbot.mouseClick(dialog.de_run.run_button, QtCore.Qt.MouseButton.LeftButton)
    assert dialog.job is not None and dialog.de_run.cancel_button.isEnabled()
    qtbot.waitUntil(lambda: dialog.job is None, timeout=300_000)
    assert dialog.result is not None, dialog.de_run.report.toPlainText()
    report_text = dialog.de_run.report.toPlainText()
    assert "RMS reprojection error" in report_text and "cam0" in report_text
    assert dialog.de_run.progress.value() == 100 and dialog.de_run.apply_button.isEnabled()
    assert not dialog.de_run.figure.pixmap().isNull()
    qtbot.mouseClick(dialog.de_run.apply_button, QtCore.Qt.MouseButton.LeftButton)
    assert session.calibration is dialog.result[0]
    window.refresh_status()
    assert "calibration: differential-evolution" in window.algorithms_label.text()
    dialog.close()


def test_cancel_a_calibration(open_window, qtbot) -> None:
    session = synthetic_session(4, keep=[0, 1], settings=labelled_mode())
    window = open_window(session)
    frames_after(qtbot, session, 30)
    dialog = window.open_calibration()
    dialog.de_fields["generations"].setValue(100000)
    dialog.de_refine.setChecked(False)
    assert dialog.run_de() is not None
    qtbot.waitUntil(lambda: dialog.job is None or dialog.job.progress > 0, timeout=WAIT_MS)
    qtbot.mouseClick(dialog.de_run.cancel_button, QtCore.Qt.MouseButton.LeftButton)
    qtbot.waitUntil(lambda: dialog.job is None, timeout=WAIT_MS)
    assert dialog.de_run.report.toPlainText() == "Cancelled." and dialog.result is None


def test_wand_samples_counted_and_mapped_live(open_window, qtbot) -> None:
    session = synthetic_session(3, settings=labelled_mode())
    window = open_window(session)
    dialog = window.open_calibration()
    dialog.tabs.setCurrentIndex(1)
    assert dialog.synthetic_wand.isChecked()
    dialog.collect_button.click()
    assert session.collecting_wand and session.rig.scene == "wand"
    qtbot.waitUntil(lambda: all(leading_number(label.text().split(":")[-1]) >= 20
                                for label in dialog.wand_counts.values()), timeout=WAIT_MS)
    assert "% covered" in dialog.wand_counts["cam0"].text()
    assert not dialog.wand_maps["cam0"].pixmap().isNull()
    dialog.collect_button.click()  # stop: the walk comes back, the samples stay
    assert not session.collecting_wand and session.rig.scene == "walk"
    assert session.wand_samples().counts.min() >= 20
    qtbot.mouseClick(dialog.wand_run.run_button, QtCore.Qt.MouseButton.LeftButton)
    assert dialog.job is not None
    qtbot.waitUntil(lambda: dialog.job is None, timeout=300_000)
    text = dialog.wand_run.report.toPlainText()
    assert dialog.result is not None, text
    assert "calibration (wand)" in text and "wand length" in text
    assert not dialog.wand_run.figure.pixmap().isNull()
    qtbot.mouseClick(dialog.wand_run.apply_button, QtCore.Qt.MouseButton.LeftButton)
    assert session.calibration is dialog.result[0]
    assert session.algorithms["calibration"] == "wand"
    dialog.close()
    assert session.wand_samples() is None


def test_open_take_reprocesses_it(open_window, qtbot, small_take: Path) -> None:
    session = synthetic_session(2, settings=labelled_mode())
    window = open_window(session)
    output = small_take.with_name("again.trc")
    job = window.open_take(small_take, output)
    qtbot.waitUntil(lambda: job.done, timeout=WAIT_MS)
    window.refresh_status()
    assert output.is_file() and f"Wrote {output}" in window.message_bar.text()
    window.open_take(small_take.parent / "missing")
    qtbot.waitUntil(lambda: not window.jobs, timeout=WAIT_MS)
    window.refresh_status()
    assert "take folder not found" in window.message_bar.text()


def test_open_take_says_what_went_wrong(open_window, qtbot, small_take: Path) -> None:
    """A missing frame file is a warning; a run that reconstructs nothing is one, and no file."""
    session = synthetic_session(2, settings=labelled_mode())
    window = open_window(session)
    (small_take / "cam1" / "frame_000010.png").unlink()
    output = small_take.with_name("gapped.trc")
    job = window.open_take(small_take, output)
    qtbot.waitUntil(lambda: job.done, timeout=WAIT_MS)
    window.refresh_status()
    assert output.is_file()
    assert any("frame files missing" in m.text and m.level == "warning"
               for m in window.message_bar.history)
    session.settings.detection.threshold = 255
    output = small_take.with_name("nothing.trc")
    job = window.open_take(small_take, output)
    qtbot.waitUntil(lambda: job.done, timeout=WAIT_MS)
    window.refresh_status()
    assert not output.exists()
    assert "no 3D point reconstructed" in window.message_bar.text()
    assert window.message_bar.level == "warning"


def test_load_a_skeleton_or_names_file(open_window, qtbot, tmp_path: Path, fixtures: Path) -> None:
    session = synthetic_session(2, settings=labelled_mode())
    window = open_window(session)
    names = tmp_path / "markers.txt"
    names.write_text("RASI\nLASI\n")
    window.load_names(names)
    assert session.names == ["RASI", "LASI"] and "2 joint names" in window.message_bar.text()
    window.load_names(fixtures / "cmu" / "131_02_excerpt.bvh")
    assert session.skeleton is not None and "Hips" in session.names
    window.load_names(tmp_path / "none.bvh")
    assert "BVH file not found" in window.message_bar.text()
