"""Recording takes from live cameras: the capture command, the recorder, faults."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from openmocap.calibration.io import load_calibration, save_calibration
from openmocap.cameras.base import Camera
from openmocap.cameras.sparse import SparseReader, paint
from openmocap.cameras.sync import Group
from openmocap.cameras.v100 import transport
from openmocap.cameras.v100.camera import paint_runs
from openmocap.cameras.v100.fake import FakeUsb, FakeV100
from openmocap.cli import main
from openmocap.labels.labels_file import read_labels, write_labels
from openmocap.output.base import MarkerWriter
from openmocap.output.trc import read_trc
from openmocap.recording import AlignedWriter, LiveCapture, LiveFeed, TakeRecorder
from openmocap.take import open_take
from openmocap.types import Frame, Markers3D


def report(take: Path) -> dict:
    return tomllib.loads((take / "capture.toml").read_text())


def pngs(folder: Path) -> int:
    return len(list(folder.glob("frame_*.png")))


def stored(take: Path, camera: str) -> int:
    """Frames stored for ``camera``: in its sparse file (capture's default) or PNG folder."""
    runs = take / f"{camera}.runs"
    if not runs.exists():
        return pngs(take / camera)
    reader = SparseReader(runs)
    try:
        return reader.n_frames - reader.missing
    finally:
        reader.close()


def stored_image(take: Path, camera: str, index: int) -> np.ndarray:
    """Frame ``index`` of ``camera`` as an image, whatever the take stores."""
    runs = take / f"{camera}.runs"
    if not runs.exists():
        return cv2.imread(str(take / camera / f"frame_{index:06d}.png"), cv2.IMREAD_UNCHANGED)
    reader = SparseReader(runs)
    try:
        found = reader.read(index)
        assert found is not None, f"{camera} has no frame {index}"
        return paint(*found, reader.size)
    finally:
        reader.close()


def test_a_synthetic_capture_writes_the_take_its_truth_and_a_live_trc(tmp_path: Path) -> None:
    take = tmp_path / "live"
    assert main(["capture", "--cameras", "2", "--frames", "40", "-o", str(take),
                 "--quiet"]) == 0
    opened = open_take(take)
    assert opened.cameras == ["cam0", "cam1"] and opened.n_frames == 40
    assert opened.rate == 100.0 and stored(take, "cam0") == stored(take, "cam1") == 40
    assert opened.is_sparse("cam0")  # capture's default storage
    rig = load_calibration(take / "calibration.toml")
    labels = read_labels(take / "labels.toml")
    assert rig.names == ["cam0", "cam1"] and set(labels) == {"cam0", "cam1"}
    image = stored_image(take, "cam0", 0)
    assert image.shape == (480, 640) and image.dtype == np.uint8 and image.max() > 200
    trc = read_trc(tmp_path / "live.trc")
    assert trc.n_frames == 40 and np.isfinite(trc.xyz).any()
    summary = report(take)
    assert summary["frames"] == 40 and summary["frames_written"] == 80
    assert summary["cameras"]["cam0"]["writer_drops"] == 0
    assert summary["cameras"]["cam1"]["dropped"] == 0
    assert summary["stopped_by"] == "duration"
    # The recorded take processes offline like any other.
    assert main(["process", str(take), "-o", str(tmp_path / "again.trc"), "--quiet"]) == 0
    assert read_trc(tmp_path / "again.trc").n_frames == 40


CAMERA_PLUGIN = '''
import time

import numpy as np

from openmocap.cameras.base import Camera
from openmocap.types import Frame


class DotCamera(Camera):
    """A researcher's camera: a bright dot crossing a dark image, paced to its rate."""

    def __init__(self, name, rate=None, size=None, epoch=None):
        self.name, self.rate, self.size = name, rate or 50.0, size or (64, 48)
        self.epoch, self.index = epoch, 0

    @classmethod
    def from_source(cls, name, *, rate=None, size=None, epoch=None):
        return cls(name, rate, size, epoch)

    def open(self):
        self.epoch = time.perf_counter() if self.epoch is None else self.epoch

    def grab(self):
        due = self.epoch + self.index / self.rate
        time.sleep(max(0.0, due - time.perf_counter()))
        w, h = self.size
        image = np.zeros((h, w), np.uint8)
        x = 4 + self.index % (w - 8)
        image[h // 2 - 1:h // 2 + 2, x - 1:x + 2] = 250
        frame = Frame(self.name, self.index, due - self.epoch, image)
        self.index += 1
        return frame
'''


def test_a_camera_from_outside_the_package_records_a_take(tmp_path: Path) -> None:
    plugin = tmp_path / "lab" / "dot_camera.py"
    plugin.parent.mkdir()
    plugin.write_text(CAMERA_PLUGIN)
    take = tmp_path / "dots"
    source = f"{plugin}:DotCamera"
    assert main(["capture", "--source", source, "--source", source, "--frames", "25",
                 "--rate", "50", "--size", "80x60", "-o", str(take), "--quiet"]) == 0
    opened = open_take(take)
    assert opened.cameras == ["cam0", "cam1"] and opened.n_frames == 25
    assert opened.rate == 50.0
    image = stored_image(take, "cam1", 10)
    assert image.shape == (60, 80) and image[30, 14] == 250 and image[30, 20] == 0


def test_an_unknown_camera_plugin_is_one_line_and_status_2(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["capture", "--source", "nonesuch.cams:Camera", "-o", str(tmp_path / "t"),
                 "--frames", "5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--source" in err[0] and "nonesuch" in err[0]
    assert not (tmp_path / "t").exists()


def test_an_ffv1_capture_without_the_live_pipeline(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture) -> None:
    take = tmp_path / "video"
    assert main(["capture", "--cameras", "1", "--duration", "0.3", "--format", "ffv1",
                 "--no-live", "-o", str(take)]) == 0
    assert (take / "cam0.mkv").is_file() and not (tmp_path / "video.trc").exists()
    assert open_take(take).n_frames == 30
    err = capsys.readouterr().err
    assert "take " in err and "30 frames at 100 Hz" in err and "0 dropped by the writer" in err


def test_the_take_is_named_for_the_time_by_default(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["capture", "--cameras", "1", "--frames", "5", "--no-live", "--quiet"]) == 0
    (take,) = tmp_path.glob("take-*")
    assert open_take(take).n_frames == 5


@pytest.mark.parametrize("args, problem", [
    (["--source", "webcam"], "unknown source 'webcam'"),
    (["--source", "synthetic", "--source", "v100"], "cannot be mixed"),
    (["--source", "opencv:1", "--source", "opencv:1"], "the same camera is given twice"),
    (["--duration", "0"], "--duration: must be positive"),
    (["--frames", "0"], "--frames: must be at least 1"),
    (["--source", "v100", "--labels", "x.toml"], "labels need the rig's --calibration"),
    (["--calibration", "rig.toml"], "the synthetic rig uses its own"),
])
def test_bad_capture_arguments_are_one_line_and_status_2(
        args: list[str], problem: str, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    take = tmp_path / "t"
    assert main(["capture", *args, "-o", str(take)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and problem in err and not take.exists()


def test_an_occupied_take_folder_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "keep.txt").write_text("mine")
    assert main(["capture", "-o", str(tmp_path / "t")]) == 2
    assert "already exists and is not empty" in capsys.readouterr().err
    assert os.listdir(tmp_path / "t") == ["keep.txt"]


def moving_blob(k: int) -> np.ndarray:
    return np.array([[100 + r, 200 + k, 206 + k] for r in range(6)])


def test_unplugging_a_v100_mid_capture_leaves_a_valid_take_naming_the_camera(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    frames = [moving_blob(k) for k in range(200)]
    steady = FakeV100(serial=1, address=3, frames=frames, rate=100.0)
    pulled = FakeV100(serial=2, address=4, frames=frames, rate=100.0, unplug_after=30)
    monkeypatch.setattr(transport, "USB", FakeUsb([pulled, steady]))
    take = tmp_path / "v100"
    assert main(["capture", "--source", "v100", "--frames", "80", "-o", str(take)]) == 0
    err = capsys.readouterr().err
    assert "camera cam1 lost" in err and "unplugged" in err
    assert "camera cam1 was lost mid-capture" in err
    summary = report(take)
    assert "unplugged" in summary["cameras"]["cam1"]["lost"]
    assert "lost" not in summary["cameras"]["cam0"]
    kept = stored(take, "cam1")
    assert stored(take, "cam0") == 80 and 25 <= kept <= 30
    opened = open_take(take)  # the take stays valid: it ends at the shorter camera
    assert opened.cameras == ["cam0", "cam1"] and opened.n_frames == kept
    first = stored_image(take, "cam0", 0)
    assert first.shape == (480, 640)
    assert np.array_equal(first > 0, paint_runs(frames[0], (640, 480)) > 0) or \
        summary["cameras"]["cam0"]["camera_drops"] > 0
    assert summary["cameras"]["cam0"]["writer_drops"] == 0


def test_v100_cameras_with_calibration_and_labels_give_a_live_trc(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from openmocap.cameras.synthetic import synthetic_rig_cameras
    from openmocap.synthetic.take import first_frame_labels
    from openmocap.tracking.threshold import find_runs

    cameras, rig = synthetic_rig_cameras(2, realtime=False, loop=False, n_frames=90,
                                         clutter=False)
    streams = []
    for camera in cameras:
        camera.open()
        streams.append([find_runs(camera.grab().image, 80) for _ in range(90)])
    origin = time.perf_counter() + 0.5  # both film one scene on one clock
    fakes = [FakeV100(serial=k + 1, address=k + 1, frames=s, rate=100.0, origin=origin)
             for k, s in enumerate(streams)]
    monkeypatch.setattr(transport, "USB", FakeUsb(fakes))
    save_calibration(rig, tmp_path / "rig.toml")
    write_labels(tmp_path / "labels.toml", first_frame_labels(cameras[0].scene))
    take = tmp_path / "v100"
    assert main(["capture", "--source", "v100", "--frames", "50", "-o", str(take),
                 "--calibration", str(tmp_path / "rig.toml"),
                 "--labels", str(tmp_path / "labels.toml"), "--quiet"]) == 0
    trc = read_trc(tmp_path / "v100.trc")
    assert trc.n_frames == 50
    truth = cameras[0].scene.motion
    labelled = [k for k, n in enumerate(trc.names) if n in truth.names]
    assert len(labelled) >= 10
    names = [truth.names.index(trc.names[k]) for k in labelled]
    # The take starts where the cameras were when the capture began (a few frames in).
    errors = [np.linalg.norm(trc.xyz[:, labelled] - truth.xyz[shift:shift + 50, names], axis=2)
              for shift in range(40)]
    error = min(errors, key=np.nanmedian)
    assert np.isfinite(error).sum() >= 3 * 50  # two cameras see a few markers each frame
    assert np.nanmedian(error) < 5.0  # mm: stripes (binary centroids) of 640x480 cameras
    assert (take / "calibration.toml").is_file() and (take / "labels.toml").is_file()
    summary = report(take)
    assert [summary["cameras"][c]["dropped"] for c in ("cam0", "cam1")] == [0, 0]
    # Processing the recorded take gives the live TRC's labelled markers where the live
    # pipeline had them (the same frames, the same POIs), and names over the whole take
    # what the live one could name only once seen (its second pass).
    assert main(["process", str(take), "-o", str(tmp_path / "offline.trc"), "--quiet"]) == 0
    offline = read_trc(tmp_path / "offline.trc")
    assert offline.n_frames == trc.n_frames
    shared = live_samples = 0
    for k in labelled:
        j = offline.names.index(trc.names[k])
        both = np.isfinite(trc.xyz[:, k]).all(axis=1) & np.isfinite(offline.xyz[:, j]).all(axis=1)
        np.testing.assert_array_equal(offline.xyz[both, j], trc.xyz[both, k])
        shared += both.sum()
        live_samples += np.isfinite(trc.xyz[:, k]).all(axis=1).sum()
    assert shared >= 0.9 * live_samples


def test_ctrl_c_finishes_the_take_and_the_trc(tmp_path: Path) -> None:
    take = tmp_path / "interrupted"
    process = subprocess.Popen(["openmocap", "capture", "--cameras", "2", "-o", str(take),
                                "--quiet"], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        runs = take / "cam0.runs"
        while not (runs.is_file() and runs.stat().st_size >= 16) or stored(take, "cam0") < 20:
            assert process.poll() is None, process.stderr.read()
            assert time.monotonic() < deadline, "the capture never got going"
            time.sleep(0.1)
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, err
    summary = report(take)
    assert summary["stopped_by"] == "Ctrl-C"
    n = open_take(take).n_frames
    assert n == summary["frames"] >= 20
    assert read_trc(tmp_path / "interrupted.trc").n_frames == n
    assert not (tmp_path / "interrupted.trc.partial").exists()


# The recorder and the live feed --------------------------------------------------------


def image(value: int, size: tuple[int, int] = (8, 6)) -> np.ndarray:
    return np.full((size[1], size[0]), value, np.uint8)


def test_when_the_disk_cannot_keep_up_frames_are_replaced_and_counted(tmp_path: Path) -> None:
    events: list[str] = []
    recorder = TakeRecorder(tmp_path / "take", {"cam0": (8, 6)}, 100.0, buffer_bytes=48 * 3,
                            on_event=events.append)
    gate = threading.Event()
    store = recorder._store

    def slow_disk(item, record):  # the disk stalls until the test lets it go
        gate.wait(30)
        store(item, record)

    recorder._store = slow_disk
    recorder.open()
    for i in range(20):
        recorder.submit("cam0", i, Frame("cam0", i, i / 100, image(i + 1)))
    gate.set()
    summary = recorder.close()
    record = summary.cameras[0]
    # One frame is with the stalled writer, three more fit in the 3-frame buffer.
    assert record.writer_drops == 20 - 3 and record.written == 20
    assert summary.max_queued_bytes <= 48 * 3 and summary.max_lag > 0
    assert any("falling behind" in e for e in events)
    assert any("cannot keep up" in e for e in events)
    files = sorted((tmp_path / "take" / "cam0").glob("*.png"))
    values = [int(cv2.imread(str(f), cv2.IMREAD_UNCHANGED).max()) for f in files]
    assert values[:3] == [1, 2, 3] and values[3:] == [0] * 17  # black, in their place
    assert open_take(tmp_path / "take").n_frames == 20


def test_dropped_frames_are_black_and_a_lost_camera_ends_at_its_last_frame(
        tmp_path: Path) -> None:
    recorder = TakeRecorder(tmp_path / "take", {"a": (8, 6), "b": (8, 6), "c": (8, 6)}, 50.0)
    recorder.open()
    for i in range(10):
        recorder.submit("a", i, None if i in (3, 9) else Frame("a", i, 0, image(9)))
        if i < 6:
            recorder.submit("b", i, None if i >= 4 else Frame("b", i, 0, image(9)))
    recorder.submit("a", 12, Frame("a", 12, 0, image(9)))  # 10 and 11 skipped
    recorder.end_camera("b", "DeviceGone: unplugged")
    recorder.submit("b", 6, Frame("b", 6, 0, image(9)))  # sent before the loss came out
    recorder.submit("b", 7, None)
    summary = recorder.close()
    a, b, c = summary.cameras
    assert (a.written, a.camera_drops) == (13, 4)
    assert (b.written, b.camera_drops, b.lost) == (7, 2, "DeviceGone: unplugged")
    assert c.written == 0
    assert summary.n_frames == 7 and summary.frames_written == 20
    take = open_take(tmp_path / "take")
    assert take.cameras == ["a", "b"] and take.n_frames == 7 and take.rate == 50.0
    assert not (tmp_path / "take" / "c").exists()  # the camera that never sent is left out
    black = cv2.imread(str(tmp_path / "take" / "a" / "frame_000003.png"), cv2.IMREAD_UNCHANGED)
    assert black.shape == (6, 8) and black.max() == 0
    with pytest.raises(ValueError, match="submitted after"):
        recorder.submit("a", 1, None)


def test_a_write_failure_is_reported(tmp_path: Path) -> None:
    events: list[str] = []
    recorder = TakeRecorder(tmp_path / "take", {"a": (8, 6)}, 100.0, on_event=events.append)
    recorder.open()
    recorder.submit("a", 0, Frame("a", 0, 0, image(1)))
    recorder.submit("a", 1, Frame("a", 1, 0, image(1, (4, 4))))  # the wrong size
    summary = recorder.close()
    assert summary.failed and "frame 1" in summary.failed and "expected 6x8" in summary.failed
    assert any("cannot write" in e for e in events)
    assert summary.cameras[0].written == 1


class ListWriter(MarkerWriter):
    def __init__(self) -> None:
        super().__init__("mem.trc", ["M1"], 100.0)
        self.rows: list[np.ndarray] = []
        self.closed = False

    def write(self, markers: Markers3D, filled: np.ndarray | None = None) -> None:
        self.rows.append(markers.xyz.copy())

    def close(self) -> None:
        self.closed = True

    def abort(self, keep_partial: bool = False) -> None:
        pass


def test_the_live_feed_skips_when_behind_and_the_trc_stays_aligned() -> None:
    class Cam:
        name, size, rate = "cam0", (8, 6), 100.0

    feed = LiveFeed([Cam()], 100.0, max_backlog=2)
    frames = {"cam0": Frame("cam0", 0, 0.0, image(5))}
    offered = [feed.offer(Group(i, i / 100, frames if i != 1 else {"cam0": None}))
               for i in range(4)]
    assert offered == [True, True, False, False] and feed.skipped == 2
    (camera,) = feed.cameras
    first, second = camera.grab(), camera.grab()
    assert first.index == 0 and first.image.max() == 5
    assert second.index == 1 and second.image.max() == 0  # no frame: black
    assert feed.offer(Group(4, 0.04, frames))
    feed.end()
    assert camera.grab().index == 4 and camera.grab() is None
    writer = AlignedWriter(ListWriter(), feed)
    one = Markers3D(["M1"], np.ones((1, 3)), np.zeros(1), np.ones((1, 1), bool))
    for _ in range(3):  # the pipeline finished groups 0, 1 and 4
        writer.write(one)
    writer.close()
    rows = writer.inner.rows
    assert len(rows) == 5 and writer.inner.closed
    assert [bool(np.isfinite(r).all()) for r in rows] == [True, True, False, False, True]


class ListCamera(Camera):
    """Frames of the given indices, then None (the source ended); ``pause`` s apart."""

    def __init__(self, name: str, indices: list[int] | None, pause: float = 0.0) -> None:
        self.name, self.size, self.rate = name, (8, 6), 100.0
        self.indices = indices
        self.pause = pause
        self.next = 0

    def grab(self) -> Frame | None:
        time.sleep(self.pause)
        if self.indices is None:  # endless
            self.next += 1
            return Frame(self.name, self.next - 1, (self.next - 1) / 100, image(self.next % 200))
        if self.next >= len(self.indices):
            return None
        index = self.indices[self.next]
        self.next += 1
        return Frame(self.name, index, index / 100, image(index + 1))


def camera_line_drops(lines: list[str]) -> dict[str, int]:
    return {line.split(":")[0]: int(line.split(", ")[1].split()[0])
            for line in lines if line.startswith("cam")}


def top_line_drops(lines: list[str]) -> int:
    return int(lines[0].split(" dropped by cameras")[0].rsplit(", ", 1)[1])


def test_the_summary_counts_drops_once_whether_a_camera_ended_or_dropped(tmp_path: Path) -> None:
    # cam1 drops its frame 5; cam0 ends after frame 9 while cam1 goes on to 12: cam0's
    # missing frames 10-12 are the end of its recording, not drops (they were counted, and
    # written black, as drops: the summary said 4 dropped by cameras, its lines 0 and 1).
    cameras = [ListCamera("cam0", list(range(10))),
               ListCamera("cam1", [k for k in range(13) if k != 5])]
    recorder = TakeRecorder(tmp_path / "take", {c.name: c.size for c in cameras}, 100.0)
    recorder.open()
    capture = LiveCapture(cameras, recorder, 100.0, mode="index", max_wait=0.05)
    capture.start()
    assert capture.wait(30)
    report = capture.finish()
    lines = report.lines()
    assert camera_line_drops(lines) == {"cam0": 0, "cam1": 1}
    assert top_line_drops(lines) == 1
    cams = report.to_dict()["cameras"]
    assert [cams[n]["camera_drops"] for n in ("cam0", "cam1")] == [0, 1]
    assert [cams[n]["dropped"] for n in ("cam0", "cam1")] == [0, 1]
    assert pngs(tmp_path / "take" / "cam0") == 10 and pngs(tmp_path / "take" / "cam1") == 13
    assert open_take(tmp_path / "take").n_frames == 10


def test_cameras_stopped_a_frame_apart_leave_a_take_of_equal_folders(tmp_path: Path) -> None:
    cameras = [ListCamera(f"cam{k}", None, 0.002 * (k + 1)) for k in range(4)]
    recorder = TakeRecorder(tmp_path / "take", {c.name: c.size for c in cameras}, 100.0)
    recorder.open()
    capture = LiveCapture(cameras, recorder, 100.0, mode="index")
    capture.start()
    time.sleep(0.3)
    capture.stop("Ctrl-C")
    report = capture.finish()
    lines = report.lines()
    assert top_line_drops(lines) == sum(camera_line_drops(lines).values()) == 0
    assert report.recording.camera_drops == 0
    counts = {pngs(tmp_path / "take" / c.name) for c in cameras}
    assert counts == {report.recording.n_frames} and report.recording.n_frames > 5
