"""The 3D tracker forgets: started part-way through a take (a time chunk, told its first
frame), it reaches the whole take's state to the last bit once it has tracked for what it
remembers, lost and re-found markers included."""

from __future__ import annotations

import numpy as np
import pytest

from openmocap.errors import InputError
from openmocap.reconstruction.correspondence import Points3D
from openmocap.settings import Settings, TracksSettings
from openmocap.tracking.tracks3d import Tracks3D

DT = 0.01
SETTINGS = TracksSettings(coast_s=0.1, rigid_window_s=0.5)  # blocks of 50 frames
HIDDEN = 4  # the marker occluded for a while


def walk(n_frames: int, hidden: range, seed: int = 0) -> list[np.ndarray]:
    """Per frame (k, 3) mm: five markers on a body that moves and turns, each measured
    with 0.3 mm noise, marker ``HIDDEN`` missing in the frames ``hidden``."""
    rng = np.random.default_rng(seed)
    local = np.array([[0, 0, 0], [150, 0, 0], [0, 120, 0], [0, 0, 180], [90, 80, 60.0]])
    out = []
    for f in range(n_frames):
        a = 0.4 * np.sin(2 * np.pi * f * DT / 3.0)
        turn = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        xyz = local @ turn.T + [1000.0 * f * DT, 0, 1000] + rng.normal(0, 0.3, local.shape)
        out.append(np.delete(xyz, HIDDEN, axis=0) if f in hidden else xyz)
    return out


def step(tracks: Tracks3D, xyz: np.ndarray) -> dict[str, int]:
    """One frame (every point seen by 4 cameras): column name -> row of ``xyz`` written."""
    tracks.predict()
    pois = np.tile(np.arange(4), (len(xyz), 1))
    frame = tracks.step(Points3D(xyz, np.zeros(len(xyz)), pois, np.full(len(xyz), -1)))
    return {tracks.columns[c]: k for k, c in enumerate(frame.column.tolist()) if c >= 0}


def table(tracks: Tracks3D, xyz: np.ndarray) -> tuple[np.ndarray, ...]:
    """The rigid-partner table of the tracks measured this frame, in the order of their
    points ``xyz``: (rigid, mean, spread), each (k, k)."""
    seen = np.flatnonzero(tracks.age == 0)
    order = [seen[np.flatnonzero((tracks.x[seen] == p).all(axis=1))[0]] for p in xyz]
    return tuple(a[np.ix_(order, order)] for a in tracks.rigidity())


def velocity(tracks: Tracks3D, xyz: np.ndarray) -> np.ndarray:
    """(k, 3) the velocities of the tracks measured this frame, in the order of ``xyz``."""
    seen = np.flatnonzero(tracks.age == 0)
    return np.stack([tracks.v[seen[np.flatnonzero((tracks.x[seen] == p).all(axis=1))[0]]]
                     for p in xyz])


def test_a_tracker_started_late_reaches_the_whole_takes_state() -> None:
    frames = walk(300, hidden=range(120, 170))  # the marker dies at ~131, is re-found
    whole = Tracks3D(DT, SETTINGS)
    start = 73  # not on a block boundary
    late = Tracks3D(DT, SETTINGS, first_frame=start)
    misaligned = Tracks3D(DT, SETTINGS)  # started at the same frame, not told so
    names: dict[str, str] = {}
    differs = False
    for f, xyz in enumerate(frames):
        written = step(whole, xyz)
        if f < start:
            continue
        mine, other = step(late, xyz), step(misaligned, xyz)
        if f < start + 2 * late.window:  # it remembers two blocks
            continue
        by_point = {k: name for name, k in written.items()}
        for name, k in mine.items():  # the same points, under names that map one to one
            assert names.setdefault(name, by_point[k]) == by_point[k], f
        assert len(mine) == len(written), f
        for a, b in zip(table(late, xyz), table(whole, xyz), strict=True):
            np.testing.assert_array_equal(a, b, err_msg=f"frame {f}")
        if f >= start + 2 * late.window + 25:  # a velocity's start dies out in ~25 frames
            np.testing.assert_array_equal(velocity(late, xyz), velocity(whole, xyz),
                                          err_msg=f"frame {f}")
        if len(other) == len(written):
            spread = table(misaligned, xyz)[2]
            differs |= not np.array_equal(spread, table(whole, xyz)[2], equal_nan=True)
    assert len(names) == 5
    assert differs, "blocks counted from the chunk's own first frame should not agree"


def test_a_refound_marker_keeps_the_partner_statistics_of_the_blocks_kept() -> None:
    """Re-found within the window, a marker is rigid with its partners at once (the lost
    track's frames carry over); re-found later, it must be seen with them again."""
    for hidden, carried in ((range(110, 135), True), (range(110, 300), False)):
        frames = walk(hidden.stop + 20, hidden)
        tracks = Tracks3D(DT, SETTINGS)
        for xyz in frames[: hidden.stop]:
            step(tracks, xyz)
        for xyz in frames[hidden.stop:]:
            written = step(tracks, xyz)
            if "M005" in written:  # its name back
                break
        else:
            raise AssertionError(f"the marker hidden for {len(hidden)} frames got no name back")
        assert tracks.columns == ["M001", "M002", "M003", "M004", "M005"]
        row = int(np.flatnonzero(np.asarray(tracks.column) == 4)[0])
        partners = int(tracks.rigidity()[0][row].sum())
        count = (tracks.n_pair[:, row].sum(axis=0)).max()
        assert (partners == 4) == carried, (len(hidden), partners, count)
        assert (count > SETTINGS.rigid_frames) == carried, (len(hidden), count)


def test_the_window_is_at_least_a_coasting_tracks_life() -> None:
    settings = Settings()
    with pytest.raises(InputError, match="rigid_window_s"):
        settings.update({"tracks": {"rigid_window_s": 0.2}}, "test")  # coast_s is 0.5
    # Never fewer frames than rigid_frames, whatever the rate.
    assert Tracks3D(DT, TracksSettings(coast_s=0.1, rigid_window_s=0.1)).window == 25
    assert Tracks3D(1 / 30, TracksSettings()).window == 60
