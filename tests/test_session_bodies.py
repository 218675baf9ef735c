"""Rigid bodies in the live session, headless: select markers on the synthetic rig, create a
body, rename, delete, save and load ``bodies.toml``, and the poses each frame."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from openmocap.bodies.live import LiveBodies
from openmocap.bodies.model import RigidBody, read_bodies, write_bodies
from openmocap.errors import InputError
from openmocap.session import Session, synthetic_session
from openmocap.types import Markers3D

WAIT = 60.0
"""Seconds a test waits for the capture to get somewhere (the machine may be busy)."""
PELVIS = ["Hips", "LeftHip", "RightHip"]
"""Markers of the walk that keep their distances (one segment of the skeleton)."""


def wait_until(condition: Callable[[], object], what: str) -> None:
    end = time.monotonic() + WAIT
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def frames_after(session: Session, n: int) -> None:
    start = session.snapshot(images=False, cameras=[])
    first = -1 if start is None else start.index

    def done() -> bool:
        snap = session.snapshot(images=False, cameras=[])
        return snap is not None and snap.index >= first + n
    wait_until(done, f"{n} frames")


@pytest.fixture(scope="module")
def live() -> Iterator[Session]:
    """The application's default session (4 cameras, 3D tracks, the walk labelled), running."""
    session = synthetic_session()
    session.start()
    frames_after(session, 5)
    yield session
    session.close()


@pytest.fixture
def paused(live: Session) -> Iterator[Session]:
    """The live session paused, with no body and nothing selected."""
    live.pause()
    live.bodies.clear_selection()
    for body in live.bodies.bodies:
        live.delete_body(body.name)
    yield live
    live.resume()


def markers_in(session: Session, names: list[str]) -> np.ndarray:
    """(k, 3) positions of ``names`` in the shown frame (calibration units)."""
    markers = session.snapshot(images=False, cameras=[]).markers
    return np.array([markers.xyz[markers.names.index(n)] for n in names])


def click_on(session: Session, names: list[str]) -> str:
    """Shift-click each of ``names``, 2 px off, in a camera that used them all and shows no
    other marker within 12 px of them; the camera."""
    markers = session.snapshot(images=False, cameras=[]).markers
    rows = [markers.names.index(n) for n in names]
    seen = np.isfinite(markers.xyz).all(axis=1)
    for k, model in enumerate(session.calibration.cameras):
        if not markers.cameras[rows, k].all():
            continue
        xy = model.project(markers.xyz[seen])
        shown = [n for n, ok in zip(markers.names, seen, strict=True) if ok]
        mine = np.array([shown.index(n) for n in names])
        gaps = np.linalg.norm(xy[mine][:, None] - xy[None], axis=-1)
        gaps[np.arange(len(mine)), mine] = np.inf
        if gaps.min() < 12.0:
            continue
        for name, p in zip(names, xy[mine], strict=True):
            assert session.select_marker(model.name, (p[0] + 2.0, p[1] - 1.0)) == (name, True)
        return model.name
    raise AssertionError(f"no camera shows all of {names} apart")


def test_select_markers_in_a_camera_and_create_a_body(paused: Session) -> None:
    session = paused
    camera = click_on(session, PELVIS)
    assert session.bodies.selected == PELVIS
    assert len(session.selection_in(camera)) == 3
    # A second click on a marker unselects it; another selects it again.
    xy = session.calibration.cameras[session.calibration.names.index(camera)].project(
        markers_in(session, ["Hips"]))[0]
    assert session.select_marker(camera, tuple(xy)) == ("Hips", False)
    assert session.bodies.selected == PELVIS[1:]
    with pytest.raises(InputError, match="select at least 3 markers.*2 selected"):
        session.create_body()
    assert session.select_marker_named("Hips") is True
    assert session.select_marker(camera, (-400.0, -400.0)) is None  # nothing near

    where = markers_in(session, session.bodies.selected)
    body = session.create_body()
    assert (body.name, body.id, body.markers) == ("body1", 1, ("LeftHip", "RightHip", "Hips"))
    assert np.allclose(body.layout.mean(axis=0), 0.0, atol=1e-9)  # pivot at the centroid
    assert np.allclose(body.pivot, 0.0)
    assert np.allclose(body.layout, where - where.mean(axis=0))  # mm, world-aligned
    assert session.bodies.selected == []
    assert [b.name for b in session.bodies.bodies] == ["body1"]

    # The next body takes the next free name and id; a marker is in one body only.
    click_on(session, ["Chest2", "LeftShoulder", "RightShoulder"])
    second = session.create_body()
    assert (second.name, second.id) == ("body2", 2)
    click_on(session, ["Hips", "Chest", "Chest2"])
    with pytest.raises(InputError, match="marker Hips is also in body body1"):
        session.create_body()
    assert len(session.bodies.bodies) == 2
    session.delete_body("body1")
    assert [b.name for b in session.bodies.bodies] == ["body2"]
    assert session.bodies.next_id() == 1 and session.bodies.next_name() == "body1"


