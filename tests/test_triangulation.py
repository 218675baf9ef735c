"""Triangulation and the SVD reconstructor on a synthetic rig: project -> triangulate -> compare."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from openmocap.calibration.camera import Calibration, CameraModel
from openmocap.reconstruction.svd import SVDReconstructor
from openmocap.reconstruction.triangulation import (
    METHODS,
    CameraArrays,
    project_points,
    reprojection_errors,
    reprojection_residual,
    triangulate,
    triangulate_pixels,
    undistort_points,
)
from openmocap.settings import ReconstructionSettings
from openmocap.types import Tracked2D


def look_at(centre: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """rvec, tvec of a camera at ``centre`` looking at ``target``, image x level (Z up)."""
    forward = (target - centre) / np.linalg.norm(target - centre)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    R = np.stack([right, np.cross(forward, right), forward])
    return cv2.Rodrigues(R)[0].ravel(), -R @ centre


def make_rig(n_cameras: int = 6, seed: int = 0, offset: float = 0.0) -> Calibration:
    """Cameras on a 4.5 m ring, 2-3 m up, aimed near (0, 0, 1 m); f ~ 769 px, k1 = -0.08."""
    rng = np.random.default_rng(seed)
    cameras = []
    for i in range(n_cameras):
        angle = 2 * np.pi * i / n_cameras + rng.uniform(-0.2, 0.2)
        centre = np.array([4500 * np.cos(angle), 4500 * np.sin(angle), rng.uniform(2000, 3000)])
        target = np.array([0.0, 0.0, 1000.0]) + rng.uniform(-200, 200, 3)
        rvec, tvec = look_at(centre + offset, target + offset)
        K = [[769 + rng.uniform(-10, 10), 0, 320 + rng.uniform(-5, 5)],
             [0, 769 + rng.uniform(-10, 10), 240 + rng.uniform(-5, 5)], [0, 0, 1]]
        dist = [-0.08, 0.01, rng.uniform(-1e-3, 1e-3), rng.uniform(-1e-3, 1e-3), 0.0]
        cameras.append(CameraModel(f"cam{i}", (640, 480), K, dist, rvec, tvec))
    return Calibration(cameras)


def make_points(n: int, seed: int = 1, offset: float = 0.0) -> np.ndarray:
    """(n, 3) points in a 3 x 3 x 2 m volume, mm."""
    rng = np.random.default_rng(seed)
    return rng.uniform([-1500, -1500, 0], [1500, 1500, 2000], (n, 3)) + offset


def observe(calibration: Calibration, xyz: np.ndarray) -> np.ndarray:
    """(C, N, 2) distorted pixels, NaN where a point is outside the image or behind."""
    pixels = np.stack([c.project(xyz) for c in calibration.cameras])
    seen = np.stack([c.in_image(p) & (c.depth(xyz) > 0)
                     for c, p in zip(calibration.cameras, pixels, strict=True)])
    pixels[~seen] = np.nan
    return pixels


@pytest.fixture(scope="module")
def rig() -> Calibration:
    return make_rig()


@pytest.fixture(scope="module")
def scene(rig: Calibration) -> tuple[np.ndarray, np.ndarray]:
    xyz = make_points(500)
    pixels = observe(rig, xyz)
    keep = np.isfinite(pixels[..., 0]).sum(axis=0) >= 2
    return xyz[keep], pixels[:, keep]


def error_mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a - b, axis=1)


@pytest.mark.parametrize("method", METHODS)
def test_exact_without_noise(rig, scene, method):
    xyz, pixels = scene
    got, residual, used = triangulate_pixels(rig, pixels, method=method)
    assert error_mm(got, xyz).max() < 1e-6
    assert residual.max() < 1e-6
    np.testing.assert_array_equal(used, np.isfinite(pixels[..., 0]).T)


@pytest.mark.parametrize("method", METHODS)
def test_exact_far_from_the_origin(method):
    """Conditioning: a rig 20 m from the world origin is solved as precisely."""
    offset = np.array([20000.0, -20000.0, 5000.0])
    rig = make_rig(offset=offset)
    xyz = make_points(300, offset=offset)
    got, _, _ = triangulate_pixels(rig, observe(rig, xyz), method=method)
    finite = np.isfinite(got).all(axis=1)
    assert finite.sum() > 250
    assert error_mm(got[finite], xyz[finite]).max() < 1e-6


def test_sub_millimetre_with_noise(rig, scene):
    xyz, pixels = scene
    noisy = pixels + np.random.default_rng(2).normal(0, 0.05, pixels.shape)
    got, residual, _ = triangulate_pixels(rig, noisy)
    err = error_mm(got, xyz)
    assert err.mean() < 0.4
    assert np.percentile(err, 95) < 1.0
    assert 0.02 < residual.mean() < 0.08


def test_methods_agree_with_noise(rig, scene):
    _, pixels = scene
    noisy = pixels + np.random.default_rng(3).normal(0, 0.5, pixels.shape)
    a = triangulate_pixels(rig, noisy, method="eigh")[0]
    b = triangulate_pixels(rig, noisy, method="svd")[0]
    assert error_mm(a, b).max() < 1e-6


def test_missing_observations(rig, scene):
    xyz, pixels = scene
    rng = np.random.default_rng(4)
    pixels = pixels.copy()
    hide = rng.random(pixels.shape[:2]) < 0.4
    pixels[hide] = np.nan
    counts = np.isfinite(pixels[..., 0]).sum(axis=0)
    got, residual, used = triangulate_pixels(rig, pixels)
    ok = counts >= 2
    assert ok.any() and (~ok).any()
    assert error_mm(got[ok], xyz[ok]).max() < 1e-6
    assert np.isnan(got[~ok]).all() and np.isnan(residual[~ok]).all()
    assert not used[~ok].any()
    np.testing.assert_array_equal(used[ok], np.isfinite(pixels[:, ok, 0]).T)


def test_one_camera_or_none_gives_nan(rig, scene):
    xyz, pixels = scene
    pixels = pixels[:, :3].copy()
    pixels[1:, 0] = np.nan  # point 0 only in camera 0
    pixels[:, 1] = np.nan  # point 1 nowhere
    got, residual, used = triangulate_pixels(rig, pixels)
    assert np.isnan(got[:2]).all() and np.isnan(residual[:2]).all()
    assert not used[:2].any()
    assert error_mm(got[2:], xyz[2:3]).max() < 1e-6


def test_min_cameras(rig, scene):
    xyz, pixels = scene
    counts = np.isfinite(pixels[..., 0]).sum(axis=0)
    got = triangulate(undistort_points(rig, pixels), CameraArrays.of(rig).extrinsics, min_cameras=4)
    assert np.isnan(got[counts < 4]).all()
    assert error_mm(got[counts >= 4], xyz[counts >= 4]).max() < 1e-6


def test_matches_opencv_for_two_cameras(rig, scene):
    xyz, pixels = scene
    pair = np.isfinite(pixels[:2, :, 0]).all(axis=0)
    extrinsics = CameraArrays.of(rig).extrinsics[:2]

    def both(pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        normalised = undistort_points(rig.cameras[:2], pixels)
        h = cv2.triangulatePoints(extrinsics[0], extrinsics[1], normalised[0].T, normalised[1].T)
        return triangulate(normalised, extrinsics), (h[:3] / h[3]).T

    ours, theirs = both(pixels[:2, pair])
    assert error_mm(ours, theirs).max() < 1e-6
    noisy = pixels[:2, pair] + np.random.default_rng(5).normal(0, 0.2, (2, pair.sum(), 2))
    ours, theirs = both(noisy)
    # Both are linear least squares, with different row weights (ours by inverse depth):
    # equal to within a few percent of the noise's effect, ours a little closer to the images.
    noise_effect = error_mm(ours, xyz[pair]).mean()
    assert noise_effect > 1.0
    assert error_mm(ours, theirs).mean() < 0.05 * noise_effect
    cams = rig.cameras[:2]
    assert (reprojection_residual(cams, ours, noisy).mean()
            < reprojection_residual(cams, theirs, noisy).mean())


def test_undistort_matches_opencv(rig):
    rng = np.random.default_rng(6)
    pixels = rng.uniform([0, 0], [640, 480], (len(rig), 200, 2))
    ours = undistort_points(rig, pixels)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-14)
    for cam, px, mine in zip(rig.cameras, pixels, ours, strict=True):
        ref = cv2.undistortPoints(px.reshape(-1, 1, 2), cam.K, cam.dist, criteria=criteria)
        assert np.abs(ref.reshape(-1, 2) - mine).max() < 1e-10


def test_undistort_gives_nan_where_distortion_cannot_be_inverted():
    # k1 = -0.5 folds over at a distorted radius of 0.544: nothing maps to 0.6.
    cam = CameraModel("c", (640, 480), [[769, 0, 320], [0, 769, 240], [0, 0, 1]], [-0.5])
    pixels = np.array([[[320 + 769 * 0.3, 240.0], [320 + 769 * 0.6, 240.0], [np.nan, 1.0],
                        [1e6, -1e6]]])
    out = undistort_points([cam], pixels)  # no overflow warnings either (they are errors here)
    assert np.isfinite(out[0, 0]).all()
    assert np.isnan(out[0, 1:]).all()


def test_project_matches_camera_model(rig, scene):
    xyz, _ = scene
    ours = project_points(rig, xyz)
    for cam, mine in zip(rig.cameras, ours, strict=True):
        np.testing.assert_allclose(mine, cam.project(xyz), atol=1e-9)
        ref = cv2.projectPoints(xyz, cam.rvec, cam.tvec, cam.K, cam.dist)[0].reshape(-1, 2)
        np.testing.assert_allclose(mine, ref, atol=1e-6)


def test_reprojection_residual_is_rms_over_cameras_used(rig, scene):
    xyz, pixels = scene
    pixels = pixels.copy()
    point = int(np.flatnonzero(np.isfinite(pixels[..., 0]).all(axis=0))[0])
    pixels[2, point] += [3.0, 4.0]  # 5 px off in one of six cameras
    errors = reprojection_errors(rig, xyz, pixels)
    assert errors[2, point] == pytest.approx(5.0, abs=1e-6)
    residual = reprojection_residual(rig, xyz, pixels)
    assert residual[point] == pytest.approx(np.sqrt(25 / 6), abs=1e-6)
    used = np.isfinite(pixels[..., 0]).T
    used[point, 2] = False
    assert reprojection_residual(rig, xyz, pixels, used)[point] < 1e-6


def test_shape_and_option_errors(rig):
    extrinsics = CameraArrays.of(rig).extrinsics
    with pytest.raises(ValueError, match=r"points must have shape \(6, \*, 2\), got \(5, 3, 2\)"):
        triangulate(np.zeros((5, 3, 2)), extrinsics)
    with pytest.raises(ValueError, match=r"extrinsics must have shape \(\*, 3, 4\), got \(6, 4,"):
        triangulate(np.zeros((6, 3, 2)), np.zeros((6, 4, 4)))
    with pytest.raises(ValueError, match="unknown method 'qr' \\(known: eigh, svd\\)"):
        triangulate(np.zeros((6, 3, 2)), extrinsics, method="qr")
    with pytest.raises(ValueError, match=r"pixels must have shape \(6, \*, 2\)"):
        triangulate_pixels(rig, np.zeros((2, 3, 2)))


# --- the reconstructor -------------------------------------------------------------------


def views_of(pixels: np.ndarray, labels: list[str]) -> list[Tracked2D]:
    measured = np.isfinite(pixels).all(axis=2)
    return [Tracked2D(list(labels), np.nan_to_num(p, nan=-1.0), m)
            for p, m in zip(pixels, measured, strict=True)]


def test_reconstructor_uses_measured_points_only(rig, scene):
    xyz, pixels = scene
    labels = [f"M{i:03d}" for i in range(1, 41)]
    views = views_of(pixels[:, :40], labels)
    # A coasting prediction far from the truth must not be used.
    coasting = np.flatnonzero(views[0].measured)[0]
    views[0].xy[coasting] += 50.0
    views[0].measured[coasting] = False
    markers = SVDReconstructor(rig).reconstruct_tracked(views)
    assert markers.names == labels
    assert markers.xyz.shape == (40, 3) and markers.cameras.shape == (40, 6)
    assert error_mm(markers.xyz, xyz[:40]).max() < 1e-6
    assert not markers.cameras[coasting, 0]
    np.testing.assert_array_equal(markers.cameras, np.stack([v.measured for v in views]).T)


def test_reconstructor_min_cameras(rig, scene):
    xyz, pixels = scene
    counts = np.isfinite(pixels[..., 0]).sum(axis=0)
    pick = np.concatenate([np.flatnonzero(counts < 6)[:10], np.flatnonzero(counts == 6)[:10]])
    views = views_of(pixels[:, pick], [str(i) for i in range(20)])
    reconstructor = SVDReconstructor(rig, ReconstructionSettings(min_cameras=6))
    markers = reconstructor.reconstruct_tracked(views)
    assert np.isnan(markers.xyz[:10]).all() and not markers.cameras[:10].any()
    assert error_mm(markers.xyz[10:], xyz[pick[10:]]).max() < 1e-6


def test_reconstructor_drops_a_two_camera_outlier(rig, scene):
    xyz, pixels = scene
    pixels = pixels[:, :2].copy()
    pixels[2:] = np.nan  # both markers seen by cameras 0 and 1 only
    visible = np.isfinite(pixels[:2, :, 0]).all(axis=0)
    assert visible.all()
    pixels[1, 1] += [0.0, 10.0]  # marker 1 off by 10 px in camera 1
    markers = SVDReconstructor(rig).reconstruct_tracked(views_of(pixels, ["A", "B"]))
    assert error_mm(markers.xyz[:1], xyz[:1]).max() < 1e-6
    assert np.isnan(markers.xyz[1]).all() and np.isnan(markers.residual[1])
    assert not markers.cameras[1].any()


@pytest.mark.parametrize("retry", [True, False])
def test_reconstructor_leaves_out_the_bad_camera(rig, scene, retry):
    xyz, pixels = scene
    six = np.flatnonzero(np.isfinite(pixels[..., 0]).all(axis=0))[:10]
    pixels = pixels[:, six].copy()
    pixels[3, ::2] += [25.0, -15.0]  # camera 3 wrong for half the markers
    views = views_of(pixels, list("abcdefghij"))
    markers = SVDReconstructor(rig, retry=retry).reconstruct_tracked(views)
    good = error_mm(markers.xyz[1::2], xyz[six][1::2])
    assert good.max() < 1e-6 and markers.cameras[1::2].all()
    if retry:
        assert error_mm(markers.xyz[::2], xyz[six][::2]).max() < 1e-6
        assert not markers.cameras[::2, 3].any()
        assert markers.n_cameras[::2].tolist() == [5] * 5
        assert (markers.residual[::2] < 1e-6).all()
    else:
        assert np.isnan(markers.xyz[::2]).all()


def test_reconstructor_edge_cases(rig):
    empty = SVDReconstructor(rig).reconstruct_tracked(views_of(np.empty((6, 0, 2)), []))
    assert empty.xyz.shape == (0, 3) and empty.cameras.shape == (0, 6)
    with pytest.raises(ValueError, match="one view per calibrated camera"):
        SVDReconstructor(rig).reconstruct_tracked(views_of(np.empty((2, 0, 2)), []))
