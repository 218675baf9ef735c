"""Gated one-to-one assignment (tracking.assignment), against scipy's dense solver."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from openmocap.tracking.assignment import gated_assignment


def _dense_optimum(rows, cols, cost, miss, n_rows, n_cols) -> float:
    """Total cost of the best matching by scipy on the whole problem: one "unmatched"
    column per row, forbidden pairs priced out."""
    big = float(np.abs(cost).sum() + miss.sum() + 1.0)
    table = np.full((n_rows, n_cols + n_rows), big)
    table[rows, cols] = cost
    table[np.arange(n_rows), n_cols + np.arange(n_rows)] = miss
    r, c = linear_sum_assignment(table)
    return float(table[r, c].sum())


def _total(rows, cols, cost, miss, matched_rows, matched_cols) -> float:
    lookup = {(r, c): w for r, c, w in zip(rows.tolist(), cols.tolist(), cost.tolist(),
                                           strict=True)}
    taken = sum(lookup[(r, c)] for r, c in zip(matched_rows.tolist(), matched_cols.tolist(),
                                               strict=True))
    left = np.setdiff1d(np.arange(len(miss)), matched_rows)
    return taken + float(miss[left].sum())


@pytest.mark.parametrize("crowded", [False, True])
def test_reaches_the_optimum_of_the_whole_problem(crowded):
    rng = np.random.default_rng(3)
    for trial in range(200):
        n_rows, n_cols = (int(n) for n in rng.integers(1, 30, 2))
        k = int(rng.integers(0, n_rows * n_cols + 1)) if crowded else min(n_rows, n_cols)
        flat = rng.choice(n_rows * n_cols, size=k, replace=False)
        rows, cols = flat // n_cols, flat % n_cols
        cost = rng.uniform(-2.0, 5.0, k)
        miss = rng.uniform(0.0, 4.0, n_rows)
        r, c = gated_assignment(rows, cols, cost, miss, n_rows, n_cols)
        assert len(set(r.tolist())) == len(r) and len(set(c.tolist())) == len(c)
        assert {(a, b) for a, b in zip(r.tolist(), c.tolist(), strict=True)} <= set(
            zip(rows.tolist(), cols.tolist(), strict=True))
        assert _total(rows, cols, cost, miss, r, c) == pytest.approx(
            _dense_optimum(rows, cols, cost, miss, n_rows, n_cols), abs=1e-9), trial


def test_uncontested_pairs_first_in_their_order_then_the_rest_by_row():
    # Rows 3 and 0 have a column each to themselves; rows 1 and 2 want the same column.
    rows, cols = np.array([3, 2, 1, 0]), np.array([4, 1, 1, 0])
    r, c = gated_assignment(rows, cols, np.array([1.0, 0.5, 0.2, 1.0]), 10.0, 4, 5)
    assert r.tolist() == [3, 0, 1] and c.tolist() == [4, 0, 1]


def test_a_pair_dearer_than_its_miss_is_never_taken_and_inf_means_never_unmatched():
    r, _ = gated_assignment([0, 1], [0, 1], [5.0, 1.0], 4.0, 2, 2)
    assert r.tolist() == [1]
    # Never unmatched: both rows get a column even where one pair is expensive.
    r, c = gated_assignment([0, 0, 1], [0, 1, 0], [1.0, 50.0, 0.5], np.inf, 2, 2)
    assert sorted(zip(r.tolist(), c.tolist(), strict=True)) == [(0, 1), (1, 0)]
    r, c = gated_assignment([], [], [], 1.0, 3, 3)
    assert len(r) == len(c) == 0
