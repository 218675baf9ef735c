"""Gated one-to-one pairing of 2D targets (predictions, projections) with 2D points (POIs).

Every target may take one point within ``gate`` pixels of it, every point goes
to one target at most, and the pairing minimises the total cost over all
targets at once (no first-come order). One compiled pass over the ``(m, n)``
distances lists the pairs inside the gate, and
:func:`~openmocap.tracking.assignment.gated_assignment` matches them: ``O(m n)``
distance tests plus a cubic term in the contested targets only.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from openmocap.tracking.assignment import gated_assignment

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
    (target rows, point rows) : int arrays of equal length, each target and each
        point at most once.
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
    rows, cols, cost = _candidates(targets, points, float(gate), allowed, squared)
    if miss is None:  # a miss dearer than all pairs together: one pair more always wins
        miss = float(cost.sum()) + 1.0
    return gated_assignment(rows, cols, cost, float(miss), len(targets), len(points))


@njit(cache=True, nogil=True)
def _candidates(targets, points, gate, allowed, squared):
    """The (target, point, cost) triples inside the gate and ``allowed``, target-major."""
    m, n = targets.shape[0], points.shape[0]
    rows = np.empty(m * n, dtype=np.int64)
    cols = np.empty(m * n, dtype=np.int64)
    cost = np.empty(m * n)
    k = 0
    gate2 = gate * gate
    for i in range(m):
        tx, ty = targets[i, 0], targets[i, 1]
        if not (np.isfinite(tx) and np.isfinite(ty)):
            continue
        for j in range(n):
            dx, dy = points[j, 0] - tx, points[j, 1] - ty
            d2 = dx * dx + dy * dy
            if d2 <= gate2 and allowed[i, j]:
                rows[k], cols[k] = i, j
                cost[k] = d2 if squared else np.sqrt(d2)
                k += 1
    return rows[:k], cols[:k], cost[:k]
