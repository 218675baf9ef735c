"""Names that stick in the live session: the rig's loop, the named count, the marker model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_gui_session import wait_until  # the session tests' wait, one place

from openmocap.cameras.synthetic import SyntheticCamera, looped_position
from openmocap.errors import InputError
from openmocap.labels.model import MarkerModel, load_model
from openmocap.session import Session, SyntheticRig, synthetic_session
from openmocap.settings import Settings


def frames_after(session: Session, n: int) -> None:
    start = session.snapshot(images=False, cameras=[])
    first = -1 if start is None else start.index

    def done() -> bool:
        snap = session.snapshot(images=False, cameras=[])
        return snap is not None and snap.index >= first + n
    wait_until(done, what=f"{n} frames")


def tracks_mode() -> Settings:
    return Settings.from_dict({"reconstruction": {"mode": "tracks"}})


def motion_at(xyz: np.ndarray, positions: list[float]) -> np.ndarray:
    """``xyz`` (F, M, 3) at fractional frames ``positions``, linearly interpolated."""
    p = np.asarray(positions, dtype=np.float64)
    f0 = np.minimum(np.floor(p).astype(int), len(xyz) - 2)
    w = (p - f0)[:, None, None]
    return (1 - w) * xyz[f0] + w * xyz[f0 + 1]


def largest_steps(shown: np.ndarray) -> np.ndarray:
    """Per step between consecutive frames of ``shown`` (F, M, 3): its largest marker move."""
    step = np.linalg.norm(np.diff(shown, axis=0), axis=2)
    return np.nanmax(np.where(np.isfinite(step), step, -np.inf), axis=1)


# --- the rig's loop -------------------------------------------------------------------------

def test_the_rig_plays_its_walk_without_a_jump_at_the_loop() -> None:
    cameras, _, _ = SyntheticRig(n_cameras=2).walk()
    camera = cameras[0]
    assert isinstance(camera, SyntheticCamera) and camera.loop
    n = camera.n_frames
    xyz = camera.scene.motion.xyz
    inside = largest_steps(xyz)
    positions = [camera.motion_position(i) for i in range(3 * n)]  # two turns and back
    assert positions[0] == 0.0 and max(positions) == n - 1 and 0.0 in positions[1:]
    turn = int(np.argmax(positions))
    assert np.all(np.diff(positions[: turn + 1]) > 0) and positions[turn + 1] < n - 1
    shown = motion_at(xyz, positions)
    steps = largest_steps(shown)
    assert steps.max() <= inside.max() + 1e-9
    # Nor a jerk: turning round at the walk's start (fast feet) changes no marker's velocity
    # more than the walk's own first frames do; turning at once would reverse it in a frame.
    def jerk(shown: np.ndarray) -> float:
        return float(np.nanmax(np.linalg.norm(np.diff(shown, 2, axis=0), axis=2)))

    own = jerk(xyz[:30])
    period = 2 * (n - 1) + 2 * camera.ease
    around = range(int(period) - 30, int(period) + 30)
    assert jerk(motion_at(xyz, [camera.motion_position(i) for i in around])) <= own
    sharp = [looped_position(i, n, "bounce") for i in range(2 * n - 32, 2 * n + 28)]
    assert jerk(motion_at(xyz, sharp)) > 5 * own
    # The walk ends far from where it starts: starting it again would be a jump.
    wrapped = [looped_position(i, n, "wrap") for i in range(3 * n)]
    assert largest_steps(motion_at(xyz, wrapped)).max() > 5 * inside.max()


def test_a_bouncing_camera_renders_the_frames_it_says() -> None:
    cameras, _, _ = SyntheticRig(n_cameras=2).walk()
    scene = cameras[1].scene
    camera = SyntheticCamera(scene.calibration.cameras[1], rate=100.0, realtime=False,
                             n_frames=4, ease_s=0.0, scene=scene, scene_index=1)
    camera.open()
    grabbed = [camera.grab() for _ in range(8)]
    assert [f.index for f in grabbed] == list(range(8))
    assert [camera.motion_position(i) for i in range(8)] == [0, 1, 2, 3, 2, 1, 0, 1]
    rng = np.random.default_rng([0, 1, 2])  # the camera's noise seed
    expected = [scene.render(1, int(camera.motion_position(i)), rng) for i in range(8)]
    assert all(np.array_equal(f.image, e) for f, e in zip(grabbed, expected, strict=True))
    # Eased, frames between two of the motion's show its markers in between.
    eased = SyntheticCamera(scene.calibration.cameras[1], rate=100.0, realtime=False,
                            scene=scene, scene_index=1)
    position = eased.motion_position(3)
    assert 0 < position < 1
    pixels, _ = eased._markers_at(position)
    drawn = scene.views.drawn[1, 0]
    between = (1 - position) * scene.views.pixels[1, 0, drawn] + position * scene.views.pixels[
        1, 1, drawn]
    np.testing.assert_allclose(pixels, between)
    assert looped_position(5, 1) == 0.0 and looped_position(9, 4, "wrap") == 1.0
    with pytest.raises(ValueError, match="loop"):
        looped_position(0, 4, "sideways")


# --- named / shown --------------------------------------------------------------------------

def test_the_session_counts_the_markers_shown_that_carry_a_name(tmp_path: Path) -> None:
    labelled = synthetic_session(2, settings=tracks_mode())
    assert labelled.name_counts() == (0, 0)  # nothing shown yet
    assert labelled.is_named("Head") and not labelled.is_named("M001")
    with labelled:
        frames_after(labelled, 40)  # new tracks wait 0.1 s for a name before they show
        labelled.pause()  # one frame for both looks
        named, shown = labelled.name_counts()
        snap = labelled.snapshot(images=False, cameras=[])
        finite = np.isfinite(snap.markers.xyz).all(axis=1)
        assert shown == int(finite.sum()) >= 8
        assert named >= 3  # the first frame's labels (markers it lacks: M001...)
        assert named == sum(n in labelled.label_order for n, ok
                            in zip(snap.markers.names, finite, strict=True) if ok)

    unlabelled = synthetic_session(2, settings=tracks_mode(), labelled=False)
    with unlabelled:
        frames_after(unlabelled, 40)
        named, shown = unlabelled.name_counts()
        assert shown >= 8 and named == 0  # M001, M002, ...: no names
        # An operator may call a marker M001 all the same: then it is a name.
        unlabelled.names = ["M001"]
        assert unlabelled.is_named("M001") and not unlabelled.is_named("M002")
        # Nothing named, so the marker model has learned nothing to save.
        with pytest.raises(InputError, match="learned nothing"):
            unlabelled.save_marker_model(tmp_path / "empty.toml")
        assert not (tmp_path / "empty.toml").exists()


# --- the marker model -----------------------------------------------------------------------

def test_the_marker_model_learns_live_saves_and_loads(tmp_path: Path) -> None:
    session = synthetic_session(2, settings=tracks_mode())
    with session:
        frames_after(session, 60)
        learned = session.marker_model
        assert learned.frames >= 5 and set(learned.names) <= set(session.label_order)
        path = tmp_path / "model.toml"
        saved = session.save_marker_model(path)
        model = load_model(path)
        assert model.names == saved.names and model.frames == saved.frames
        # Bones keep their length: the shank is rigid, the thigh to the shin is not.
        if {"LeftKnee", "LeftAnkle"} <= set(model.names):
            assert "LeftAnkle" in model.partners("LeftKnee")
        mean, _ = model.statistics()
        assert np.isfinite(mean).sum() >= len(model) * (len(model) - 1) // 2
        # The reconstructor running is given the session's model.
        assert session.reconstructor.marker_model is session.marker_model

        other = MarkerModel(["A", "B"])
        other.learn(["A", "B"], np.array([[[0.0, 0, 0], [100.0, 0, 0]],
                                          [[0.0, 0, 0], [101.0, 0, 0]]]))
        other.save(tmp_path / "other.toml")
        loaded = session.load_marker_model(tmp_path / "other.toml")
        assert session.marker_model is loaded and loaded.names[:2] == ["A", "B"]
        assert session.marker_model_source == str(tmp_path / "other.toml")
        assert session.reconstructor.marker_model is loaded
        # ... and every later core run's reconstructor too.
        segments = session.segments
        session.set_setting("tracks", "gate_mm", 45.0)  # restarts the core
        wait_until(lambda: session.segments > segments and session.reconstructor is not None,
                   what="a new core run")
        assert session.reconstructor.marker_model is loaded
        # It learns on from the live frames' named markers.
        wait_until(lambda: len(loaded) > 2 and loaded.frames > 2, what="the model learning")

        (tmp_path / "bad.toml").write_text("version = 1\nmarkers = 3\n")
        with pytest.raises(InputError, match="not a marker model"):
            session.load_marker_model(tmp_path / "bad.toml")
        (tmp_path / "odd.toml").write_text('version = 1\nmarkers = ["A"]\npose_mm = [1]\n')
        with pytest.raises(InputError):
            session.load_marker_model(tmp_path / "odd.toml")
        with pytest.raises(InputError, match="not found"):
            session.load_marker_model(tmp_path / "missing.toml")
        assert session.marker_model is loaded  # a bad file changes nothing
        with pytest.raises(InputError, match="cannot write"):
            session.save_marker_model(tmp_path / "no_folder" / "model.toml")
