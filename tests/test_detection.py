"""POI detection: threshold -> 8-connected components -> area filter -> centroid."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest
from numba.core.registry import CPUDispatcher

from openmocap.settings import DetectionSettings
from openmocap.synthetic.render import RenderStyle, isolated_markers_scene, render_markers
from openmocap.tracking import threshold as threshold_module
from openmocap.tracking.base import DETECT_BATCH
from openmocap.tracking.threshold import (
    ThresholdDetector,
    blobs_from_runs,
    detect_blobs,
    find_runs,
    label_runs,
)


def reference(image: np.ndarray, threshold: int):
    """OpenCV's components of ``image > threshold`` (raster-scan labelling, so the labels
    follow each blob's first pixel): label image, areas, binary and weighted centroids."""
    count, labels, stats, binary = cv2.connectedComponentsWithStatsWithAlgorithm(
        (image > threshold).astype(np.uint8), 8, cv2.CV_32S, cv2.CCL_WU
    )
    weight = np.where(image > threshold, image.astype(np.float64) - threshold, 0.0)
    rows, cols = np.indices(image.shape)
    flat = labels.ravel()
    total = np.bincount(flat, weight.ravel(), count)
    weighted = np.column_stack([
        np.bincount(flat, (weight * cols).ravel(), count),
        np.bincount(flat, (weight * rows).ravel(), count),
    ]) / np.maximum(total, 1e-300)[:, None]
    return labels, stats[1:, cv2.CC_STAT_AREA], binary[1:], weighted[1:]


def bright(shape: tuple[int, int], *spots: tuple[int, int], value: int = 200) -> np.ndarray:
    image = np.zeros(shape, np.uint8)
    for r, c in spots:
        image[r, c] = value
    return image


def u_shape() -> np.ndarray:
    """Two arms that only meet at the bottom, a W whose three arms merge late, and a spiral."""
    image = np.zeros((24, 30), np.uint8)
    image[2:12, 2] = image[2:12, 8] = image[11, 2:9] = 150  # U: arms joined in the last row
    image[2:10, 12] = image[2:10, 16] = image[2:10, 20] = 170
    image[10, 13] = image[10, 15] = image[10, 17] = image[10, 19] = 170  # diagonal joins
    image[11, 14] = image[11, 18] = 170
    image[14:22, 2:28] = 120  # spiral: a block with a carved path
    image[15, 3:26] = image[15:21, 25] = image[20, 4:26] = image[16:21, 4] = 0
    image[17, 4:23] = image[17:19, 22] = 0
    return image


def special_images() -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    wrap = bright((5, 6), (0, 5), (1, 0), (2, 5), (3, 0), (3, 1), (4, 5))  # row ends meet starts
    diagonal = bright((6, 6), (0, 0), (1, 1), (2, 2), (2, 4), (3, 5), (5, 0))
    border = np.zeros((9, 11), np.uint8)
    border[0, :] = border[:, 0] = 90
    border[-1, 3:] = border[4:, -1] = 250
    return [
        np.zeros((7, 9), np.uint8),  # empty
        np.full((7, 9), 255, np.uint8),  # all bright: one blob
        np.full((1, 1), 200, np.uint8),
        bright((1, 12), (0, 0), (0, 3), (0, 4), (0, 11)),  # one row
        bright((12, 1), (0, 0), (1, 0), (5, 0), (11, 0)),  # one column
        rng.integers(0, 256, (1, 40)).astype(np.uint8),
        rng.integers(0, 256, (40, 1)).astype(np.uint8),
        wrap,
        diagonal,
        border,
        u_shape(),
        (rng.random((30, 30)) < 0.6).astype(np.uint8) * 200,  # mostly merged
    ]


def chunk_boundary_images() -> list[np.ndarray]:
    """Rows read 64 pixels at a time: widths around multiples of 64, runs that start, end
    or pass at the chunk edges, rows with a run per pixel pair, and far more runs than the
    kernel's first buffer holds."""
    rng = np.random.default_rng(8)
    images = []
    for w in (63, 64, 65, 127, 128, 129, 191, 200):
        image = np.where(rng.random((6, w)) < 0.7, rng.integers(81, 256, (6, w)), 0)
        images.append(image.astype(np.uint8))
    edges = np.zeros((8, 130), np.uint8)
    edges[0, 63] = edges[0, 64] = edges[1, 64] = edges[2, 63] = edges[3, 127:129] = 200
    edges[4, 60:70] = edges[5, 0:64] = edges[6, 64:128] = edges[7, 1:129] = 200
    edges[5, 129] = edges[6, 0] = 200
    images.append(edges)
    full = np.full((3, 192), 150, np.uint8)  # whole-chunk runs across chunks and rows
    full[1, 64] = 0
    images.append(full)
    stripes = np.zeros((40, 301), np.uint8)  # 151 runs per row, 6040 runs in all
    stripes[::2, ::2] = stripes[1::2, 1::2] = 180
    images.append(stripes)
    return images


