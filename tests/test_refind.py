"""Looking again: a named marker's gaps measured from the POIs the cameras still had."""

from __future__ import annotations

import numpy as np

from openmocap.motion.sources import default_motion
from openmocap.reconstruction.refind import refind
from openmocap.reconstruction.triangulation import project_points
from openmocap.synthetic.rig import make_rig


def _take(n_frames: int = 120):
    walk = default_motion()
    xyz = walk.xyz[:n_frames]
    rig = make_rig(4, xyz, seed=0)
    pois = []
    for f in range(n_frames):
        seen = np.isfinite(xyz[f]).all(axis=1)
        px = project_points(rig, xyz[f, seen])  # (C, m, 2)
        pois.append([px[c] for c in range(len(rig))])
    return walk.names, xyz, rig, pois


def _blank(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.full(xyz.shape[:2], np.nan), np.zeros(xyz.shape[:2] + (4,), bool)


def test_a_gap_is_measured_again_where_the_cameras_saw_the_marker() -> None:
    names, truth, rig, pois = _take()
    k = names.index("LeftKnee")
    xyz = truth.copy()
    xyz[40:70, k] = np.nan  # the tracker lost it; every camera still has its POI
    residual, seen_by = _blank(xyz)
    columns = np.arange(len(names))
    found = refind(xyz, residual, seen_by, columns, pois, rig, gate=15.0, max_residual_px=2.0)
    assert found == 30
    np.testing.assert_allclose(xyz[40:70, k], truth[40:70, k], atol=1e-6)
    assert (residual[40:70, k] < 1e-3).all() and seen_by[40:70, k].sum(axis=1).min() >= 2


def test_nothing_is_made_up_where_no_camera_saw_it() -> None:
    names, truth, rig, pois = _take()
    k = names.index("LeftKnee")
    xyz = truth.copy()
    xyz[40:70, k] = np.nan
    hidden = [list(cams) for cams in pois]
    for f in range(50, 60):  # the knee's POIs gone from every camera in the middle
        px = project_points(rig, truth[f, [k]])
        for c in range(len(rig)):
            d = np.linalg.norm(hidden[f][c] - px[c], axis=1)
            hidden[f][c] = hidden[f][c][d > 1e-6]
    residual, seen_by = _blank(xyz)
    refind(xyz, residual, seen_by, np.arange(len(names)), hidden, rig, gate=15.0,
           max_residual_px=2.0)
    assert np.isnan(xyz[50:60, k]).all()  # followed in from both sides, never across
    np.testing.assert_allclose(xyz[40:50, k], truth[40:50, k], atol=1e-6)
    np.testing.assert_allclose(xyz[60:70, k], truth[60:70, k], atol=1e-6)


def test_a_marker_never_takes_a_poi_another_marker_holds() -> None:
    """Two markers merged into one blob: the one the tracker kept holds the POI, the lost
    one is not written on top of it."""
    names, truth, rig, pois = _take()
    k, other = names.index("LeftKnee"), names.index("RightKnee")
    xyz = truth.copy()
    xyz[40:70, other] = truth[40:70, k] + 0.1  # the other knee's track at the knee's place
    xyz[40:70, k] = np.nan
    residual, seen_by = _blank(xyz)
    refind(xyz, residual, seen_by, np.arange(len(names)), pois, rig, gate=15.0,
           max_residual_px=2.0)
    assert np.isnan(xyz[40:70, k]).all()
