"""Gated one-to-one pairing of 2D targets (predictions, projections) with 2D points (POIs).

Every target may take one point within ``gate`` pixels of it, every point goes
to one target at most, and the pairing minimises the total cost over all
targets at once (no first-come order). In steady-state tracking nearly every
target has one point in its gate that no other target wants; those pairs are
found by one compiled pass over the ``(m, n)`` distances, and only the
contested few go to ``scipy.optimize.linear_sum_assignment``. The cost is
``O(m n)`` distance tests plus a cubic term in the contested targets only.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.optimize import linear_sum_assignment

_EMPTY = np.empty(0, dtype=np.intp)


def gated_pairs(
    targets: np.ndarray,
    points: np.ndarray,
    gate: float,
    *,
    squared: bool = True,
    miss: float | None = None,
    allowed: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-cost one-to-one pairs of ``targets`` (m, 2) and ``points`` (n, 2), px.

    A pair is allowed when the two are within ``gate`` px (and ``allowed[i, j]``,
    an ``(m, n)`` bool mask, if given); NaN targets take nothing. Its cost is
    the squared distance (``squared``) or the distance. ``miss`` is the cost of
    leaving a target unpaired: a contested pair is taken only if it beats
    leaving both free. With ``miss=None`` as many targets as possible are
    paired, at the least total cost among those pairings.

    Returns
    -------
    (target rows, point rows) : int arrays of equal length, unique targets first
        and then the contested ones, each target and each point at most once.
    """
    targets = np.ascontiguousarray(targets, dtype=np.float64).reshape(-1, 2)
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    if len(targets) == 0 or len(points) == 0:
        return _EMPTY, _EMPTY
    if allowed is None:
        allowed = np.ones((len(targets), len(points)), dtype=np.bool_)
    else:
        allowed = np.ascontiguousarray(allowed, dtype=np.bool_)
        if allowed.shape != (len(targets), len(points)):
            raise ValueError(
                f"allowed must be ({len(targets)}, {len(points)}), got shape {allowed.shape}"
            )
    cost, rows, cols, contested = _gate(targets, points, float(gate), allowed, squared)
    if len(contested) == 0:
        return rows, cols
    r, c = _solve_contested(cost, contested, miss)
    return np.concatenate([rows, r]), np.concatenate([cols, c])


def _solve_contested(
    cost: np.ndarray, contested: np.ndarray, miss: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """The exact assignment of the contested rows of ``cost`` (inf outside the gate)."""
    sub = cost[contested]
    cols = np.flatnonzero(np.isfinite(sub).any(axis=0))
    sub = sub[:, cols]
    inside = np.isfinite(sub)
    k = len(contested)
    # A forbidden pair costs more than any feasible set of pairs and misses.
    finite = np.where(inside, sub, 0.0)
    forbidden = (finite.sum() + (0.0 if miss is None else miss * k) + 1.0) * (k + 1)
    full = np.where(inside, sub, forbidden)
    if miss is not None:
        unmatched = np.full((k, k), forbidden)
        unmatched[np.arange(k), np.arange(k)] = miss
        full = np.concatenate([full, unmatched], axis=1)
    r, c = linear_sum_assignment(full)
    real = c < len(cols)
    r, c = r[real], c[real]
    keep = inside[r, c]
    return contested[r[keep]], cols[c[keep]]


@njit(cache=True, nogil=True)
def _gate(targets, points, gate, allowed, squared):
    """Costs inside the gate ((m, n), inf outside), the uncontested pairs (rows, cols), and
    the contested rows (candidates, but not exactly one that nobody else wants)."""
    m, n = targets.shape[0], points.shape[0]
    cost = np.full((m, n), np.inf)
    per_row = np.zeros(m, dtype=np.intp)
    per_col = np.zeros(n, dtype=np.intp)
    only = np.full(m, -1, dtype=np.intp)
    gate2 = gate * gate
    for i in range(m):
        tx, ty = targets[i, 0], targets[i, 1]
        if not (np.isfinite(tx) and np.isfinite(ty)):
            continue
        for j in range(n):
            dx, dy = points[j, 0] - tx, points[j, 1] - ty
            d2 = dx * dx + dy * dy
            if d2 <= gate2 and allowed[i, j]:
                cost[i, j] = d2 if squared else np.sqrt(d2)
                per_row[i] += 1
                per_col[j] += 1
                only[i] = j
    n_alone = 0
    n_contested = 0
    for i in range(m):
        if per_row[i] == 1 and per_col[only[i]] == 1:
            n_alone += 1
        elif per_row[i] > 0:
            n_contested += 1
    rows = np.empty(n_alone, dtype=np.intp)
    cols = np.empty(n_alone, dtype=np.intp)
    contested = np.empty(n_contested, dtype=np.intp)
    a = 0
    b = 0
    for i in range(m):
        if per_row[i] == 1 and per_col[only[i]] == 1:
            rows[a] = i
            cols[a] = only[i]
            a += 1
        elif per_row[i] > 0:
            contested[b] = i
            b += 1
    return cost, rows, cols, contested