def random_images(count: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    images = []
    for _ in range(count):
        h, w = rng.integers(1, 48, 2)
        density = rng.uniform(0.02, 0.75)
        image = np.where(rng.random((h, w)) < density, rng.integers(81, 256, (h, w)), 0)
        images.append(image.astype(np.uint8))
    return images


CASES = special_images() + chunk_boundary_images() + random_images(150, seed=1)


def check_against_opencv(image: np.ndarray, threshold: int) -> None:
    labels, area, binary, weighted = reference(image, threshold)
    for centroid, expected in (("binary", binary), ("weighted", weighted)):
        pois = detect_blobs(image, threshold, centroid=centroid)
        np.testing.assert_array_equal(pois.area, area)
        np.testing.assert_allclose(pois.xy, expected, atol=1e-9)
        assert list(pois.labels) == [""] * len(area)
    runs = find_runs(image, threshold)
    if len(runs):
        root = label_runs(runs[:, 0] * (image.shape[1] + 1) + runs[:, 1],
                          runs[:, 2] - runs[:, 1], image.shape[1] + 1)
        blob_of_run = np.unique(root, return_inverse=True)[1] + 1
        np.testing.assert_array_equal(labels[runs[:, 0], runs[:, 1]], blob_of_run)
        np.testing.assert_array_equal(labels[runs[:, 0], runs[:, 2] - 1], blob_of_run)


@pytest.mark.parametrize("index", range(len(CASES)))
def test_components_match_opencv(index: int) -> None:
    check_against_opencv(CASES[index], 80)


def test_components_match_opencv_on_grey_images_at_many_thresholds() -> None:
    rng = np.random.default_rng(3)
    for _ in range(60):
        image = rng.integers(0, 256, tuple(rng.integers(1, 40, 2))).astype(np.uint8)
        check_against_opencv(image, int(rng.integers(0, 255)))


def test_runs_are_the_bright_intervals_of_each_row() -> None:
    for image in CASES[:60]:
        runs = find_runs(image, 80)
        assert runs.dtype == np.int32 and runs.shape[1] == 3
        rebuilt = np.zeros(image.shape, bool)
        for row, start, end in runs:
            assert not rebuilt[row, start:end].any()
            rebuilt[row, start:end] = True
        np.testing.assert_array_equal(rebuilt, image > 80)
        # Maximal runs: nothing bright just left or right of a run.
        padded = np.pad(image > 80, ((0, 0), (1, 1)))
        assert not padded[runs[:, 0], runs[:, 1]].any()
        assert not padded[runs[:, 0], runs[:, 2] + 1].any()
        order = runs[:, 0].astype(np.int64) * 10**6 + runs[:, 1]
        assert np.all(np.diff(order) > 0)


def test_threshold_is_strict_and_saturated_threshold_finds_nothing() -> None:
    image = bright((5, 5), (1, 1), value=80) + bright((5, 5), (3, 3), value=81)
    assert detect_blobs(image, 80).xy.tolist() == [[3.0, 3.0]]
    assert len(detect_blobs(np.full((4, 4), 255, np.uint8), 255)) == 0
    assert detect_blobs(np.full((2, 3), 1, np.uint8), 0).area.tolist() == [6]
    np.testing.assert_array_equal(detect_blobs(image, np.int64(80)).xy, [[3.0, 3.0]])


def test_area_limits_are_inclusive() -> None:
    image = np.zeros((20, 40), np.uint8)
    image[2, 2] = 200  # 1 px
    image[5:7, 10:12] = 200  # 4 px
    image[10:13, 20:23] = 200  # 9 px
    assert detect_blobs(image, 80).area.tolist() == [1, 4, 9]
    assert detect_blobs(image, 80, 4, 9).area.tolist() == [4, 9]
    assert detect_blobs(image, 80, 2, 8).area.tolist() == [4]
    assert detect_blobs(image, 80, 10, 100).area.tolist() == []


def test_weighted_centroid_is_sub_pixel_and_binary_is_not() -> None:
    image = np.zeros((9, 9), np.uint8)
    image[4, 3:6] = [100, 200, 180]
    image[5, 4] = 120
    binary = detect_blobs(image, 80, centroid="binary").xy[0]
    weighted = detect_blobs(image, 80).xy[0]
    np.testing.assert_allclose(binary, [4.0, 4.25])
    w = np.array([20.0, 120.0, 100.0, 40.0])
    expected = [w @ [3, 4, 5, 4], w @ [4, 4, 4, 5]] / w.sum()
    np.testing.assert_allclose(weighted, expected)


def test_wide_rows_and_a_run_the_whole_width() -> None:
    rng = np.random.default_rng(4)
    image = np.where(rng.random((3, 5000)) < 0.5, rng.integers(81, 256, (3, 5000)), 0)
    image = image.astype(np.uint8)
    image[1, :] = 255  # one run the whole width
    check_against_opencv(image, 80)


def test_views_and_non_contiguous_images() -> None:
    image = CASES[-1]
    strided = np.zeros((image.shape[0], 2 * image.shape[1]), np.uint8)
    strided[:, ::2] = image
    for view in (strided[:, ::2], np.asfortranarray(image), image[::-1][::-1]):
        np.testing.assert_array_equal(detect_blobs(view, 80).xy, detect_blobs(image, 80).xy)
    crop = image[3:20, 5:25]
    np.testing.assert_array_equal(detect_blobs(crop, 80).xy,
                                  detect_blobs(crop.copy(), 80).xy)


def test_read_only_and_big_images() -> None:
    image = np.zeros((1080, 1920), np.uint8)
    image[500:520, 1000:1030] = 200
    image[0, :] = 100  # a run the whole first row
    frozen = image.copy()
    frozen.flags.writeable = False
    for view in (image, frozen):
        pois = detect_blobs(view, 80)
        np.testing.assert_array_equal(pois.area, [1920, 600])
        np.testing.assert_allclose(pois.xy, [[959.5, 0.0], [1014.5, 509.5]])


def test_kernels_release_the_gil() -> None:
    # One detection thread per camera: the compiled kernels must run without the GIL.
    kernels = [k for k in vars(threshold_module).values() if isinstance(k, CPUDispatcher)]
    assert len(kernels) >= 5
    for kernel in kernels:
        assert kernel.targetoptions.get("nogil") is True, kernel.__name__


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="uint8"):
        detect_blobs(np.zeros((4, 4)), 80)
    with pytest.raises(ValueError, match=r"\(height, width\)"):
        detect_blobs(np.zeros((4, 4, 3), np.uint8), 80)
    with pytest.raises(ValueError, match="centroid"):
        detect_blobs(np.zeros((4, 4), np.uint8), 80, centroid="mean")
    with pytest.raises(ValueError, match="threshold"):
        detect_blobs(np.zeros((4, 4), np.uint8), 300)
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        blobs_from_runs(np.zeros((3, 2), int), centroid="binary")
    with pytest.raises(ValueError, match="image or per-run weights"):
        blobs_from_runs(np.array([[0, 0, 2]]))
    with pytest.raises(ValueError, match="overlap"):
        blobs_from_runs(np.array([[0, 0, 3], [0, 2, 5]]), centroid="binary")
    with pytest.raises(ValueError, match="x_end > x_start"):
        blobs_from_runs(np.array([[0, 3, 3]]), centroid="binary")
    with pytest.raises(ValueError, match="weights must be"):
        blobs_from_runs(np.array([[0, 0, 3]]), weights=np.ones(2))