def test_rename_save_and_load_bodies(paused: Session, tmp_path: Path) -> None:
    session = paused
    click_on(session, PELVIS)
    session.create_body("pelvis")
    renamed = session.rename_body("pelvis", "hips")
    assert renamed.name == "hips" and renamed.markers == tuple(PELVIS)  # real names are kept
    with pytest.raises(InputError, match="no body 'pelvis'"):
        session.rename_body("pelvis", "other")
    with pytest.raises(InputError, match="not a usable body name"):
        session.rename_body("hips", " ")
    path = tmp_path / "bodies.toml"
    saved = session.save_bodies(path)
    assert [b.name for b in read_bodies(path)] == ["hips"]
    assert np.allclose(read_bodies(path)[0].layout, saved[0].layout, atol=1e-4)
    session.delete_body("hips")
    assert session.bodies.bodies == []
    with pytest.raises(InputError, match="no rigid body is defined yet"):
        session.save_bodies(tmp_path / "none.toml")
    loaded = session.load_bodies(path)
    assert [(b.name, b.id, b.markers) for b in loaded] == [("hips", 1, tuple(PELVIS))]
    assert session.bodies.source == str(path)


@pytest.mark.parametrize("text, problem", [
    ('[bodies.drone]\nid = 1\nlayout = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]\n',
     "body drone: layout must be 3 or more rows"),
    ('[bodies.a]\nid = 1\nlayout = [[0,0,0],[1,0,0],[0,1,0]]\n'
     '[bodies.b]\nid = 1\nlayout = [[0,0,0],[2,0,0],[0,2,0]]\n', "body b: id 1 is also body a's"),
    ('[bodies.c]\nid = 1\nlayout = [[0,0,0],[1,0,0],[0,nan,0]]\n', "body c: layout has a "
     "non-finite"),
])
def test_a_bad_bodies_file_is_one_line_and_changes_nothing(paused: Session, tmp_path: Path,
                                                           text: str, problem: str) -> None:
    session = paused
    click_on(session, PELVIS)
    session.create_body()
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError) as caught:
        session.load_bodies(path)
    message = str(caught.value)
    assert len(message.splitlines()) == 1 and str(path) in message and problem in message
    assert [b.name for b in session.bodies.bodies] == ["body1"]  # as they were
    with pytest.raises(InputError, match="found a folder"):
        session.load_bodies(tmp_path)
    with pytest.raises(InputError, match="not found"):
        session.load_bodies(tmp_path / "missing.toml")


def test_unnamed_markers_get_the_bodys_names_which_follow_a_rename() -> None:
    bodies = LiveBodies(mm_per_unit=10.0)  # a calibration in cm
    xyz = np.array([[0.0, 0.0, 0.0], [12.0, 0.0, 0.0], [0.0, 8.0, 0.0], [5.0, 5.0, 5.0]])
    frame = Markers3D(["M001", "M002", "Head", "M004"], xyz, np.zeros(4), np.ones((4, 1), bool))
    for name in ("M001", "M002", "Head"):
        bodies.toggle(name)
    body = bodies.create(frame)
    assert body.markers == ("body1_1", "body1_2", "Head")
    assert np.allclose(body.layout[1] - body.layout[0], [120.0, 0.0, 0.0])  # mm
    assert bodies.rename("body1", "drone").markers == ("drone_1", "drone_2", "Head")
    bodies.toggle("M004")
    bodies.toggle("M001")
    bodies.toggle("M777")  # gone from this frame
    with pytest.raises(InputError, match="marker M777 is not seen"):
        bodies.create(frame)


def test_poses_are_solved_live_for_a_body_made_on_the_rig(paused: Session, tmp_path: Path
                                                          ) -> None:
    session = paused
    click_on(session, PELVIS)
    body = session.create_body("pelvis")
    # A second body, of markers nobody wears, is never tracked.
    far = RigidBody("ghost", 7, np.array([[0.0, 0.0, 0.0], [900.0, 0.0, 0.0],
                                          [0.0, 1700.0, 0.0]]))
    path = tmp_path / "bodies.toml"
    write_bodies(path, [body, far])
    session.load_bodies(path)
    # The pelvis is tracked in the frames that see its three markers (the walk hides one
    # now and then): look at frozen frames until one does.
    for _ in range(40):
        session.resume()
        frames_after(session, 8)
        session.pause()  # the frozen frame and its poses
        snap = session.snapshot(images=False, cameras=[])
        poses = snap.bodies
        assert session.bodies.poses_index == snap.index
        assert poses is not None and poses.names == ("pelvis", "ghost")
        assert poses.ids.tolist() == [1, 7] and not poses.tracked[1]
        if poses.tracked[0]:
            break
    else:
        raise AssertionError("the pelvis was never tracked")
    assert poses.markers[0] == 3 and poses.residual[0] < 2.0
    # The pose's position is the pivot: the centroid of the three markers, where they are.
    where = np.array([snap.markers.xyz[snap.markers.names.index(n)] for n in PELVIS])
    assert np.linalg.norm(poses.position[0] - where.mean(axis=0)) < 1.0
    assert np.allclose(np.linalg.norm(poses.quaternion[0]), 1.0)
    assert not np.isfinite(poses.position[1]).any()
