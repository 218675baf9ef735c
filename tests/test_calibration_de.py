"""The original's two-camera calibration by differential evolution (thesis section 4.4)."""

from __future__ import annotations

import numpy as np
import pytest

from openmocap.calibration.camera import Calibration, CameraModel
from openmocap.calibration.check import de_problems
from openmocap.calibration.differential_evolution import (
    PENALTY,
    DECalibrator,
    DEParameters,
    calibrate_two_cameras,
    de_cost,
    rotation_between_deg,
    triangulate_two,
)
from openmocap.calibration.floor import mean_image, static_blobs
from openmocap.calibration.report import Cancelled
from openmocap.errors import InputError
from openmocap.motion.sources import Motion
from openmocap.reconstruction.triangulation import triangulate_pixels
from openmocap.synthetic.rig import look_at
from openmocap.synthetic.scene import build_scene
from openmocap.types import MarkerTable

SIZE = (640, 480)
CENTRE = np.array([(SIZE[0] - 1) / 2, (SIZE[1] - 1) / 2])


def two_cameras(separation_deg: float = 20.0, focal: float = 769.0) -> Calibration:
    """Two identical distortion-free cameras 3.8 m from the volume, ``separation_deg`` apart
    around it, one aimed 200 mm below its centre and one 100 mm above (optical axes that
    do not meet: with meeting axes a shared focal length cannot be recovered from two views)."""
    K = [[focal, 0, CENTRE[0]], [0, focal, CENTRE[1]], [0, 0, 1]]
    target = np.array([0.0, 0.0, 900.0])
    cameras = []
    for i, (azimuth, aim, roll) in enumerate(((-0.5, -200.0, 0.0), (0.5, 100.0, 2.0))):
        a = np.radians(azimuth * separation_deg)
        centre = target + 3800.0 * np.array([np.cos(a), np.sin(a), 0.25])
        rvec, tvec = look_at(centre, target + [0.0, 0.0, aim], roll)
        cameras.append(CameraModel(f"cam{i}", SIZE, K, np.zeros(5), rvec, tvec))
    return Calibration(cameras)


def twelve_markers(seed: int = 0) -> np.ndarray:
    """(12, 3) mm: a 3 x 2 x 2 grid 1.4 x 0.9 x 1.2 m, jittered by up to 120 mm."""
    grid = np.array([[x, y, z] for x in (-700, 0, 700) for y in (-450, 450) for z in (300, 1500)],
                    dtype=np.float64)
    return grid + np.random.default_rng(seed).uniform(-120, 120, grid.shape)


