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
    full, cols, forbidden = _contested_problem(
        cost, contested, miss is not None, 0.0 if miss is None else float(miss)
    )
    r, c = linear_sum_assignment(full)
    return _feasible(full, forbidden, r, c, contested, cols)


@njit(cache=True, nogil=True)
def _contested_problem(cost, contested, with_miss, miss):
    """The contested rows' cost matrix for ``linear_sum_assignment``: their candidate
    columns, then (``with_miss``) one "unmatched" column per row at the cost ``miss``; a
    forbidden pair costs more than any feasible set of pairs and misses. Returns (matrix,
    the candidate columns' indices in ``cost``, the forbidden cost)."""
    k, n = contested.shape[0], cost.shape[1]
    wanted = np.zeros(n, dtype=np.bool_)
    total = 1.0
    for a in range(k):
        for j in range(n):
            value = cost[contested[a], j]
            if np.isfinite(value):
                wanted[j] = True
                total += value
    cols = np.flatnonzero(wanted)
    m = cols.shape[0]
    if with_miss:
        total += miss * k
    forbidden = total * (k + 1)
    full = np.full((k, m + (k if with_miss else 0)), forbidden)
    for a in range(k):
        for b in range(m):
            value = cost[contested[a], cols[b]]
            if np.isfinite(value):
                full[a, b] = value
        if with_miss:
            full[a, m + a] = miss
    return full, cols, forbidden


@njit(cache=True, nogil=True)
def _feasible(full, forbidden, r, c, contested, cols):
    """The solver's pairs that are real candidates: (rows, columns) of the original problem."""
    m = cols.shape[0]
    rows = np.empty(r.shape[0], dtype=np.intp)
    out = np.empty(r.shape[0], dtype=np.intp)
    k = 0
    for i in range(r.shape[0]):
        if c[i] < m and full[r[i], c[i]] < forbidden:
            rows[k] = contested[r[i]]
            out[k] = cols[c[i]]
            k += 1
    return rows[:k], out[:k]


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