def test_blobs_from_runs_matches_detect_blobs_in_any_run_order() -> None:
    rng = np.random.default_rng(5)
    for image in CASES[:60]:
        runs = find_runs(image, 80)
        shuffled = rng.permutation(len(runs))
        for centroid in ("binary", "weighted"):
            direct = detect_blobs(image, 80, 2, 50, centroid=centroid)
            stripes = blobs_from_runs(runs[shuffled], image if centroid == "weighted" else None,
                                      threshold=80, min_area=2, max_area=50, centroid=centroid)
            np.testing.assert_array_equal(stripes.area, direct.area)
            np.testing.assert_allclose(stripes.xy, direct.xy, atol=1e-9)


def test_blobs_from_runs_with_per_run_weight_sums() -> None:
    image = u_shape()
    runs = find_runs(image, 80)
    weight = np.array([image[r, a:b].astype(float).sum() - 80 * (b - a) for r, a, b in runs])
    weight_x = np.array([((image[r, a:b] - 80.0) * np.arange(a, b)).sum() for r, a, b in runs])
    exact = blobs_from_runs(runs, weights=np.column_stack([weight, weight_x]))
    np.testing.assert_allclose(exact.xy, detect_blobs(image, 80).xy, atol=1e-9)
    # Only the per-run sum: each run's weight at its middle, so y stays exact.
    middle = blobs_from_runs(runs, weights=weight)
    np.testing.assert_allclose(middle.xy[:, 1], exact.xy[:, 1], atol=1e-9)
    np.testing.assert_array_equal(middle.area, exact.area)


