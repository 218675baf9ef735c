"""BodySolver on synthetic point clouds (no rendering): identification among similar bodies,
occlusion down to 3 markers, clutter, names, and no pose from a wrong assignment."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from openmocap.bodies.model import RigidBody
from openmocap.bodies.solve import BodySolver
from openmocap.bodies.table import smooth_poses, solve_table
from openmocap.synthetic.bodies import _signature_gap, body_flight, similar_layouts


def _frames(flight, rng, noise=0.4, drop=0.15, clutter=30):
    """Per frame: shuffled points (markers with noise, some dropped, plus clutter), the
    true marker index of each point (-1 for clutter), and which markers were kept."""
    xyz = flight.motion.xyz + rng.normal(0.0, noise, flight.motion.xyz.shape)
    kept = rng.random(xyz.shape[:2]) >= drop
    for f in range(len(xyz)):
        pts = np.concatenate([xyz[f][kept[f]],
                              rng.uniform([-1500, -1500, 0], [1500, 1500, 2000], (clutter, 3))])
        truth = np.concatenate([np.flatnonzero(kept[f]), np.full(clutter, -1)])
        order = rng.permutation(len(pts))
        yield pts[order], truth[order], kept[f]


@pytest.mark.parametrize("seed,speed", [(1, 1.0), (7, 2.0)])
def test_similar_bodies_identified_through_occlusion_and_clutter(seed, speed):
    flight = body_flight(3, 800, seed=seed, speed=speed)
    rng = np.random.default_rng(seed)
    solver = BodySolver(flight.bodies, 100.0)
    assert solver.marker_names == [m for b in flight.bodies for m in b.markers]
    want = tracked = wrong = 0
    pos_err, rot_err = [], []
    for f, (pts, truth, kept) in enumerate(_frames(flight, rng)):
        poses, assigned = solver.solve(pts)
        assert assigned.dtype == np.int64 and assigned.shape == (len(pts),)
        hit = assigned >= 0
        wrong += int((assigned[hit] != truth[hit]).sum())
        enough = kept.reshape(3, 4).sum(axis=1) >= 3
        want += int(enough.sum())
        tracked += int((poses.tracked & enough).sum())
        for b in np.flatnonzero(poses.tracked):
            pos_err.append(np.linalg.norm(poses.position[b] - flight.position[f, b]))
            rel = Rotation.from_quat(poses.quaternion[b]).inv() * Rotation.from_quat(
                flight.quaternion[f, b])
            rot_err.append(np.degrees(rel.magnitude()))
            assert poses.markers[b] >= 3 and poses.residual[b] < 2.0
    assert wrong == 0
    assert tracked / want >= 0.99
    assert np.max(pos_err) < 3.0  # never a swapped or mirrored pose
    assert np.median(pos_err) < 0.4
    assert np.median(rot_err) < 0.6


def test_three_markers_of_a_shared_triangle_never_guessed():
    """Two bodies with one triangle in common: seeing only that triangle from the start, the
    solver cannot know which body it is, and says so (untracked), rather than guess."""
    rng = np.random.default_rng(3)
    a = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [20.0, 70.0, 0.0], [60.0, 30.0, 40.0]])
    b = a.copy()
    b[3] += [15.0, -5.0, 5.0]
    bodies = [RigidBody("a", 1, a), RigidBody("b", 2, b)]
    assert _signature_gap(a, b) >= 10.0
    solver = BodySolver(bodies)
    R = Rotation.random(random_state=4).as_matrix()
    triangle = a[:3] @ R.T + [500.0, 200.0, 900.0]
    poses, assigned = solver.solve(triangle + rng.normal(0, 0.3, (3, 3)))
    assert not poses.tracked.any() and (assigned == -1).all()
    # All four of a: it is a, and a stays a when it drops to the shared triangle.
    full = a @ R.T + [500.0, 200.0, 900.0]
    poses, assigned = solver.solve(full)
    assert poses.tracked.tolist() == [True, False]
    assert assigned.tolist() == [0, 1, 2, 3]
    poses, assigned = solver.solve(triangle)
    assert poses.tracked.tolist() == [True, False]
    assert poses.markers[0] == 3
    solver.reset()
    poses, _ = solver.solve(triangle)
    assert not poses.tracked.any()


def test_names_tell_identical_bodies_apart():
    layout = np.array([[0.0, 0.0, 0.0], [110.0, 0.0, 0.0], [30.0, 80.0, 0.0], [50.0, 20.0, 45.0]])
    bodies = [RigidBody("left", 1, layout), RigidBody("right", 2, layout)]
    solver = BodySolver(bodies)
    left = layout + [-600.0, 0.0, 1000.0]
    right = layout @ Rotation.from_euler("z", 90, degrees=True).as_matrix().T + [600, 0, 1000]
    pts = np.concatenate([right, left])
    poses, assigned = solver.solve(pts)
    assert not poses.tracked.any()  # by distances alone: either could be either
    names = ["right_1", "right_2", "right_3", "right_4", "left_1", "left_2", "left_3", "left_4"]
    poses, assigned = solver.solve(pts, names)
    assert poses.tracked.all()
    assert assigned.tolist() == [4, 5, 6, 7, 0, 1, 2, 3]
    np.testing.assert_allclose(poses.position[0], left.mean(axis=0), atol=1e-6)
    np.testing.assert_allclose(poses.position[1], right.mean(axis=0), atol=1e-6)
    # Unnamed afterwards: followed from the last frame.
    poses, assigned = solver.solve(pts + [1.0, 0.0, 0.0], None)
    assert poses.tracked.all() and assigned.tolist() == [4, 5, 6, 7, 0, 1, 2, 3]


def test_a_marker_astray_is_dropped_or_the_frame_untracked():
    layouts = similar_layouts(2, np.random.default_rng(5))
    bodies = [RigidBody(f"b{k}", k + 1, layouts[k]) for k in range(2)]
    solver = BodySolver(bodies)
    R = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    pts = np.concatenate([layouts[0] @ R.T + [0, 0, 1000], layouts[1] @ R.T + [800, 0, 1000]])
    poses, _ = solver.solve(pts)
    assert poses.tracked.all()
    # Four markers, one 8 mm off: the other three give the pose.
    bad = pts.copy()
    bad[1] += [0.0, 8.0, 0.0]
    poses, assigned = solver.solve(bad)
    assert poses.tracked[0] and poses.markers[0] == 3 and assigned[1] == -1
    np.testing.assert_allclose(poses.position[0], [0, 0, 1000], atol=0.1)
    # Three markers, one 8 mm off: nothing to check it against, so no pose.
    three = bad[[0, 1, 2, 4, 5, 6, 7]]
    poses, assigned = solver.solve(three)
    assert not poses.tracked[0] and (assigned[:3] == -1).all()
    assert poses.tracked[1]
    assert np.isnan(poses.position[0]).all() and poses.markers[0] == 0


def test_nan_rows_and_empty_frames():
    flight = body_flight(1, 3, seed=2)
    solver = BodySolver(flight.bodies)
    poses, assigned = solver.solve(np.zeros((0, 3)))
    assert not poses.tracked.any() and assigned.shape == (0,)
    pts = np.concatenate([flight.motion.xyz[1], np.full((2, 3), np.nan)])
    poses, assigned = solver.solve(pts, ["", "M001", "", "", "", ""])
    assert poses.tracked.all() and assigned.tolist() == [0, 1, 2, 3, -1, -1]


def test_smoothing_follows_the_motion_and_cuts_the_noise():
    flight = body_flight(2, 300, seed=11, speed=2.0)
    rng = np.random.default_rng(0)
    xyz = flight.motion.xyz + rng.normal(0.0, 0.5, flight.motion.xyz.shape)
    xyz[100:103, :2] = np.nan  # body 1 untracked for 3 frames: runs are smoothed apart
    names = [f"M{k + 1:03d}" for k in range(xyz.shape[1])]
    poses, _ = solve_table(flight.bodies, names, xyz, 100.0)
    assert not poses.tracked[100:103, 0].any()
    smooth = smooth_poses(poses, 100.0, 0.03)
    assert (smooth.tracked == poses.tracked).all()
    assert np.isnan(smooth.position[100:103, 0]).all()

    def errors(p):
        ok = p.tracked
        pos = np.linalg.norm(p.position[ok] - flight.position[ok], axis=1)
        rot = (Rotation.from_quat(p.quaternion[ok]).inv()
               * Rotation.from_quat(flight.quaternion[ok])).magnitude()
        return np.median(pos), np.median(rot)

    raw_pos, raw_rot = errors(poses)
    s_pos, s_rot = errors(smooth)
    assert s_pos < 0.75 * raw_pos and s_rot < 0.75 * raw_rot
    np.testing.assert_allclose(np.linalg.norm(smooth.quaternion[smooth.tracked], axis=1), 1.0)
    assert smooth_poses(poses, 100.0, 0.0) is poses
