"""The floor (L-frame): finding its markers, its frame, and moving a rig into it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from openmocap.calibration.floor import (
    find_lframe,
    floor_from_markers,
    level_frame,
    locate_floor,
    match_static_points,
    mean_image,
    static_blobs,
    transform,
)
from openmocap.errors import InputError
from openmocap.reconstruction.triangulation import project_points
from openmocap.synthetic.wand import lframe_motion, lframe_scene, walking_rig
from openmocap.tracking.threshold import detect_blobs

L_MARKERS = np.array([[0.0, 0.0, 7.0], [400.0, 0.0, 7.0], [0.0, 200.0, 7.0]])


def _still_blobs(scene, frames: int | None = None) -> list[np.ndarray]:
    n = scene.n_frames if frames is None else frames
    return [static_blobs(mean_image(scene.render(k, f, np.random.default_rng([3, k, f]))
                                    for f in range(n)))
            for k in range(len(scene.calibration))]


@pytest.fixture(scope="module")
def rig():
    return walking_rig(4, 0)


def test_transform_moves_the_world_not_the_images(rig):
    rng = np.random.default_rng(0)
    axes = cv2.Rodrigues(rng.normal(0, 0.5, 3))[0]
    origin = rng.normal(0, 300, 3)
    moved = transform(rig, axes, origin)
    points = rng.normal([0, 0, 900], 300, (20, 3))
    new_points = (points - origin) @ axes.T
    np.testing.assert_allclose(project_points(moved, new_points), project_points(rig, points),
                               atol=1e-8)
    np.testing.assert_allclose([c.center for c in moved.cameras],
                               [(c.center - origin) @ axes.T for c in rig.cameras], atol=1e-8)


def test_find_lframe_orders_shuffled_markers_and_measures_the_arms():
    shuffled = L_MARKERS[[2, 0, 1]]
    markers, arms = find_lframe(np.vstack([shuffled, [[1500.0, 900.0, 7.0]]]), "floor")
    np.testing.assert_allclose(markers, L_MARKERS)
    assert arms == pytest.approx((400.0, 200.0, 90.0))


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (L_MARKERS[:2], "found 2 floor marker"),
        (np.array([[0, 0, 7], [300, 0, 7], [0, 300, 7.0]]), "arms of 300.0 and 300.0 mm"),
        (np.array([[0, 0, 7], [400, 0, 7], [100, 180, 7.0]]), "not the L-frame"),
        (L_MARKERS * 1.2, "a wrong --wand-length"),
    ],
)
def test_something_that_is_not_an_l_is_refused(points, message):
    with pytest.raises(InputError, match=message):
        find_lframe(points, "floor")


def test_floor_frame_from_markers_and_a_mirrored_l(rig):
    floor = floor_from_markers(L_MARKERS, (400.0, 200.0, 90.0), rig, "floor")
    np.testing.assert_allclose(floor.axes, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(floor.origin, 0.0, atol=1e-12)  # one radius below the centres
    mirrored = L_MARKERS * [1, -1, 1]
    with pytest.raises(InputError, match="mirrored"):
        floor_from_markers(mirrored, (400.0, 200.0, 90.0), rig, "floor")


def test_still_blob_centres_beat_the_thresholded_centroid(rig):
    scene = lframe_scene(rig, 20)
    k = 0
    truth = scene.views.pixels[k, 0]
    mean = mean_image(scene.render(k, f, np.random.default_rng(f)) for f in range(20))
    refined = static_blobs(mean)
    plain = detect_blobs(np.rint(mean).astype(np.uint8), 80, 2, 1536).xy

    def errors(found: np.ndarray) -> np.ndarray:
        return np.linalg.norm(found[:, None] - truth[None], axis=2).min(axis=0)

    assert errors(refined).max() < 0.05
    assert errors(refined).mean() < errors(plain).mean()


def test_static_points_are_matched_without_labels_despite_clutter(rig):
    scene = lframe_scene(rig, 10)  # with clutter: a glint per camera
    points, cameras = match_static_points(rig, _still_blobs(scene))
    assert len(points) == 3
    error = np.linalg.norm(points[:, None] - L_MARKERS[None], axis=2).min(axis=0)
    assert error.max() < 0.2
    assert cameras.sum(axis=1).min() >= 3


def test_locate_floor_with_the_true_rig_is_the_world_frame(rig):
    floor = locate_floor(rig, _still_blobs(lframe_scene(rig, 20)), "floor")
    np.testing.assert_allclose(floor.origin, 0.0, atol=0.2)
    angle = np.degrees(np.linalg.norm(cv2.Rodrigues(floor.axes)[0]))
    assert angle < 0.03
    assert floor.describe().startswith("floor: L-frame arms 400.0 and ")


def test_an_l_frame_of_other_arms_is_refused(rig):
    motion = lframe_motion(10, long_arm=300.0, short_arm=300.0)
    scene = lframe_scene(rig, motion=motion)
    with pytest.raises(InputError, match="floor take: the floor markers are not the L-frame"):
        locate_floor(rig, _still_blobs(scene), "floor take")


def test_level_frame_puts_z_up(rig):
    axes, origin = level_frame(rig, np.array([[0.0, 0.0, 1000.0], [200.0, 0.0, 1000.0]]))
    assert axes[2] @ [0, 0, 1] > 0.999
    np.testing.assert_allclose(origin, [100.0, 0.0, 1000.0])
    np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-12)