def test_detector_uses_the_settings_area_limits_in_percent() -> None:
    image = np.zeros((100, 200), np.uint8)  # 20000 px: 0.01 % = 2 px, 0.5 % = 100 px
    image[10, 10] = 200
    image[20, 20:22] = 200
    image[40:50, 40:50] = 200
    image[60:71, 60:70] = 200
    settings = DetectionSettings(min_area_pct=0.01, max_area_pct=0.5)
    assert ThresholdDetector(settings).detect(image).area.tolist() == [2, 100]
    assert ThresholdDetector(DetectionSettings(threshold=200)).detect(image).area.tolist() == []
    binary = ThresholdDetector(DetectionSettings(centroid="binary")).detect(image)
    np.testing.assert_allclose(binary.xy, detect_blobs(image, 80, 1, 100, "binary").xy)
    with pytest.raises(ValueError, match="centroid"):
        ThresholdDetector(DetectionSettings(centroid="mean"))


def test_a_batch_of_frames_gives_what_each_frame_gives() -> None:
    # One compiled call for DETECT_BATCH frames; other lengths go frame by frame.
    for centroid in ("weighted", "binary"):
        detector = ThresholdDetector(DetectionSettings(centroid=centroid, min_area_pct=0.01))
        for n in (DETECT_BATCH, 3):
            images = [render_markers((200, 150), rng.uniform(10, 140, (6, 2)),
                                     rng.uniform(1, 5, 6), rng)
                      for rng in (np.random.default_rng(k) for k in range(n))]
            images[1] = images[1].copy()[:, ::-1]  # not contiguous
            found = detector.detect_many(images)
            assert len(found) == n
            for image, pois in zip(images, found, strict=True):
                alone = detector.detect(image)
                assert len(pois.xy) > 0
                np.testing.assert_array_equal(pois.xy, alone.xy)
                np.testing.assert_array_equal(pois.area, alone.area)
    with pytest.raises(ValueError, match="one size"):
        detector.detect_many([np.zeros((10, 10), np.uint8)] * (DETECT_BATCH - 1)
                             + [np.zeros((10, 11), np.uint8)])


def test_concurrent_threads_get_their_own_results() -> None:
    images = [render_markers((160, 120), np.array([[40.3 + 9 * k, 60.7]]), np.array([3.0]),
                             np.random.default_rng(k)) for k in range(4)]
    expected = [detect_blobs(image, 80).xy for image in images]
    failures = []

    def work(k: int) -> None:
        for _ in range(200):
            if not np.array_equal(detect_blobs(images[k], 80).xy, expected[k]):
                failures.append(k)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert failures == []


def rendered_errors(centroid: str, frames: int = 12, seed: int = 11) -> tuple[np.ndarray, ...]:
    """Distance from each true marker centre to its detection, with the default settings."""
    rng = np.random.default_rng(seed)
    detector = ThresholdDetector(DetectionSettings(centroid=centroid))
    errors, diameters = [], []
    for _ in range(frames):
        image, xy, radius = isolated_markers_scene(rng, n=40, diameter_px=(3.0, 20.0))
        pois = detector.detect(image)
        assert len(pois) == len(xy)
        distance = np.linalg.norm(pois.xy[:, None, :] - xy[None, :, :], axis=2)
        errors.append(distance.min(axis=0))
        diameters.append(2 * radius)
    return np.concatenate(errors), np.concatenate(diameters)


def test_weighted_centroid_accuracy_on_rendered_markers() -> None:
    errors, diameters = rendered_errors("weighted")
    assert np.median(errors) <= 0.05
    assert np.percentile(errors, 95) <= 0.15
    for low, high in ((3, 6), (6, 12), (12, 20)):
        band = errors[(diameters >= low) & (diameters < high)]
        assert len(band) > 30
        assert np.median(band) <= 0.05 and np.percentile(band, 95) <= 0.15


def test_binary_centroid_of_the_original_is_worse() -> None:
    weighted, _ = rendered_errors("weighted")
    binary, _ = rendered_errors("binary")
    assert np.median(binary) > 2 * np.median(weighted)
    assert np.percentile(binary, 95) > 2 * np.percentile(weighted, 95)
    assert np.percentile(binary, 95) > 0.15


def test_noise_free_disk_centre_is_recovered_almost_exactly() -> None:
    quiet = RenderStyle(noise_sigma=0.0)
    rng = np.random.default_rng(2)
    xy = rng.uniform(20, 100, (30, 2))
    errors = []
    for centre, radius in zip(xy, rng.uniform(2.0, 9.0, 30), strict=True):
        image = render_markers((120, 120), centre[None], np.array([radius]), rng, quiet)
        errors.append(np.linalg.norm(detect_blobs(image, 80).xy[0] - centre))
    assert np.median(errors) < 0.03
