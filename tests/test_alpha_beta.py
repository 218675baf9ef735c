"""The per-camera alpha-beta tracker: prediction, gated global matching, coasting, holding."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from openmocap.settings import TrackingSettings
from openmocap.synthetic.render import render_markers
from openmocap.tracking.alpha_beta import AlphaBetaTracker
from openmocap.tracking.threshold import ThresholdDetector
from openmocap.types import POIs, Tracked2D

DT = 0.01


def pois(*xy: tuple[float, float]) -> POIs:
    return POIs(np.array(xy, dtype=np.float64).reshape(-1, 2), np.full(len(xy), 9))


def tracker(gate_pct: float = 5.0, alpha: float = 1.0, beta: float = 0.8, **kw) -> AlphaBetaTracker:
    settings = TrackingSettings(alpha=alpha, beta=beta, gate_pct=gate_pct)
    return AlphaBetaTracker(settings, (640, 480), **kw)  # gate 5 % of 800 px = 40 px


def test_constant_velocity_target_converges() -> None:
    t = tracker()
    velocity = np.array([300.0, -120.0])  # px/s: 3 px and 1.2 px a frame
    start = np.array([100.0, 300.0])
    t.start(["A"], start[None], DT)
    for k in range(1, 60):
        truth = start + velocity * DT * k
        out = t.update(pois(tuple(truth)))
        assert out.measured.tolist() == [True]
        np.testing.assert_allclose(out.xy[0], truth)
    np.testing.assert_allclose(t.velocity[0], velocity, rtol=1e-9)
    # The prediction is now where the target will be.
    np.testing.assert_allclose(t.position[0] + DT * t.velocity[0], start + velocity * DT * 60)


def test_velocity_error_shrinks_by_one_minus_beta_each_frame() -> None:
    t = tracker()
    t.start(["A"], np.array([[10.0, 10.0]]), DT)
    errors = []
    for k in range(1, 8):
        t.update(pois((10.0 + 2.0 * k, 10.0)))
        errors.append(200.0 - t.velocity[0, 0])
    np.testing.assert_allclose(np.array(errors[1:]) / errors[:-1], 0.2, rtol=1e-9)


def test_noise_free_with_beta_one_is_exact_after_one_frame() -> None:
    t = tracker(beta=1.0)
    start = np.array([[50.0, 60.0], [400.0, 200.0]])
    velocity = np.array([[150.0, 75.0], [-90.0, 210.0]])
    t.start(["A", "B"], start, DT)
    for k in range(1, 30):
        truth = start + velocity * DT * k
        out = t.update(POIs(truth[::-1], np.ones(2)))  # detections in any order
        np.testing.assert_array_equal(out.xy, truth)
        np.testing.assert_allclose(t.velocity, velocity, rtol=1e-9)


def test_alpha_below_one_smooths_the_state_but_reports_the_detection() -> None:
    t = tracker(alpha=0.5, beta=0.1)
    t.start(["A"], np.array([[100.0, 100.0]]), DT)
    out = t.update(pois((104.0, 100.0)))
    np.testing.assert_array_equal(out.xy[0], [104.0, 100.0])
    np.testing.assert_allclose(t.position[0], [102.0, 100.0])
    np.testing.assert_allclose(t.velocity[0], [0.1 / DT * 4.0, 0.0])


def test_coasts_through_a_three_frame_gap_then_reacquires() -> None:
    t = tracker(beta=1.0)
    t.start(["A"], np.array([[100.0, 100.0]]), DT)
    for k in range(1, 5):
        t.update(pois((100.0 + 5.0 * k, 100.0)))  # 500 px/s
    for k in range(5, 8):
        out = t.update(POIs.empty())
        assert out.measured.tolist() == [False]
        np.testing.assert_allclose(out.xy[0], [100.0 + 5.0 * k, 100.0])
        assert t.coasting_frames.tolist() == [k - 4]
    out = t.update(pois((140.0, 100.0), (300.0, 300.0)))
    assert out.measured.tolist() == [True]
    np.testing.assert_array_equal(out.xy[0], [140.0, 100.0])
    assert t.coasting_frames.tolist() == [0]


def test_detection_outside_the_gate_is_not_taken() -> None:
    t = tracker()
    t.start(["A"], np.array([[100.0, 100.0]]), DT)
    out = t.update(pois((141.0, 100.0)))  # gate 40 px
    assert out.measured.tolist() == [False]
    np.testing.assert_array_equal(out.xy[0], [100.0, 100.0])
    out = t.update(pois((139.0, 100.0)))
    assert out.measured.tolist() == [True]


def test_two_labels_near_one_detection_only_one_gets_it() -> None:
    t = tracker()
    t.start(["A", "B"], np.array([[100.0, 100.0], [106.0, 100.0]]), DT)
    out = t.update(pois((104.0, 100.0)))
    assert out.measured.tolist() == [False, True]
    np.testing.assert_array_equal(out.xy, [[100.0, 100.0], [104.0, 100.0]])


def test_assignment_is_global_not_greedy() -> None:
    # Greedy nearest-first would give B the detection at 103 and leave A to the far one;
    # the global assignment keeps both within their gates at the smallest total cost.
    t = tracker()
    t.start(["A", "B"], np.array([[100.0, 100.0], [104.0, 100.0]]), DT)
    out = t.update(pois((103.0, 100.0), (135.0, 100.0)))
    assert out.measured.tolist() == [True, True]
    np.testing.assert_array_equal(out.xy, [[103.0, 100.0], [135.0, 100.0]])


def test_assignment_cost_is_the_global_optimum_in_crowds() -> None:
    # Reference: the whole gated problem in one solver call, every label with an
    # "unmatched" option costing the gate squared.
    rng = np.random.default_rng(8)
    t = tracker()
    gate2 = t.gate**2
    for _ in range(40):
        m, n = rng.integers(1, 25, 2)
        centre = rng.uniform(100, 500, 2)
        labels_xy = centre + rng.normal(0, 30, (m, 2))
        found = centre + rng.normal(0, 30, (n, 2))
        t.start([str(i) for i in range(m)], labels_xy, DT)
        out = t.update(POIs(found, np.ones(n)))
        d2 = ((labels_xy[:, None] - found[None]) ** 2).sum(axis=2)
        matched = out.measured
        which = np.argmin(np.abs(out.xy[matched][:, None] - found[None]).sum(axis=2), axis=1)
        assert len(set(which.tolist())) == len(which)  # no detection taken twice
        got = d2[np.flatnonzero(matched), which].sum() + gate2 * (~matched).sum()
        full = np.full((m, n + m), 1e12)
        full[:, :n] = np.where(d2 <= gate2, d2, 1e12)
        full[np.arange(m), n + np.arange(m)] = gate2
        r, c = linear_sum_assignment(full)
        assert got == pytest.approx(full[r, c].sum(), rel=1e-12)


def test_crossing_markers_keep_their_identities() -> None:
    # An X: both move 4 px a frame along the diagonals and pass within 1 px of each other,
    # where the detection nearest to each last position belongs to the other marker.
    t = tracker()
    a0, b0 = np.array([100.0, 100.0]), np.array([100.0, 301.0])
    va, vb = np.array([400.0, 400.0]), np.array([400.0, -400.0])
    t.start(["A", "B"], np.stack([a0, b0]), DT)
    rng = np.random.default_rng(0)
    for k in range(1, 50):
        truth = np.stack([a0 + va * DT * k, b0 + vb * DT * k])
        seen = truth + rng.normal(0, 0.05, truth.shape)
        out = t.update(POIs(seen[::-1], np.ones(2)))
        assert out.measured.all()
        np.testing.assert_array_equal(out.xy, seen)
    assert out.xy[0, 1] > out.xy[1, 1]  # they did cross


def test_labels_unseen_at_the_start_stay_unmeasured() -> None:
    t = tracker()
    t.start(["A", "B"], np.array([[100.0, 100.0], [np.nan, np.nan]]), DT)
    for _ in range(3):
        out = t.update(pois((100.0, 100.0), (200.0, 200.0)))
        assert out.measured.tolist() == [True, False]
        assert np.isnan(out.xy[1]).all()


def test_long_coast_holds_position_and_restarts_on_reacquisition() -> None:
    t = tracker(hold_after=0.05)  # five frames at 100 Hz
    t.start(["A"], np.array([[100.0, 100.0]]), DT)
    for k in range(1, 40):
        t.update(pois((100.0 + 2.0 * k, 100.0)))  # 200 px/s, converged
    last = 178.0
    positions = [t.update(POIs.empty()).xy[0, 0] for _ in range(12)]
    np.testing.assert_allclose(positions[:5], last + 2.0 * np.arange(1, 6), rtol=1e-6)
    np.testing.assert_allclose(positions[5:], positions[4])  # held where it was going
    np.testing.assert_array_equal(t.velocity[0], [0.0, 0.0])
    out = t.update(pois((positions[4] + 30.0, 100.0)))
    assert out.measured.tolist() == [True]
    np.testing.assert_array_equal(t.velocity[0], [0.0, 0.0])  # restarted, no velocity jump
    np.testing.assert_allclose(t.position[0], [positions[4] + 30.0, 100.0])


def test_default_hold_is_half_a_second() -> None:
    t = tracker()
    t.start(["A"], np.array([[100.0, 100.0]]), 1 / 50)
    t.update(pois((101.0, 100.0)))
    xs = [t.update(POIs.empty()).xy[0, 0] for _ in range(40)]
    assert np.all(np.diff(xs[:25]) > 0) and np.all(np.diff(xs[25:]) == 0)


def test_correct_restarts_or_coasts_labels_where_the_rig_puts_them() -> None:
    t = tracker(beta=1.0)
    t.start(["A", "B", "C"], np.array([[100.0, 100.0], [300.0, 300.0], [np.nan, np.nan]]), DT)
    t.update(pois((103.0, 100.0), (300.0, 303.0)))
    # A is put on another detection (measured), C (never seen) on a projection (coasting).
    t.correct(np.array([0, 2]), np.array([[150.0, 150.0], [400.0, 50.0]]), measured=True)
    np.testing.assert_array_equal(t.velocity[[0, 2]], 0.0)
    out = t.update(pois((151.0, 150.0), (300.0, 306.0), (401.0, 52.0)))
    assert out.measured.tolist() == [True, True, True]
    np.testing.assert_array_equal(out.xy, [[151.0, 150.0], [300.0, 306.0], [401.0, 52.0]])
    t.correct(np.array([1]), np.array([[320.0, 320.0]]), measured=False)
    for _ in range(3):
        out = t.update(POIs.empty())
        np.testing.assert_array_equal(out.xy[1], [320.0, 320.0])  # holds at the projection
    out = t.update(pois((330.0, 322.0)))
    assert out.measured.tolist() == [False, True, False]
    np.testing.assert_array_equal(t.velocity[1], 0.0)  # found again: the filter restarts
    with pytest.raises(ValueError, match=r"\(1, 2\)"):
        t.correct(np.array([1]), np.zeros((2, 2)), measured=True)


def test_empty_frames_and_no_labels() -> None:
    t = tracker()
    t.start([], np.empty((0, 2)), DT)
    out = t.update(pois((1.0, 2.0)))
    assert isinstance(out, Tracked2D) and out.labels == [] and out.xy.shape == (0, 2)
    t.start(["A"], np.array([[5.0, 5.0]]), DT)
    out = t.update(POIs.empty())
    assert out.labels == ["A"] and out.measured.tolist() == [False]


def test_bad_start_arguments_raise() -> None:
    t = tracker()
    with pytest.raises(ValueError, match=r"\(2, 2\)"):
        t.start(["A", "B"], np.zeros((3, 2)), DT)
    with pytest.raises(ValueError, match="dt"):
        t.start(["A"], np.zeros((1, 2)), 0.0)
    with pytest.raises(ValueError, match="hold_after"):
        tracker(hold_after=-1.0)


def test_tracks_rendered_markers_through_detection() -> None:
    rng = np.random.default_rng(3)
    n, frames = 8, 60
    centre = rng.uniform([150, 150], [490, 330], (n, 2))
    phase = rng.uniform(0, 2 * np.pi, n)
    radius = rng.uniform(2.0, 6.0, n)

    def truth(k: int) -> np.ndarray:
        angle = phase + 2 * np.pi * 0.8 * k * DT  # 0.8 turns a second on a 40 px circle
        return centre + 40.0 * np.column_stack([np.cos(angle), np.sin(angle)])

    detector = ThresholdDetector()
    t = AlphaBetaTracker(TrackingSettings(gate_pct=1.0), (640, 480))  # gate 8 px
    labels = [f"M{i}" for i in range(n)]
    t.start(labels, truth(0), DT)
    for k in range(1, frames):
        image = render_markers((640, 480), truth(k), radius, rng)
        out = t.update(detector.detect(image))
        assert out.labels == labels
        assert out.measured.all()
        assert np.abs(out.xy - truth(k)).max() < 0.2
