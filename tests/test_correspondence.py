"""Cross-camera correspondence on synthetic rigs: projected markers -> 3D points -> the truth."""

from __future__ import annotations

import numpy as np
import pytest

from openmocap.calibration.camera import Calibration, CameraModel
from openmocap.reconstruction.correspondence import Correspondence, Points3D
from openmocap.reconstruction.triangulation import triangulate_pixels
from openmocap.synthetic.rig import make_rig

NOISE_PX = 0.05


def body(n: int, seed: int = 0, separation: float = 40.0) -> np.ndarray:
    """(n, 3) marker centres in a body-sized box (0.5 x 0.4 x 1.8 m), at least ``separation``
    mm apart, mm."""
    rng = np.random.default_rng(seed)
    points: list[np.ndarray] = []
    while len(points) < n:
        p = rng.uniform([-250, -200, 0], [250, 200, 1800])
        if all(np.linalg.norm(p - q) >= separation for q in points):
            points.append(p)
    return np.array(points)


def views(rig: Calibration, xyz: np.ndarray, seen: np.ndarray, seed: int = 0,
          clutter: int = 0) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Per camera: shuffled POIs (px), their areas, and which marker each is (-1: clutter)."""
    rng = np.random.default_rng(seed)
    pixels, areas, owners = [], [], []
    for c, camera in enumerate(rig.cameras):
        idx = np.flatnonzero(seen[c])
        px = camera.project(xyz[idx]) + rng.normal(0, NOISE_PX, (len(idx), 2))
        depth = camera.depth(xyz[idx])
        area = np.round(np.pi * (camera.K[0, 0] * 7.0 / depth) ** 2 + 6.0)
        junk = rng.uniform([20, 20], [620, 460], (clutter, 2))
        px = np.concatenate([px, junk])
        area = np.concatenate([area, np.full(clutter, 9.0)])
        owner = np.concatenate([idx, np.full(clutter, -1)])
        order = rng.permutation(len(px))
        pixels.append(px[order])
        areas.append(area[order])
        owners.append(owner[order])
    return pixels, areas, owners


def nearest(points: Points3D, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each point: the nearest marker and its distance, mm."""
    d = np.linalg.norm(points.xyz[:, None, :] - xyz[None, :, :], axis=2)
    return np.argmin(d, axis=1), d.min(axis=1)


@pytest.fixture(scope="module")
def markers() -> np.ndarray:
    return body(50)


@pytest.fixture(scope="module")
def rig(markers: np.ndarray) -> Calibration:
    return make_rig(8, markers[None], seed=3)


def test_every_marker_found_with_the_right_pois(rig: Calibration, markers: np.ndarray) -> None:
    seen = np.ones((8, len(markers)), bool)
    pixels, areas, owners = views(rig, markers, seen)
    points = Correspondence(rig).find(pixels, areas)
    which, gap = nearest(points, markers)
    assert len(points) == len(markers)
    assert sorted(which.tolist()) == list(range(len(markers)))
    assert gap.max() < 1.0
    for c in range(8):
        used = points.pois[:, c]
        assert (owners[c][used] == which).all()  # the POI each point uses is its marker's
    assert (points.n_cameras == 8).all()


def test_each_poi_serves_one_marker_at_most(rig: Calibration) -> None:
    crowded = body(80, seed=5, separation=20.0)
    seen = np.random.default_rng(2).random((8, 80)) < 0.6
    pixels, areas, _ = views(rig, crowded, seen, seed=2)
    points = Correspondence(rig).find(pixels, areas)
    for c in range(8):
        used = points.pois[:, c][points.pois[:, c] >= 0]
        assert len(np.unique(used)) == len(used)


def test_occluded_markers_found_from_two_or_three_cameras(rig: Calibration,
                                                           markers: np.ndarray) -> None:
    rng = np.random.default_rng(4)
    seen = np.zeros((8, len(markers)), bool)
    for m in range(len(markers)):
        seen[rng.choice(8, size=2 + m % 3, replace=False), m] = True  # 2, 3 or 4 cameras
    pixels, areas, _ = views(rig, markers, seen, seed=4)
    points = Correspondence(rig).find(pixels, areas)
    which, gap = nearest(points, markers)
    real = gap < 2.0
    found = np.zeros(len(markers), bool)
    found[which[real]] = True
    three = seen.sum(axis=0) >= 3
    assert found[three].all()  # three cameras or more: always
    assert found[~three].mean() >= 0.8  # two: unless another pair fits as well
    assert (~real).sum() == 0  # no ghost


def test_clutter_and_occlusion_give_almost_no_ghosts(rig: Calibration) -> None:
    ghosts = total = 0
    for seed in range(5):
        xyz = body(50, seed=10 + seed)
        seen = np.random.default_rng(seed).random((8, 50)) < 0.5  # half hidden, like a body
        pixels, areas, _ = views(rig, xyz, seen, seed=seed, clutter=3)
        points = Correspondence(rig).find(pixels, areas)
        ghosts += int((nearest(points, xyz)[1] > 20.0).sum())
        total += len(points)
    assert ghosts <= 0.01 * total


