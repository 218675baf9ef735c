"""Wand calibration: finding the wand, the bundle adjustment, and the issue's accuracy targets.

The accuracy tests share one cold-start calibration of the 6-camera walking
rig from a 20 s wand take rendered and detected in memory (no PNGs), plus an
L-frame take, as the issue's "Done when" describes.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize._numdiff import approx_derivative

from openmocap.calibration.bundle import (
    N_PARAMS,
    WandCalibrator,
    WandOptions,
    _Problem,
    _project,
    _Reduced,
    calibrate_wand,
    rodrigues,
    rotated_point_jacobian,
    wand_lengths,
)
from openmocap.calibration.floor import locate_floor, mean_image, static_blobs, transform
from openmocap.calibration.io import save_calibration
from openmocap.calibration.report import Cancelled, compare_to_truth
from openmocap.calibration.wand import (
    MIDDLE_FRACTION,
    WandSamples,
    check_wand_samples,
    find_wand,
    pad_pois,
    wand_samples_from_pois,
)
from openmocap.errors import InputError
from openmocap.synthetic.scene import Scene
from openmocap.synthetic.wand import lframe_scene, walking_rig, wand_scene
from openmocap.tracking.threshold import ThresholdDetector


def detect_scene(scene: Scene) -> list[list[np.ndarray]]:
    """Every camera's POIs in every frame of a scene rendered in memory."""
    return scene.detect(ThresholdDetector())


def still_blobs(scene: Scene) -> list[np.ndarray]:
    return [static_blobs(mean_image(scene.render(k, f, np.random.default_rng([7, k, f]))
                                    for f in range(scene.n_frames)))
            for k in range(len(scene.calibration))]


# ---------------------------------------------------------------------------------------------
# Finding the wand


def _wand_pixels(a: np.ndarray, b: np.ndarray, fraction: float = MIDDLE_FRACTION) -> np.ndarray:
    return np.array([a, a + fraction * (b - a), b])


def test_find_wand_orders_the_markers_and_ignores_a_stray_blob():
    a, b = np.array([100.0, 100.0]), np.array([300.0, 180.0])
    wand = _wand_pixels(a, b)
    frames = [wand[[2, 0, 1]], np.vstack([wand[[1, 2, 0]], [[400.0, 50.0]]])]
    found, fraction = find_wand(pad_pois(frames))
    np.testing.assert_allclose(found[0], wand)
    np.testing.assert_allclose(found[1], wand)
    np.testing.assert_allclose(fraction, MIDDLE_FRACTION)


def test_find_wand_refuses_other_spacings_bends_and_ambiguity():
    a, b = np.array([100.0, 100.0]), np.array([300.0, 180.0])
    half = _wand_pixels(a, b, 0.5)  # a 0:250:500 wand
    bent = _wand_pixels(a, b) + [[0, 0], [0, 15], [0, 0]]
    two = np.vstack([_wand_pixels(a, b), _wand_pixels(a + [0, 200], b + [0, 200])])
    found, fraction = find_wand(pad_pois([half, bent, two, half[:2]]))
    assert np.isnan(found).all()
    assert fraction[0] == pytest.approx(0.5)


def test_wand_found_in_rendered_frames_where_visible():
    rig = walking_rig(3, 0)
    scene = wand_scene(rig, 2.0)
    samples = wand_samples_from_pois(detect_scene(scene), rig.names,
                                     [c.size for c in rig.cameras])
    visible = scene.views.visible.all(axis=2)
    found = samples.found
    assert (found & visible).sum() >= 0.97 * visible.sum()
    error = np.linalg.norm(samples.pixels - scene.views.pixels, axis=3)[found & visible]
    assert np.median(error) < 0.1
    np.testing.assert_allclose(samples.ratios, MIDDLE_FRACTION, atol=0.03)


def _samples(counts: list[int], ratio: float = MIDDLE_FRACTION) -> WandSamples:
    n = 100
    pixels = np.full((len(counts), n, 3, 2), np.nan)
    for c, k in enumerate(counts):
        pixels[c, :k] = _wand_pixels(np.array([10.0, 10.0]), np.array([90.0, 50.0]))
    return WandSamples([f"cam{c}" for c in range(len(counts))], [(640, 480)] * len(counts),
                       pixels, np.arange(n), np.full(len(counts), ratio))


