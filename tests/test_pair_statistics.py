"""The pair statistics naming rests on (labels/fit.py), against a plain reference: one pair
at a time, in the words of the docstrings."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from openmocap.labels.fit import Expectation, candidate_scores, pair_row, robust_statistics


def markers(seed: int, frames: int, k: int, missing: float) -> np.ndarray:
    """(frames, k, 3) mm of markers wandering about, some missing (all 3 coordinates NaN)."""
    rng = np.random.default_rng(seed)
    xyz = rng.normal(scale=300.0, size=(frames, k, 3)) + rng.normal(scale=20.0, size=(1, k, 3))
    xyz[rng.random((frames, k)) < missing] = np.nan
    return xyz


def nearest_rank(values: np.ndarray, q: float) -> float:
    return float(np.sort(values)[int(np.round(q * (len(values) - 1)))])


def largest_range(v: np.ndarray) -> float:
    """The largest range of a coordinate of ``v`` (n, 3), 0 for none."""
    return float((v.max(axis=0) - v.min(axis=0)).max()) if len(v) else 0.0


def reference(xyz: np.ndarray) -> tuple[np.ndarray, ...]:
    """:func:`robust_statistics` of every frame, pair by pair."""
    K = xyz.shape[1]
    seen = np.isfinite(xyz).all(axis=2)
    n = np.zeros((K, K), np.int64)
    med, spread, low, high = (np.full((K, K), np.nan) for _ in range(4))
    moved, travel = np.zeros((K, K)), np.zeros((K, K))
    for a in range(K):
        n[a, a] = seen[:, a].sum()
        for b in range(K):
            both = seen[:, a] & seen[:, b]
            if a == b or not both.any():
                continue
            n[a, b] = both.sum()
            d = np.linalg.norm(xyz[both, a] - xyz[both, b], axis=1)
            med[a, b] = nearest_rank(d, 0.5)
            spread[a, b] = (nearest_rank(d, 0.95) - nearest_rank(d, 0.05)) / 3.29
            low[a, b], high[a, b] = nearest_rank(d, 0.01), nearest_rank(d, 0.99)
            moved[a, b] = largest_range(xyz[both, a] - xyz[both, b])
            travel[a, b] = min(largest_range(xyz[both, a]), largest_range(xyz[both, b]))
    return n, med, spread, low, high, moved, travel


@pytest.mark.parametrize(("seed", "frames", "k", "missing"), [
    (0, 200, 28, 0.2), (1, 1, 5, 0.0), (2, 60, 7, 0.9), (3, 300, 12, 0.5), (4, 0, 3, 0.0),
])
def test_pair_statistics_are_the_reference_ones(seed: int, frames: int, k: int,
                                                missing: float) -> None:
    xyz = markers(seed, frames, k, missing)
    for got, want in zip(robust_statistics(xyz), reference(xyz), strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    seen = np.isfinite(xyz).all(axis=2)
    rng = np.random.default_rng(seed)
    for a in range(k):
        rows = seen[:, a] & (rng.random(frames) < 0.7)
        n, med, spread, low, high, moved, travel = pair_row(xyz, a, rows)
        want = reference(xyz[rows])
        for got, expected in zip((n, med, spread, low, high, moved), want, strict=False):
            np.testing.assert_allclose(got, expected[a], rtol=0, atol=1e-9)
        for b in np.flatnonzero(n[:] > 0):  # pair_row's travel is a's own
            if b != a:
                both = rows & seen[:, b]
                assert travel[b] == pytest.approx(largest_range(xyz[both, a]), abs=1e-9)


def test_long_takes_are_sampled_evenly() -> None:
    xyz = markers(5, 3000, 4, 0.1)
    for got, want in zip(robust_statistics(xyz, max_frames=500), reference(xyz[::6]),
                         strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_candidate_scores_say_nothing_of_partners_never_seen_and_raise_no_warning() -> None:
    xyz = markers(6, 40, 6, 0.3)
    expect = Expectation.of_table(xyz)
    track = xyz[:12, 0].copy()
    named = xyz[:12].copy()
    named[:, 0] = np.nan
    named[:, 3] = np.nan  # never seen beside the track
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fit, total, outside, turned, steady = candidate_scores(track, named, expect.rows(
            np.arange(6)))
    seen = np.isfinite(track).all(axis=1)[:, None] & np.isfinite(named).all(axis=2)
    assert turned[3] == 0 and steady[3] == np.inf
    assert (total[:, 3] == 0).all()
    for b in (1, 2, 4, 5):
        d = np.linalg.norm(track[seen[:, b]] - named[seen[:, b], b], axis=1)
        assert steady[b] == pytest.approx(np.std(d))
        rel = track[seen[:, b]] - named[seen[:, b], b]
        assert turned[b] == pytest.approx(largest_range(rel))
