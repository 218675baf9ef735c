"""The 3D tracker: births, coasting, global gated assignment, identities kept and taken back."""

from __future__ import annotations

import numpy as np
import pytest

from openmocap.motion.sources import default_motion
from openmocap.reconstruction.correspondence import Points3D
from openmocap.settings import TracksSettings
from openmocap.tracking.assignment import gated_assignment
from openmocap.tracking.tracks3d import Tracks3D

DT = 0.01


def points(xyz: np.ndarray, cameras: int | np.ndarray = 4) -> Points3D:
    """Points seen by ``cameras`` of 4 cameras each."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    n = np.broadcast_to(np.asarray(cameras), (len(xyz),))
    pois = np.full((len(xyz), 4), -1, np.int64)
    for k, count in enumerate(n.tolist()):
        pois[k, :count] = k
    return Points3D(xyz, np.zeros(len(xyz)), pois, np.full(len(xyz), -1, np.int64))


def step(tracks: Tracks3D, xyz: np.ndarray, cameras: int | np.ndarray = 4) -> dict[str, int]:
    """One frame; returns column name -> row of ``xyz`` written there."""
    tracks.predict()
    p = points(xyz, cameras)
    frame = tracks.step(p)
    return {tracks.columns[c]: k for k, c in enumerate(frame.column.tolist()) if c >= 0}


def segment(n_frames: int, start: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """(n_frames, 3) positions moving at ``velocity`` mm/s."""
    return start + velocity * DT * np.arange(n_frames)[:, None]


def test_gated_assignment_is_global() -> None:
    # Row 0 is nearest column 0, but taking it would leave row 1 with nothing.
    rows, cols = gated_assignment([0, 0, 1], [0, 1, 0], [1.0, 2.0, 1.5], 10.0, 2, 2)
    assert sorted(zip(rows.tolist(), cols.tolist(), strict=True)) == [(0, 1), (1, 0)]
    # A pair costlier than leaving the row unmatched is never taken.
    rows, _ = gated_assignment([0], [0], [5.0], 4.0, 1, 1)
    assert len(rows) == 0


def test_birth_needs_evidence_by_cameras() -> None:
    tracks = Tracks3D(DT, TracksSettings(birth_evidence=5))
    a, b = np.array([0.0, 0, 1000]), np.array([500.0, 0, 1000])
    assert step(tracks, [a, b], cameras=[4, 2]) == {}  # no column on a first frame
    assert step(tracks, [a, b], cameras=[4, 2]) == {}
    assert step(tracks, [a, b], cameras=[4, 2]) == {"M001": 0}  # four cameras: third frame
    assert step(tracks, [a, b], cameras=[4, 2]) == {"M001": 0}
    assert step(tracks, [a, b], cameras=[4, 2]) == {"M001": 0, "M002": 1}  # two: fifth


def test_a_marker_glimpsed_for_two_frames_never_becomes_a_column() -> None:
    tracks = Tracks3D(DT)
    rng = np.random.default_rng(1)
    for _ in range(10):  # a blob seen by every camera for two frames, somewhere new each time
        p = rng.uniform(-2000, 2000, 3)
        step(tracks, [p], cameras=4)
        step(tracks, [p + 1.0], cameras=4)
        step(tracks, np.empty((0, 3)))
    assert tracks.columns == []


def test_a_two_camera_flicker_never_becomes_a_marker() -> None:
    tracks = Tracks3D(DT)
    rng = np.random.default_rng(0)
    for _ in range(20):  # a chance match somewhere new every frame
        step(tracks, rng.uniform(-2000, 2000, (1, 3)), cameras=2)
    assert tracks.columns == []


def test_crossing_markers_keep_their_identities() -> None:
    tracks = Tracks3D(DT)
    a = segment(60, np.array([-300.0, 0, 1000]), np.array([1000.0, 0, 0]))
    b = segment(60, np.array([300.0, 12, 1000]), np.array([-1000.0, 0, 0]))  # 12 mm apart
    for f in range(60):
        seen = step(tracks, [a[f], b[f]])
    assert seen == {"M001": 0, "M002": 1}


def test_coasting_through_a_short_occlusion_keeps_the_name() -> None:
    # Alone (no partners): predicted at constant velocity, then held, in a widening gate.
    tracks = Tracks3D(DT)
    path = segment(100, np.array([0.0, 0, 1000]), np.array([250.0, 100, 0]))
    other = np.array([-800.0, 0, 900])
    for f in range(100):
        hidden = 30 <= f < 70  # 0.4 s
        seen = step(tracks, [other] if hidden else [other, path[f]])
    assert seen == {"M001": 0, "M002": 1} and len(tracks.columns) == 2


def test_partners_carry_a_hidden_marker_through_an_occlusion() -> None:
    # On a moving, turning segment: its partners say where it is all the while.
    tracks = Tracks3D(DT)
    body = rigid_body(160, seed=2)
    for f in range(160):
        hidden = 80 <= f < 125  # 0.45 s
        seen = step(tracks, body[f, :4] if hidden else body[f])
        if 80 <= f < 125:
            row = tracks._rows(np.array([tracks._owner[4]]))[0]
            assert np.linalg.norm(tracks.predict()[0][row] - body[f + 1, 4]) < 10.0
    assert seen == {"M001": 0, "M002": 1, "M003": 2, "M004": 3, "M005": 4}


def test_a_track_dies_after_coasting_too_long() -> None:
    settings = TracksSettings()
    tracks = Tracks3D(DT, settings)
    for _ in range(3):
        step(tracks, [[0.0, 0, 1000]])
    for _ in range(round(settings.coast_s / DT) + 2):
        step(tracks, np.empty((0, 3)))
    assert len(tracks.id) == 0
    for _ in range(3):
        seen = step(tracks, [[0.0, 0, 1000]])
    assert seen == {"M002": 0}  # no partners: a new marker


def test_a_lone_marker_back_near_where_it_was_going_keeps_its_name() -> None:
    # No partners, hidden for longer than hold_s: it comes back where its velocity takes it
    # (the held prediction has fallen behind), seen by two cameras only.
    tracks = Tracks3D(DT)
    path = segment(80, np.array([0.0, 0, 1000]), np.array([1500.0, 0, 0]))
    other = np.array([-800.0, 0, 900])
    for f in range(80):
        hidden = 30 <= f < 45  # 0.15 s
        seen = step(tracks, [other] if hidden else [other, path[f]],
                    cameras=[4] if hidden else [4, 2])
    assert seen == {"M001": 0, "M002": 1} and len(tracks.columns) == 2


def rigid_body(n_frames: int, seed: int = 0) -> np.ndarray:
    """(n_frames, 5, 3): five markers on one rigid segment that moves and turns."""
    rng = np.random.default_rng(seed)
    local = rng.uniform(-120, 120, (5, 3))
    out = np.empty((n_frames, 5, 3))
    for f in range(n_frames):
        angle = 0.8 * np.sin(2 * np.pi * 0.7 * f * DT)
        c, s = np.cos(angle), np.sin(angle)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        out[f] = local @ R.T + np.array([600.0 * f * DT, 0, 1000])
    return out


def test_a_marker_back_after_a_long_occlusion_takes_its_name_back() -> None:
    tracks = Tracks3D(DT)
    body = rigid_body(200)
    for f in range(200):
        hidden = 60 <= f < 150  # 0.9 s: the track dies, its name waits
        rows = [0, 1, 2, 3] if hidden else [0, 1, 2, 3, 4]
        seen = step(tracks, body[f, rows])
    assert seen == {"M001": 0, "M002": 1, "M003": 2, "M004": 3, "M005": 4}
    assert len(tracks.columns) == 5  # no column for the few frames it took to be sure


def test_a_lost_marker_does_not_take_a_neighbours_point() -> None:
    # Marker 4 is hidden; marker 5 (not on the segment) appears where 4 would be predicted.
    tracks = Tracks3D(DT)
    body = rigid_body(120, seed=1)
    for f in range(120):
        if f < 60:
            seen = step(tracks, body[f])
        else:
            intruder = body[f, 4] + np.array([18.0, -10.0, 8.0])  # 22 mm off marker 4
            seen = step(tracks, np.vstack([body[f, :4], intruder]))
    assert "M005" not in seen  # its partners say the intruder is not marker 4


def test_a_merged_blob_is_not_taken_for_the_marker() -> None:
    tracks = Tracks3D(DT)
    p = np.array([[0.0, 0, 1000]])
    usual = np.array([[10.0, 11.0, 9.0, 10.0]])
    for _ in range(5):
        tracks.predict()
        frame = tracks.step(points(p), usual)
    assert frame.column.tolist() == [0]
    tracks.predict()
    frame = tracks.step(points(p), usual * np.array([[1.0, 2.5, 1.0, 1.0]]))
    assert frame.column.tolist() != [0]


def test_labels_name_tracks_and_columns_are_reserved() -> None:
    tracks = Tracks3D(DT)
    tracks.reserve(["Head", "Wrist"])
    p = points([[0.0, 0, 1700], [300.0, 0, 1000], [-300.0, 0, 1000]])
    for _ in range(2):  # not yet confirmed: no columns
        tracks.predict()
        assert (tracks.step(p).column < 0).all()
    tracks.predict()
    ids = tracks.associate(p)
    tracks.label(ids[[1]], ["Wrist"])  # a label clicked on the second point's POI
    frame = tracks.commit(p, ids)
    names = [tracks.columns[c] for c in frame.column.tolist()]
    assert tracks.columns[:2] == ["Head", "Wrist"]
    assert names == ["M001", "Wrist", "M002"]  # the others in order of appearance


def test_live_columns_are_given_again_once_their_marker_is_given_up() -> None:
    """Live (``recycle``), a reflection that comes and goes for an hour must not make a new
    column each time (the live file grew a column a few frames, without bound); offline it
    does, for the naming pass to join."""
    settings = TracksSettings(forget_s=0.5)
    made = {}
    for recycle in (False, True):
        tracks = Tracks3D(DT, settings)
        tracks.recycle = recycle
        for k in range(6):  # seen 0.2 s, gone 1 s: dead and forgotten, then somewhere new
            for _ in range(20):
                step(tracks, [[100.0 * k, 0, 1000]])
            for _ in range(100):
                step(tracks, np.empty((0, 3)))
        made[recycle] = list(tracks.columns)
    assert made[False] == [f"M{k:03d}" for k in range(1, 7)]
    assert made[True] == ["M001"]


def test_frames_a_live_pipeline_skipped_are_coasted_through() -> None:
    # The packaged walk, every third frame skipped (a pipeline that fell behind): about as
    # many columns as with every frame (34; without skip() 65, a new track each time a fast
    # limb's prediction of the wrong time misses), and a marker that appears meanwhile is
    # born although never seen three frames running.
    xyz = default_motion().xyz
    rng = np.random.default_rng(0)

    def columns(skipping: bool) -> int:
        tracks = Tracks3D(DT)
        for f in range(len(xyz)):
            if skipping and f % 3 == 2:
                tracks.skip(1)
                continue
            seen = xyz[f][np.isfinite(xyz[f]).all(axis=1)]
            step(tracks, seen + rng.normal(0.0, 0.3, seen.shape))
        return len(tracks.columns)

    every = columns(False)
    assert columns(True) <= every + 5
    tracks = Tracks3D(DT)
    late = segment(60, np.array([-600.0, -600, 800]), np.array([0.0, 800, 0]))
    for f in range(60):
        if f % 3 == 2:
            tracks.skip(1)
            continue
        seen = step(tracks, [[0.0, 0, 1000]] + ([late[f]] if f >= 20 else []))
    assert seen == {"M001": 0, "M002": 1}


def test_a_long_skip_gives_every_track_up() -> None:
    tracks = Tracks3D(DT)
    for f in range(10):
        step(tracks, [[f * 5.0, 0, 1000], [0, 300, 1000]])
    tracks.skip(round(TracksSettings().coast_s / DT) + 1)
    assert len(tracks.id) == 0 and len(tracks.lost) == 0  # no partners: nothing kept


def test_a_live_tracker_forgets_old_continuations(monkeypatch: pytest.MonkeyPatch) -> None:
    # Live (recycle on), a marker hidden and taken back again and again (15 times): what the
    # tracker keeps of each continuation is forgotten after forget_s, so a long capture's
    # memory stays flat; its name still comes back every time.
    import openmocap.tracking.tracks3d as module

    monkeypatch.setattr(module, "ALIASES_KEPT", 3)  # look early
    tracks = Tracks3D(DT, TracksSettings(forget_s=2.0))
    tracks.recycle = True
    body = rigid_body(3000)
    for f in range(3000):
        hidden = 60 <= f % 200 < 120  # 0.6 s out of every 2 s: the track dies each time
        seen = step(tracks, body[f, :4] if hidden else body[f])
    assert seen == {"M001": 0, "M002": 1, "M003": 2, "M004": 3, "M005": 4}
    assert 1 <= len(tracks._alias) <= 3 + 2  # those of the last forget_s, at most


def test_a_live_glimpse_leaves_its_column_free_at_once() -> None:
    # Live, an unnamed track seen for 0.7 s (a ghost, a glimpse of a merged blob; long
    # enough to have rigid partners) keeps no lost record: the next new track takes its
    # column at once, not forget_s later.
    tracks = Tracks3D(DT)
    tracks.recycle = True
    for k in range(4):  # seen 0.7 s, gone 0.6 s (dead), then somewhere new
        for _ in range(70):
            step(tracks, [[300.0 * k, 0, 1000], [0, 800, 1000], [0, 800, 1100]])
        for _ in range(60):
            step(tracks, [[0, 800, 1000], [0, 800, 1100]])
    assert len(tracks.columns) == 3  # the two steady markers, and one for the glimpses
