"""3D feedback to the per-camera trackers (tracking.labelled.Feedback3D): a label that one
camera alone still follows is found again in the others."""

from __future__ import annotations

import numpy as np
import pytest

from openmocap.calibration.camera import Calibration
from openmocap.reconstruction.triangulation import CameraArrays, project_points
from openmocap.synthetic.rig import make_rig
from openmocap.tracking.alpha_beta import AlphaBetaTracker
from openmocap.tracking.labelled import Feedback3D, LabelTracking
from openmocap.types import CameraView, Markers3D, POIs

NAMES = ["a", "b", "c", "d", "e"]
MARKERS = np.array([[0.0, 0.0, 1000.0], [300.0, 0.0, 1100.0], [-250.0, 200.0, 900.0],
                    [100.0, -300.0, 1300.0], [-100.0, -150.0, 700.0]])


@pytest.fixture(scope="module")
def rig() -> Calibration:
    return make_rig(4, MARKERS[None], seed=2)


def _frame(rig: Calibration, drop: dict[int, list[int]]):
    """Views of MARKERS (POIs in every camera but the ``drop`` ones: camera -> markers), each
    camera's labels started on them; marker 0 measured in camera 0 only."""
    pixels = project_points(rig, MARKERS)  # (C, 5, 2)
    tracking, views = [], []
    for c, camera in enumerate(rig.cameras):
        keep = [m for m in range(len(MARKERS)) if m not in drop.get(c, [])]
        clicks = {NAMES[m]: tuple(pixels[c, m]) for m in keep if m != 0 or c == 0}
        labels = LabelTracking(AlphaBetaTracker(image_size=camera.size), NAMES, clicks, 2.0, 0.01)
        pois = POIs(pixels[c, keep], np.full(len(keep), 12))
        views.append(CameraView(camera.name, 0, 0.0, pois, labels.step(pois)))
        tracking.append(labels)
    markers = Markers3D(list(NAMES), MARKERS.copy(), np.zeros(5), np.ones((5, 4), bool))
    markers.xyz[0] = np.nan
    markers.cameras[0] = False
    return Feedback3D(CameraArrays.of(rig), tracking, 4.0, 0.01), views, markers, pixels


def test_a_label_seen_by_one_camera_is_found_in_the_others(rig):
    feedback, views, markers, pixels = _frame(rig, {})
    assert views[0].tracked.measured[0] and not any(v.tracked.measured[0] for v in views[1:])
    gained = feedback.after(views, markers)
    assert gained.tolist() == [True, False, False, False, False]
    for c, view in enumerate(views):
        assert view.tracked.measured[0]
        np.testing.assert_allclose(view.tracked.xy[0], pixels[c, 0], atol=1e-9)
    np.testing.assert_allclose(feedback.trackers[2].position[0], pixels[2, 0], atol=1e-9)


def test_no_third_camera_to_confirm_it_no_label(rig):
    # Marker 0 only in cameras 0 and 1: a two-view match nothing confirms is not trusted.
    feedback, views, markers, _ = _frame(rig, {2: [0], 3: [0]})
    gained = feedback.after(views, markers)
    assert not gained.any()
    assert [bool(v.tracked.measured[0]) for v in views] == [True, False, False, False]
