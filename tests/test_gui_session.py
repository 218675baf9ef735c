"""The session behind the desktop application, driven headless (no Qt): what the window does."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from openmocap.cameras.base import Camera
from openmocap.errors import InputError
from openmocap.labels.bvh import read_bvh
from openmocap.output.trc import read_trc
from openmocap.session import PLACEHOLDER, Session, bones_between, synthetic_session
from openmocap.settings import Settings
from openmocap.skeleton import Joint, Skeleton
from openmocap.types import Frame

WAIT = 60.0
"""Seconds a test waits for the capture to get somewhere (the machine may be busy)."""


def wait_until(condition: Callable[[], object], timeout: float = WAIT, what: str = "") -> None:
    end = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what or condition}")
        time.sleep(0.02)


def recorded(session: Session, n: int) -> None:
    """Wait until the recording holds ``n`` frames."""
    wait_until(lambda: (session.recording or session.last_recording).frames >= n,
               what=f"{n} frames recorded")


def frames_after(session: Session, n: int) -> None:
    """Wait until ``n`` more frames have been processed."""
    start = session.snapshot(images=False)
    first = -1 if start is None else start.index

    def done() -> bool:
        snap = session.snapshot(images=False)
        return snap is not None and snap.index >= first + n
    wait_until(done, what=f"{n} frames")


def labelled_mode() -> Settings:
    """The original's reconstruction: a 2D tracker per camera follows the labels."""
    return Settings.from_dict({"reconstruction": {"mode": "labelled"}})


def tracks_mode() -> Settings:
    return Settings.from_dict({"reconstruction": {"mode": "tracks"}})


@pytest.fixture
def live() -> Iterator[Session]:
    """The synthetic session (4 cameras, the walk labelled, labelled mode), running."""
    session = synthetic_session(settings=labelled_mode())
    session.start()
    frames_after(session, 5)
    yield session
    session.close()


@pytest.fixture
def unlabelled() -> Iterator[Session]:
    session = synthetic_session(2, labelled=False, settings=labelled_mode())
    session.start()
    frames_after(session, 3)
    yield session
    session.close()


def test_the_default_rig_shows_the_labelled_walk_in_3d(live: Session) -> None:
    frames_after(live, 20)
    snap = live.snapshot()
    assert snap is not None and len(snap.cameras) == 4
    assert all(c.image is not None and c.image.shape == (480, 640) for c in snap.cameras)
    assert all(len(c.pois) > 5 and c.measured.sum() > 5 for c in snap.cameras)
    markers = snap.markers
    assert markers is not None and PLACEHOLDER not in markers.names
    seen = np.isfinite(markers.xyz).all(axis=1)
    assert seen.sum() >= 0.6 * len(markers.names)
    # Bones join markers to their nearest marked ancestor: the hips to a knee, say.
    names = markers.names
    assert (names.index("LeftKnee"), names.index("LeftHip")) in snap.bones
    assert set(live.fps()) == {"cam0", "cam1", "cam2", "cam3"}
    assert all(v > 0 for v in live.fps().values())


def test_label_a_poi_then_it_is_tracked(unlabelled: Session) -> None:
    session = unlabelled
    assert session.labels() == {"cam0": {}, "cam1": {}}
    assert "Head" in session.unused_names("cam0")
    session.pause()
    snap = session.snapshot()
    assert snap is not None and snap.paused
    xy = snap.cameras[0].pois.xy[0]
    session.assign_label("cam0", (xy[0] + 3.0, xy[1] - 2.0), "Head")  # a click near the POI
    assert session.labels()["cam0"] == {"Head": (xy[0], xy[1])}
    assert "Head" not in session.unused_names("cam0")
    assert session.unused_names("cam1")[0] == "Head"  # used elsewhere: offered first
    session.resume()
    frames_after(session, 10)
    snap = session.snapshot()
    state = snap.cameras[0]
    assert state.labels == ["Head"] and state.measured.all()
    assert "Head" in list(state.pois.labels)
    assert snap.markers is not None and snap.markers.names == ["Head"]

    session.pause()
    session.clear_label("cam0", "Head")
    assert session.labels()["cam0"] == {} and session.label_order == []
    with pytest.raises(InputError, match="no POI within"):
        session.assign_label("cam0", (-500.0, -500.0), "Head")