def labelled_pixels(rig: Calibration, markers: np.ndarray, frames: int = 10
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Render the still markers, average the frames, and take the blob nearest each marker's
    true position (what an operator's click names): (12, 2) px per camera."""
    motion = Motion(MarkerTable([f"M{i}" for i in range(len(markers))],
                                np.repeat(markers[None], frames, axis=0), 100.0))
    scene = build_scene(motion, 2, None, 100.0, 0, clutter=False, occlusion=False,
                        calibration=rig)
    assert scene.views.visible[:, 0].all()
    out = []
    for k in range(2):
        blobs = static_blobs(mean_image(scene.render(k, f, np.random.default_rng([k, f]))
                                        for f in range(frames)))
        truth = scene.views.pixels[k, 0]
        out.append(blobs[np.argmin(np.linalg.norm(truth[:, None] - blobs[None], axis=2), axis=1)])
    return out[0], out[1]


def distance_spread(calibration: Calibration, p1: np.ndarray, p2: np.ndarray,
                    truth: np.ndarray) -> float:
    """Max relative deviation of the reconstructed inter-marker distances from the truth,
    after the one common scale factor (the median ratio)."""
    xyz, _, _ = triangulate_pixels(calibration, np.stack([p1, p2]))
    i, j = np.triu_indices(len(truth), 1)
    ratio = np.linalg.norm(xyz[i] - xyz[j], axis=1) / np.linalg.norm(truth[i] - truth[j], axis=1)
    return float(np.abs(ratio / np.median(ratio) - 1).max())


def test_two_cameras_20_degrees_apart_12_markers_distances_within_1_percent():
    rig = two_cameras(20.0)
    assert rotation_between_deg(rig) == pytest.approx(20.0, abs=3.0)
    markers = twelve_markers()
    p1, p2 = labelled_pixels(rig, markers)
    calibration, report = calibrate_two_cameras(p1, p2, (SIZE, SIZE), ("cam0", "cam1"),
                                                DEParameters(translation_range=2000.0))
    assert distance_spread(calibration, p1, p2, markers) <= 0.01
    assert calibration.cameras[0].K[0, 0] == pytest.approx(769.0, rel=0.01)
    np.testing.assert_array_equal(calibration.cameras[0].rvec, 0.0)
    assert rotation_between_deg(calibration) == pytest.approx(rotation_between_deg(rig), abs=0.5)
    assert report.rms_px < 0.1
    assert calibration.metadata["scale"] == "arbitrary"


def test_cost_is_small_at_the_truth_and_penalises_points_behind_a_camera():
    rig = two_cameras(20.0)
    markers = twelve_markers()
    p1, p2 = (c.project(markers) for c in rig.cameras)
    R = rig.cameras[1].R @ rig.cameras[0].R.T
    t = rig.cameras[1].tvec - R @ rig.cameras[0].tvec
    import cv2

    truth = np.concatenate([[769.0], cv2.Rodrigues(R)[0].ravel(), t])
    behind = truth.copy()
    behind[4:] *= -1  # the twisted solution: points come out behind the cameras
    cost = de_cost(np.stack([truth, behind, truth * [1, 1, 1, 1, 5, 5, 5]], axis=1), p1, p2,
                   CENTRE, np.pi)
    assert cost[0] < 1e-6 and cost[2] < 1e-6  # no metric scale: |t| is free
    assert cost[1] >= PENALTY


def test_svd_triangulation_matches_the_reconstruction_module():
    rig = two_cameras(20.0)
    markers = twelve_markers()
    rng = np.random.default_rng(1)
    px = np.stack([c.project(markers) for c in rig.cameras]) + rng.normal(0, 0.2, (2, 12, 2))
    R = rig.cameras[1].R @ rig.cameras[0].R.T
    t = rig.cameras[1].tvec - R @ rig.cameras[0].tvec
    f = 769.0
    ours = triangulate_two(((px[0] - CENTRE) / f)[None], ((px[1] - CENTRE) / f)[None], R[None],
                           t[None])[0]
    theirs, _, _ = triangulate_pixels(rig, px)
    in_world = (ours - rig.cameras[0].tvec) @ rig.cameras[0].R  # camera 1's frame -> world
    np.testing.assert_allclose(in_world, theirs, atol=0.5)


def test_progress_is_reported_and_cancel_stops():
    rig = two_cameras(20.0)
    markers = twelve_markers()
    p1, p2 = (c.project(markers) for c in rig.cameras)
    seen: list[float] = []
    calibrate_two_cameras(p1, p2, (SIZE, SIZE), parameters=DEParameters(generations=20),
                          callback=lambda f: seen.append(f) or False)
    assert len(seen) == 21 and seen == sorted(seen) and seen[-1] == 1.0
    with pytest.raises(Cancelled):
        calibrate_two_cameras(p1, p2, (SIZE, SIZE), parameters=DEParameters(generations=50),
                              callback=lambda f: f > 0.3)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [("individuals", 3, "individuals"), ("mutation", 0.0, "mutation"),
     ("recombination", 1.5, "recombination"), ("max_rotation_deg", 0.0, "maximum rotation"),
     ("min_focal_px", 3000.0, "focal length"), ("translation_range", -1.0, "translation")],
)
def test_parameters_are_checked(field, value, message):
    parameters = DEParameters(**{field: value})
    with pytest.raises(InputError, match=message):
        parameters.check()


def test_too_few_markers_or_unequal_cameras_are_refused():
    p = np.random.default_rng(2).uniform(100, 300, (5, 2))
    with pytest.raises(InputError, match="at least 6 markers"):
        calibrate_two_cameras(p, p, (SIZE, SIZE))
    p = np.random.default_rng(2).uniform(100, 300, (8, 2))
    with pytest.raises(InputError, match="identical cameras"):
        calibrate_two_cameras(p, p, (SIZE, (320, 240)))


def test_calibrator_interface_uses_points_seen_by_both():
    rig = two_cameras(20.0)
    markers = twelve_markers()
    observations = np.stack([c.project(markers) for c in rig.cameras])
    observations[1, 0] = np.nan  # one marker unlabelled in camera 2
    calibrator = DECalibrator(DEParameters(translation_range=2000.0, generations=150))
    calibration = calibrator.calibrate(observations, ["a", "b"], [SIZE, SIZE])
    assert calibration.names == ["a", "b"]
    assert calibrator.report.cameras[0].samples == 11
    assert distance_spread(calibration, observations[0, 1:], observations[1, 1:],
                           markers[1:]) < 0.01


# ---------------------------------------------------------------------------------------------
# The honesty check: what the labelled markers cannot determine


def _problems(p1: np.ndarray, p2: np.ndarray, parameters: DEParameters) -> list[str]:
    calibration, report = calibrate_two_cameras(p1, p2, (SIZE, SIZE), ("cam0", "cam1"),
                                                parameters)
    return de_problems(calibration, report, p1, p2, parameters, max_residual_px=2.0)


def test_a_good_calibration_has_no_problems_and_a_determined_focal_length():
    p1, p2 = (c.project(twelve_markers(3)) for c in two_cameras(25.0).cameras)
    parameters = DEParameters(translation_range=2000.0, generations=150)
    calibration, report = calibrate_two_cameras(p1, p2, (SIZE, SIZE), ("cam0", "cam1"),
                                                parameters)
    assert de_problems(calibration, report, p1, p2, parameters, 2.0) == []
    assert 0 < report.focal_std_px < 0.1 * calibration.cameras[0].K[0, 0]
    assert np.linalg.norm(calibration.cameras[1].rvec) <= np.pi


def test_a_focal_length_at_its_search_bound_is_unusable():
    p1, p2 = (c.project(twelve_markers()) for c in two_cameras(20.0).cameras)
    problems = _problems(p1, p2, DEParameters(translation_range=2000.0, generations=150,
                                              max_focal_px=650.0))  # the lens has 769 px
    assert problems and "search bound (--max-focal 650 px)" in problems[0]


def test_six_markers_check_nothing():
    p1, p2 = (c.project(twelve_markers()[:6]) for c in two_cameras(20.0).cameras)
    problems = _problems(p1, p2, DEParameters(translation_range=2000.0, generations=100))
    assert any("fit any calibration exactly" in p for p in problems)


def test_a_model_that_does_not_fit_its_markers_is_unusable():
    rig = two_cameras(20.0)
    markers = twelve_markers()
    p1, p2 = (c.project(markers) for c in rig.cameras)
    p2 = p2 + np.random.default_rng(4).normal(0, 3.0, p2.shape)  # labels 3 px off
    problems = _problems(p1, p2, DEParameters(translation_range=2000.0, generations=150))
    assert problems and any("reproject" in p or "determine" in p for p in problems)