def test_check_wand_samples_names_the_problem():
    check_wand_samples(_samples([100, 80, 50]), "take")
    with pytest.raises(InputError, match="camera cam1: never sees the wand"):
        check_wand_samples(_samples([100, 0, 50]), "take")
    with pytest.raises(InputError, match="camera cam2: sees the wand in only 5 of 100"):
        check_wand_samples(_samples([100, 80, 5]), "take")
    with pytest.raises(InputError, match="fewer than 2 cameras saw the wand"):
        check_wand_samples(_samples([100, 3, 0]), "take")
    with pytest.raises(InputError, match="at least 2 cameras"):
        check_wand_samples(_samples([100]), "take")
    with pytest.raises(InputError, match="middle marker sits at 0.50"):
        check_wand_samples(_samples([0, 0, 0], ratio=0.5), "take")


# ---------------------------------------------------------------------------------------------
# The maths


def _small_problem(seed: int = 0):
    rng = np.random.default_rng(seed)
    rig = walking_rig(3, 0)
    C, S = 3, 6
    params = np.zeros((C, N_PARAMS))
    for c, cam in enumerate(rig.cameras):
        params[c, :3], params[c, 3:6] = cam.rvec, cam.tvec
        params[c, 6:9] = cam.K[0, 0], cam.K[0, 2], cam.K[1, 2]
        params[c, 9:11] = cam.dist[:2]
    start = rng.normal([175, 200, 900], 300, (S, 3))
    direction = rng.normal(0, 1, (S, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    wand = np.stack([start, start + 500 * direction], axis=1)
    X = np.einsum("kw,swi->ski", np.array([[1, 0], [0.64, 0.36], [0, 1]]), wand).reshape(-1, 3)
    cam = np.repeat(np.arange(C), S * 3)
    pixels = _project(params, cam, np.tile(X, (C, 1))).reshape(C, S, 3, 2)
    pixels += rng.normal(0, 0.3, pixels.shape)
    return params, wand, pixels


def test_rotation_derivative_matches_finite_differences():
    rng = np.random.default_rng(1)
    r, v = rng.normal(0, 1, (4, 3)), rng.normal(0, 100, (4, 3))
    analytic = rotated_point_jacobian(r, rodrigues(r), v)
    for k in range(4):
        numeric = approx_derivative(lambda x, k=k: rodrigues(x[None])[0] @ v[k], r[k])
        np.testing.assert_allclose(analytic[k], numeric, atol=1e-5)


def test_joint_jacobian_is_the_derivative_and_its_pattern_covers_it():
    params, wand, pixels = _small_problem()
    use = np.ones(pixels.shape[:2], bool)
    use[2, 0] = False
    cam, sample = np.nonzero(use)
    obs = (pixels[cam, sample].reshape(-1, 2), np.repeat(cam, 3), np.repeat(sample, 3),
           np.tile(np.arange(3), len(cam)))
    free = np.ones(params.shape, bool)
    free[0, :6] = False
    problem = _Problem(*obs, wand.shape[0], free, params, MIDDLE_FRACTION, 500.0, 10.0)
    x = problem.x0(params, wand)
    numeric = approx_derivative(problem.residuals, x, method="3-point")
    analytic = problem.jacobian(x).toarray()
    np.testing.assert_allclose(analytic, numeric, atol=1e-5 * np.abs(numeric).max())
    assert not ((problem.pattern.toarray() == 0) & (numeric != 0)).any()


def test_reduced_jacobian_is_the_derivative_at_an_exact_fit():
    params, wand, pixels = _small_problem()
    rng = np.random.default_rng(2)
    C, S = pixels.shape[:2]
    X = np.einsum("kw,swi->ski", np.array([[1, 0], [0.64, 0.36], [0, 1]]), wand).reshape(-1, 3)
    exact = _project(params, np.repeat(np.arange(C), S * 3), np.tile(X, (C, 1))).reshape(
        pixels.shape)
    use = rng.random((C, S)) < 0.9
    use[:, :2] = True
    free = np.ones(params.shape, bool)
    free[0, :6] = False
    problem = _Reduced(exact, use, free, params, wand, MIDDLE_FRACTION, 500.0, 10.0)
    x = problem.x0()
    numeric = approx_derivative(problem.residuals, x, method="3-point")
    np.testing.assert_allclose(problem.jacobian(x), numeric, atol=1e-4 * np.abs(numeric).max())


def test_joint_finite_difference_solver_agrees_with_the_reduced_solver():
    """The sparse joint problem with ``jac_sparsity`` (finite differences) and the reduced
    problem reach the same calibration on a small take."""
    rig = walking_rig(3, 0)
    scene = wand_scene(rig, 3.0, clutter=False)
    samples = WandSamples(rig.names, [c.size for c in rig.cameras], scene.views.pixels.copy(),
                          np.arange(scene.n_frames), np.full(3, MIDDLE_FRACTION))
    samples.pixels[~scene.views.visible] = np.nan
    samples.pixels += np.random.default_rng(3).normal(0, 0.05, samples.pixels.shape)
    samples.pixels[~samples.found] = np.nan
    focal = [c.K[0, 0] * 1.05 for c in rig.cameras]
    results = []
    for solver, jacobian in (("reduced", "analytic"), ("joint", "2-point")):
        options = WandOptions(initial_focal=focal, max_samples=120, solver=solver,
                              jacobian=jacobian, passes=1)
        results.append(calibrate_wand(samples, options)[0])
    a, b = (compare_to_truth(r, rig) for r in results)
    assert a.centre_mm.max() < 3.0
    assert abs(a.centre_mm - b.centre_mm).max() < 1.0
    np.testing.assert_allclose([c.K[0, 0] for c in results[0].cameras],
                               [c.K[0, 0] for c in results[1].cameras], atol=1.0)


# ---------------------------------------------------------------------------------------------
# The accuracy targets: 6 cameras, 20 s at 100 Hz, cold start


@pytest.fixture(scope="module")
def cold_start():
    rig = walking_rig(6, 0)
    scene = wand_scene(rig, 20.0, seed=1)
    samples = wand_samples_from_pois(detect_scene(scene), rig.names,
                                     [c.size for c in rig.cameras])
    check_wand_samples(samples, "wand take")
    rng = np.random.default_rng(4)
    focal = np.array([c.K[0, 0] for c in rig.cameras]) * (1 + rng.uniform(-0.1, 0.1, 6))
    calibration, report = calibrate_wand(samples, WandOptions(initial_focal=focal))
    floor = locate_floor(calibration, still_blobs(lframe_scene(rig, 20, seed=2)), "floor")
    on_floor = transform(calibration, floor.axes, floor.origin)
    return {"rig": rig, "samples": samples, "calibration": calibration, "report": report,
            "floor": floor, "on_floor": on_floor, "focal": focal}


def test_cold_start_focal_lengths_really_start_off(cold_start):
    truth = np.array([c.K[0, 0] for c in cold_start["rig"].cameras])
    assert np.abs(cold_start["focal"] / truth - 1).max() > 0.05


def test_reprojection_rms_at_most_0_15_px(cold_start):
    report = cold_start["report"]
    assert report.rms_px <= 0.15
    assert max(c.rms_px for c in report.cameras) <= 0.15
    assert all(c.samples > 1000 and c.coverage > 0.4 for c in report.cameras)


def test_camera_centres_within_half_a_millimetre_after_similarity(cold_start):
    comparison = compare_to_truth(cold_start["calibration"], cold_start["rig"])
    assert comparison.centre_mm.max() <= 0.5
    assert comparison.scale == pytest.approx(1.0, abs=2e-4)  # the wand gives metric scale
    assert comparison.orientation_deg.max() <= 0.05
    assert np.abs(comparison.focal_px).max() <= 0.5


def test_cameras_within_2_mm_and_0_05_degrees_in_the_floor_frame(cold_start):
    comparison = compare_to_truth(cold_start["on_floor"], cold_start["rig"], align=False)
    assert comparison.centre_mm.max() <= 2.0
    assert comparison.orientation_deg.max() <= 0.05
    long, short, angle = cold_start["floor"].arms
    assert (long, short, angle) == pytest.approx((400, 200, 90), abs=0.5)


def test_wand_length_std_at_most_0_2_mm_over_the_take(cold_start):
    samples = cold_start["samples"]
    lengths = wand_lengths(cold_start["calibration"], samples.pixels)
    lengths = lengths[np.isfinite(lengths)]
    assert len(lengths) > 1900
    assert np.std(lengths) <= 0.2
    assert np.mean(lengths) == pytest.approx(500.0, abs=0.05)


def test_walking_take_processed_with_this_calibration(cold_start, tmp_path):
    from openmocap.cli import main
    from openmocap.evaluation import evaluate_take
    from openmocap.synthetic.take import render_take

    take = render_take(tmp_path / "walk", n_cameras=6, n_frames=60, calibration=cold_start["rig"])
    path = tmp_path / "ours.toml"
    save_calibration(cold_start["on_floor"], path)
    out = tmp_path / "walk.trc"
    assert main(["process", str(take), "--calibration", str(path), "-o", str(out),
                 "--quiet"]) == 0
    evaluation = evaluate_take(take, out)
    assert evaluation.median_error_mm <= 1.5
    assert evaluation.reconstructed_fraction > 0.8


# ---------------------------------------------------------------------------------------------
# Options


def test_known_intrinsics_are_held_and_the_interface_works():
    rig = walking_rig(4, 0)
    scene = wand_scene(rig, 6.0, clutter=False)
    pixels = scene.views.pixels.copy()
    pixels[~scene.views.visible] = np.nan
    pixels += np.random.default_rng(5).normal(0, 0.05, pixels.shape)
    observations = pixels.reshape(4, -1, 2)
    calibrator = WandCalibrator(WandOptions(intrinsics=rig, max_samples=300))
    result = calibrator.calibrate(observations, rig.names, [c.size for c in rig.cameras])
    for est, true in zip(result.cameras, rig.cameras, strict=True):
        np.testing.assert_array_equal(est.K, true.K)
        np.testing.assert_array_equal(est.dist, true.dist)
    assert compare_to_truth(result, rig).centre_mm.max() < 2.0
    assert calibrator.report is not None and calibrator.report.rms_px < 0.15


def test_progress_reports_and_cancels():
    rig = walking_rig(3, 0)
    scene = wand_scene(rig, 3.0, clutter=False)
    pixels = scene.views.pixels.copy()
    pixels[~scene.views.visible] = np.nan
    samples = WandSamples(rig.names, [c.size for c in rig.cameras], pixels,
                          np.arange(scene.n_frames), np.full(3, MIDDLE_FRACTION))
    seen: list[float] = []
    calibrate_wand(samples, WandOptions(max_samples=100), lambda f: seen.append(f) or False)
    assert seen[-1] == 1.0 and seen == sorted(seen)
    with pytest.raises(Cancelled):
        calibrate_wand(samples, WandOptions(max_samples=100), lambda f: f > 0.2)


def test_a_camera_sharing_no_frames_is_named():
    rig = walking_rig(3, 0)
    scene = wand_scene(rig, 3.0, clutter=False)
    pixels = scene.views.pixels.copy()
    pixels[~scene.views.visible] = np.nan
    pixels[2, : scene.n_frames // 2] = np.nan
    pixels[:2, scene.n_frames // 2 :] = np.nan
    samples = WandSamples(rig.names, [c.size for c in rig.cameras], pixels,
                          np.arange(scene.n_frames), np.full(3, MIDDLE_FRACTION))
    with pytest.raises(InputError, match="camera cam2"):
        calibrate_wand(samples)


def test_static_blobs_do_not_make_a_wand():
    """Two wand markers and a still glint in line are not a wand; the glint is dropped."""
    from openmocap.calibration.wand import drop_static

    rng = np.random.default_rng(0)
    glint = np.array([[457.0, 285.0]])
    frames = [np.vstack([rng.uniform(20, 600, (2, 2)), glint + rng.normal(0, 0.05, 2)])
              for _ in range(100)]
    kept = drop_static(frames, (640, 480))
    assert all(len(k) == 2 for k in kept)
    moving = drop_static(frames[:10], (640, 480))  # too few frames to call anything static
    assert all(len(k) == 3 for k in moving)