def test_save_and_load_labels(live: Session, tmp_path: Path) -> None:
    live.pause()
    saved = live.save_labels(tmp_path / "labels.toml")
    assert set(saved) == {"cam0", "cam1", "cam2", "cam3"}
    order = live.label_order
    live.clear_labels()
    assert live.label_order == [] and not any(live.labels().values())
    live.load_labels(tmp_path / "labels.toml")
    assert live.labels() == saved
    assert sorted(live.label_order) == sorted(order)
    live.resume()
    frames_after(live, 10)
    snap = live.snapshot(images=False)
    assert all(c.measured.sum() > 5 for c in snap.cameras)  # bound again, tracked on
    with pytest.raises(InputError, match="cam9"):
        (tmp_path / "other.toml").write_text('[cam9]\nHead = [1.0, 2.0]\n')
        live.load_labels(tmp_path / "other.toml")


def test_record_then_read_the_trc_back(live: Session, tmp_path: Path) -> None:
    out = tmp_path / "take.trc"
    assert live.start_recording(out) == out
    recorded(live, 40)
    status = live.recording
    assert status is not None and status.frames > 0
    with pytest.raises(InputError, match="fixed while recording"):
        live.clear_labels()
    done = live.stop_recording()
    assert done is not None and done.done and done.path == out and done.error is None
    assert live.recording is None
    table = read_trc(out)
    assert table.n_frames == done.frames >= 40
    assert table.names == live.label_order and table.rate == 100.0
    # The markers are where the synthetic walk put them (frame i shows the motion at
    # motion_position(i), between two of its frames where the playback slows to turn round).
    rig = live.rig._walk
    first = done.first_index
    camera = live.cameras[0].camera
    position = np.array([camera.motion_position(i) for i in first + np.arange(table.n_frames)])
    f0 = np.minimum(np.floor(position).astype(int), rig.n_frames - 2)
    w = (position - f0)[:, None, None]
    truth = (1 - w) * rig.motion.xyz[f0] + w * rig.motion.xyz[f0 + 1]
    columns = [rig.motion.names.index(n) for n in table.names]
    error = np.linalg.norm(table.xyz - truth[:, columns], axis=2)
    assert np.isfinite(error).mean() > 0.6
    assert np.nanmedian(error) < 5.0
    assert not list(tmp_path.glob("*.partial"))
    assert any("Saved" in m.text for m in live.messages())