def test_a_camera_that_agrees_is_added(rig: Calibration, markers: np.ndarray) -> None:
    seen = np.ones((8, len(markers)), bool)
    pixels, areas, _ = views(rig, markers, seen, seed=6)
    corr = Correspondence(rig)
    # A prior claims only some cameras' POIs (far off in the others); the rest join the point.
    prior = markers + np.array([0.0, 0.0, 30.0])
    points = corr.find(pixels, areas, prior, prior_gate=35.0)
    which, gap = nearest(points, markers)
    assert gap.max() < 1.0 and (points.n_cameras == 8).all()


def test_priors_explain_every_poi_so_no_epipolar_search_is_needed(rig: Calibration,
                                                                   markers: np.ndarray) -> None:
    # The steady state of tracking: cost linear in markers x cameras, no pair search.
    seen = np.ones((8, len(markers)), bool)
    pixels, areas, _ = views(rig, markers, seen, seed=7)
    corr = Correspondence(rig)
    points = corr.find(pixels, areas, markers + 3.0, prior_gate=20.0)
    assert corr.epipolar_matches <= 0  # nothing left over for the epipolar stage
    assert (points.prior >= 0).all() and len(points) == len(markers)
    assert nearest(points, markers)[1].max() < 1.0


def test_points_are_the_linear_triangulation_of_their_pois(rig: Calibration,
                                                          markers: np.ndarray) -> None:
    seen = np.random.default_rng(13).random((8, len(markers))) < 0.7
    pixels, areas, _ = views(rig, markers, seen, seed=13)
    points = Correspondence(rig).find(pixels, areas, markers + 2.0, prior_gate=20.0)
    used = np.full((8, len(points), 2), np.nan)
    for c in range(8):
        k = np.flatnonzero(points.pois[:, c] >= 0)
        used[c, k] = pixels[c][points.pois[k, c]]
    xyz, residual, _ = triangulate_pixels(rig, used)
    # The same linear method (this solves for the inhomogeneous point, triangulate for the
    # homogeneous one): the same point to well under a micrometre.
    assert len(points) >= 45
    assert np.abs(points.xyz - xyz).max() < 1e-3
    assert np.abs(points.residual - residual).max() < 1e-4


def test_a_merged_blob_is_not_used(rig: Calibration, markers: np.ndarray) -> None:
    seen = np.ones((8, len(markers)), bool)
    pixels, areas, owners = views(rig, markers, seen, seed=8)
    # Marker 0 and 1 merge into one blob in camera 0: one POI between them, twice the area.
    a, b = (np.flatnonzero(owners[0] == m)[0] for m in (0, 1))
    pixels[0][a] = 0.5 * (pixels[0][a] + pixels[0][b]) + 1.5
    areas[0][a] *= 2.2
    pixels[0] = np.delete(pixels[0], b, axis=0)
    areas[0] = np.delete(areas[0], b)
    points = Correspondence(rig).find(pixels, areas)
    which, gap = nearest(points, markers)
    for m in (0, 1):
        k = np.flatnonzero(which == m)
        assert len(k) == 1 and gap[k[0]] < 1.0
        assert points.pois[k[0], 0] == -1  # camera 0's merged blob left out


def test_a_calibration_of_another_rig_matches_almost_nothing(rig: Calibration,
                                                            markers: np.ndarray) -> None:
    seen = np.ones((8, len(markers)), bool)
    pixels, areas, _ = views(rig, markers, seen, seed=9)
    other = make_rig(8, (markers + [1500.0, -800.0, 300.0])[None], seed=11)
    points = Correspondence(other).find(pixels, areas)
    used = (points.pois >= 0).sum()
    assert used < 0.25 * 8 * len(markers)


def test_units_in_metres(markers: np.ndarray) -> None:
    rig_mm = make_rig(6, markers[None], seed=1)
    rig_m = Calibration([CameraModel(c.name, c.size, c.K, c.dist, c.rvec, c.tvec / 1000.0)
                         for c in rig_mm.cameras], "m")
    seen = np.ones((6, len(markers)), bool)
    pixels, areas, _ = views(rig_mm, markers, seen, seed=12)
    points = Correspondence(rig_m, mm_per_unit=1000.0).find(pixels, areas, markers / 1000.0,
                                                             prior_gate=20.0)
    assert len(points) == len(markers)
    assert nearest(points, markers / 1000.0)[1].max() < 1e-3


def test_wrong_number_of_cameras_is_an_error(rig: Calibration) -> None:
    with pytest.raises(ValueError, match="expected POIs of 8 cameras, got 3"):
        Correspondence(rig).find([np.zeros((0, 2))] * 3)


def test_no_pois_no_points(rig: Calibration) -> None:
    points = Correspondence(rig).find([np.zeros((0, 2))] * 8)
    assert len(points) == 0 and points.pois.shape == (0, 8)
