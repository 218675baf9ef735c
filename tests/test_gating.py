"""Gated pairing: the fast path plus the contested solve equals the full assignment."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from openmocap.tracking.gating import gated_pairs

BIG = 1e9


def _optimum(cost: np.ndarray, inside: np.ndarray, miss: float | None) -> tuple[int, float]:
    """(pairs, total cost) of the whole problem solved at once, the reference."""
    m, n = cost.shape
    if miss is None:  # as many pairs as possible, then the least cost
        rows, cols = linear_sum_assignment(np.where(inside, cost, BIG))
        keep = inside[rows, cols]
        return int(keep.sum()), float(cost[rows[keep], cols[keep]].sum())
    full = np.full((m, n + m), BIG)
    full[:, :n] = np.where(inside, cost, BIG)
    full[np.arange(m), n + np.arange(m)] = miss
    rows, cols = linear_sum_assignment(full)
    return int((cols < n).sum()), float(full[rows, cols].sum())


@pytest.mark.parametrize("with_miss", [False, True])
def test_pairs_are_the_global_optimum(with_miss: bool) -> None:
    rng = np.random.default_rng(7)
    contested = 0
    for _ in range(600):
        m, n = int(rng.integers(1, 9)), int(rng.integers(1, 9))
        targets = rng.uniform(0, 50, (m, 2))
        points = rng.uniform(0, 50, (n, 2))
        if rng.random() < 0.2:
            targets[0] = np.nan  # a label never seen takes nothing
        gate = float(rng.uniform(5, 30))
        miss = gate * gate if with_miss else None
        rows, cols = gated_pairs(targets, points, gate, squared=with_miss, miss=miss)
        assert len(set(rows.tolist())) == len(rows) and len(set(cols.tolist())) == len(cols)
        distance = np.linalg.norm(targets[:, None] - points[None], axis=2)
        inside = distance <= gate
        assert inside[rows, cols].all()
        cost = distance**2 if with_miss else distance
        pairs, total = _optimum(np.nan_to_num(cost, nan=BIG), inside, miss)
        got = float(cost[rows, cols].sum())
        if with_miss:
            got += miss * (m - len(rows))
        else:
            assert len(rows) == pairs
        assert got == pytest.approx(total, abs=1e-6)
        contested += bool((inside.sum(axis=0) > 1).any())  # a point two targets want
    assert contested > 100  # the contested path ran, not only the unique pairs


def test_allowed_mask_and_empty_inputs() -> None:
    targets = np.array([[0.0, 0.0], [10.0, 0.0]])
    points = np.array([[1.0, 0.0], [9.0, 0.0]])
    allowed = np.array([[False, True], [True, True]])
    rows, cols = gated_pairs(targets, points, 20.0, allowed=allowed)
    assert dict(zip(rows.tolist(), cols.tolist(), strict=True)) == {0: 1, 1: 0}
    assert gated_pairs(np.empty((0, 2)), points, 5.0)[0].size == 0
    assert gated_pairs(targets, np.empty((0, 2)), 5.0)[1].size == 0
    with pytest.raises(ValueError, match="allowed must be"):
        gated_pairs(targets, points, 5.0, allowed=np.ones((3, 2), dtype=bool))