def test_an_unwritable_output_folder_is_an_error_and_capture_goes_on(
        live: Session, tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(InputError, match="not a folder"):
        live.start_recording(blocker / "take.trc")
    live.output_folder = blocker / "sub"
    with pytest.raises(InputError):
        live.start_recording()
    assert live.recording is None
    frames_after(live, 5)  # still live
    assert live.running


class _Failing(Camera):
    """A camera that is unplugged after ``after`` frames."""

    def __init__(self, inner: Camera, after: int) -> None:
        self.inner, self.after = inner, after
        self.name, self.size, self.rate = inner.name, inner.size, inner.rate
        self.grabs = 0

    def open(self) -> None:
        self.inner.open()

    def close(self) -> None:
        self.inner.close()

    def grab(self) -> Frame | None:
        self.grabs += 1
        if self.grabs > self.after:
            raise OSError(19, "No such device")
        return self.inner.grab()


def test_a_lost_camera_ends_the_recording_saved_and_capture_goes_on(tmp_path: Path) -> None:
    session = synthetic_session(3, settings=labelled_mode())
    live = session.cameras[2]
    failing = _Failing(live.camera, 10**9)
    live.camera = failing
    with session:
        frames_after(session, 5)
        out = tmp_path / "lost.trc"
        session.start_recording(out)
        recorded(session, 20)
        failing.after = failing.grabs  # unplugged now
        wait_until(lambda: session.recording is None, what="the recording to end")
        messages = " | ".join(m.text for m in session.messages())
        assert "camera cam2 lost" in messages and "No such device" in messages
        assert "going on with 2 cameras" in messages
        last = session.last_recording
        assert last is not None and last.done and last.frames >= 20
        table = read_trc(out)
        assert table.n_frames == last.frames
        frames_after(session, 10)  # the two others go on
        snap = session.snapshot(images=False)
        assert [c.name for c in snap.cameras] == ["cam0", "cam1"] and session.running


def test_settings_apply_live(live: Session, tmp_path: Path) -> None:
    live.set_setting("detection", "threshold", 255)
    frames_after(live, 40)  # past the frames detected before, queued for the capture thread
    assert all(len(c.pois) == 0 for c in live.snapshot(images=False).cameras)
    live.set_setting("detection", "threshold", 80)
    frames_after(live, 40)
    assert all(len(c.pois) > 0 for c in live.snapshot(images=False).cameras)
    segments = live.segments
    live.set_setting("tracking", "gate_pct", 2.5)  # the tracker reads it once per run
    wait_until(lambda: live.segments > segments, what="a new core run")
    assert live.snapshot(images=False).cameras[0].gates[0] == pytest.approx(0.025 * 800)
    with pytest.raises(InputError, match="min_area_pct < max_area_pct"):
        live.set_setting("detection", "min_area_pct", 50.0)
    assert live.settings.detection.min_area_pct < live.settings.detection.max_area_pct
    live.save_settings(tmp_path / "s.toml")
    assert "gate_pct = 2.5" in (tmp_path / "s.toml").read_text()
    live.set_setting("tracking", "gate_pct", 1.0)
    live.load_settings(tmp_path / "s.toml")
    assert live.settings.tracking.gate_pct == 2.5


def test_differential_evolution_on_two_cameras(tmp_path: Path) -> None:
    from openmocap.calibration.differential_evolution import DEParameters

    session = synthetic_session(4, keep=[0, 1], settings=labelled_mode())  # 90 degrees apart
    with session:
        frames_after(session, 100)
        session.pause()
        obs, names, _ = session.correspondences(["cam0", "cam1"])
        assert names == ["cam0", "cam1"] and obs.shape[0] == 2 and obs.shape[1] > 100
        parameters = DEParameters(individuals=40, generations=150, max_rotation_deg=100,
                                  min_focal_px=500, max_focal_px=1100, refine=False)
        job = session.calibrate_de(("cam0", "cam1"), parameters, max_points=120)
        assert job.wait(300) and job.error is None, job.error
        calibration, report = job.result
        # The method's cost has several deep minima on a walk seen by two cameras, so only a
        # fit of the labelled points is asked of it here (its own tests judge its accuracy).
        assert calibration.names == ["cam0", "cam1"] and report.rms_px < 10.0
        assert [c.samples for c in report.cameras] == [120, 120]
        assert calibration.metadata["method"] == "differential-evolution"
        session.set_calibration(calibration, "differential evolution")
        session.resume()
        frames_after(session, 10)
        assert session.algorithms["calibration"] == "differential-evolution"
        assert session.calibration is calibration
        with pytest.raises(InputError, match="two different cameras"):
            session.calibrate_de(("cam0", "cam0"))


def test_wand_samples_are_counted_live() -> None:
    session = synthetic_session(3)
    with session:
        frames_after(session, 3)
        session.replace_cameras(session.rig.wand(), {})
        session.start_wand_collection()
        frames_after(session, 120)
        samples = session.wand_samples()
        assert samples.cameras == ["cam0", "cam1", "cam2"]
        assert samples.counts.min() > 20 and samples.pixels.shape[1] >= 120
        again = session.wand_samples()  # only new frames are searched
        assert again.pixels.shape[1] >= samples.pixels.shape[1]
        assert np.array_equal(again.pixels[:, : samples.pixels.shape[1]], samples.pixels,
                              equal_nan=True)
        session.stop_wand_collection()
        kept = session.wand_samples().pixels.shape[1]
        frames_after(session, 10)
        assert session.wand_samples().pixels.shape[1] == kept
        session.pause()
        job = session.calibrate_wand()  # in the background, as the dialog runs it
        assert job.wait(300) and job.error is None, job.error
        calibration, report = job.result
        assert calibration.names == ["cam0", "cam1", "cam2"] and report.rms_px < 0.5
        assert abs(report.wand_mean_mm - 500.0) < 2.0 and job.progress == 1.0
        session.set_calibration(calibration, "wand")
        assert session.algorithms["calibration"] == "wand"
        session.stop_wand_collection(discard=True)
        assert session.wand_samples() is None
        with pytest.raises(InputError, match="collect wand samples first"):
            session.calibrate_wand()


def test_bones_join_each_marker_to_its_nearest_marked_ancestor() -> None:
    joints = [Joint("Hips", -1, np.zeros(3)), Joint("LHipJoint", 0, np.zeros(3)),
              Joint("LeftHip", 1, np.zeros(3)), Joint("LeftKnee", 2, np.zeros(3)),
              Joint("Head", 0, np.zeros(3))]
    skeleton = Skeleton(joints)
    assert bones_between(skeleton, ["LeftKnee", "Hips", "LeftHip"]) == [(0, 2), (2, 1)]
    assert bones_between(skeleton, ["Head", "Elsewhere"]) == []
    assert bones_between(None, ["Hips"]) == []


def test_names_from_a_bvh_or_a_names_file(live: Session, tmp_path: Path, fixtures: Path) -> None:
    bvh = next(fixtures.rglob("*.bvh"))
    names = live.load_names(bvh)
    assert names == read_bvh(bvh).skeleton.names and live.skeleton is not None
    (tmp_path / "names.txt").write_text("# markers\nHead\nLeftWrist\n")
    assert live.load_names(tmp_path / "names.txt") == ["Head", "LeftWrist"]
    assert live.skeleton is None
    assert live.snapshot(images=False).bones == []
    with pytest.raises(InputError):
        live.load_names(tmp_path / "missing.bvh")


def test_the_tracks_mode_names_3d_tracks_from_labels(tmp_path: Path) -> None:
    session = synthetic_session(4, settings=tracks_mode())
    with session:
        assert session.tracks_mode and session.algorithms["reconstructor"] == "tracks"
        frames_after(session, 30)
        snap = session.snapshot(images=False)
        markers = snap.markers
        assert markers is not None
        named = [n for n in markers.names if n in session.label_order]
        assert len(named) >= 0.6 * len(session.label_order)
        state = snap.cameras[0]
        assert len(state.labels) > 5 and (state.gates > 0).all()
        # A label is where its marker projects: on one of the camera's POIs.
        gap = np.linalg.norm(state.xy[:, None] - state.pois.xy[None], axis=2).min(axis=1)
        assert np.median(gap) < 1.0
        session.pause()
        labels = session.labels()
        session.resume()
        assert sum(len(t) for t in labels.values()) > 10
        frames_after(session, 20)
        again = session.snapshot(images=False).markers
        assert len([n for n in again.names if n in session.label_order]) >= 0.6 * len(named)
        out = tmp_path / "tracks.trc"
        session.start_recording(out)
        recorded(session, 20)
        done = session.stop_recording()
        table = read_trc(out)
        assert table.n_frames == done.frames and set(named) <= set(table.names)


def test_a_warmed_up_session_says_it_is_preparing_until_frames_flow() -> None:
    session = synthetic_session(2, settings=labelled_mode(), warm_up=True)
    assert session.preparing is None  # not started
    with session:
        assert session.snapshot() is None and session.preparing is not None
        frames_after(session, 3)
        assert session.preparing is None
        markers_only = session.snapshot(images=False, cameras=[])
        assert markers_only.cameras == [] and markers_only.markers is not None
        one = session.snapshot(cameras=["cam1"])
        assert [c.name for c in one.cameras] == ["cam1"] and one.cameras[0].image is not None


def test_live_synthetic_cameras_render_the_scene_on_every_loop() -> None:
    """The live cameras keep each frame's marker light: the images stay the scene's."""
    from openmocap.cameras.synthetic import synthetic_rig_cameras

    cameras, _ = synthetic_rig_cameras(2, realtime=False, n_frames=4, loop_mode="wrap")
    camera = cameras[1]
    camera.open()
    grabbed = [camera.grab().image for _ in range(8)]  # two loops: kept light the second time
    rng = np.random.default_rng([0, 1, 2])  # the camera's noise seed
    expected = [camera.scene.render(1, i % 4, rng) for i in range(8)]
    assert all(np.array_equal(a, b) for a, b in zip(grabbed, expected, strict=True))
    assert not np.array_equal(grabbed[0], grabbed[4])  # the noise differs
    assert len(camera._light) == 4
