"""Gated one-to-one assignment: the global matching step of every tracker here (and of
cross-camera correspondence, whose kernels call :func:`match_pairs` directly).

Candidates are given sparsely, as ``(row, column, cost)`` triples that have
already passed a gate. A row that takes no column pays its own ``miss``
cost, so a pair is taken only when it beats leaving both sides free. The
solution minimises the total cost over the whole problem at once (no
first-come order), in one compiled pass:

- a row with one candidate column that no other row wants is matched
  directly (in steady-state tracking that is nearly every row);
- each connected component of the contested rest is solved exactly by the
  Hungarian method on its rows and columns, with one "unmatched" column per
  row -- the optimum of the whole problem, since components do not interact.

The cost is therefore linear in the number of candidates plus a cubic term
in the rows of each contested component only.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from openmocap.tracking.threshold import union_find_root, union_sets

_kernel = njit(cache=True, nogil=True, error_model="numpy")


def gated_assignment(
    rows: np.ndarray, cols: np.ndarray, cost: np.ndarray, miss: np.ndarray | float,
    n_rows: int, n_cols: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-cost matching of candidate pairs.

    Parameters
    ----------
    rows, cols : (k,) int
        The candidate pairs (each pair at most once).
    cost : (k,) float
        Cost of each pair.
    miss : float or (n_rows,) float
        Cost of leaving a row unmatched (inf: never, if it has a candidate); a pair
        costing more is never taken.
    n_rows, n_cols : int
        Sizes of the two sides.

    Returns
    -------
    (matched rows, matched columns), int arrays of equal length: the uncontested pairs in
    the order given, then the others by row.
    """
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    if len(rows) == 0:
        return np.empty(0, dtype=np.intp), np.empty(0, dtype=np.intp)
    cols = np.ascontiguousarray(cols, dtype=np.int64)
    cost = np.ascontiguousarray(cost, dtype=np.float64)
    if np.ndim(miss) == 0:
        miss = np.full(n_rows, float(miss))
    else:  # a copy: contiguous and writable, as the kernel is compiled for
        miss = np.array(np.broadcast_to(miss, (n_rows,)), dtype=np.float64)
    out_rows, out_cols = match_pairs(rows, cols, cost, miss, n_rows, n_cols)
    return out_rows.astype(np.intp), out_cols.astype(np.intp)


@_kernel
def match_pairs(rows: np.ndarray, cols: np.ndarray, cost: np.ndarray, miss: np.ndarray,
                n_rows: int, n_cols: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`gated_assignment` on (k,) int64 ``rows``, ``cols``, (k,) ``cost`` and
    (n_rows,) ``miss``, for kernels: (matched rows, matched columns)."""
    k = len(rows)
    per_row = np.zeros(n_rows, np.int64)
    per_col = np.zeros(n_cols, np.int64)
    keep = np.zeros(k, np.bool_)
    largest = 0.0
    for e in range(k):
        if cost[e] < miss[rows[e]]:
            keep[e] = True
            per_row[rows[e]] += 1
            per_col[cols[e]] += 1
            largest = max(largest, abs(cost[e]))
    out_rows = np.empty(min(n_rows, n_cols), np.int64)
    out_cols = np.empty(min(n_rows, n_cols), np.int64)
    n_out = 0
    contested = 0
    for e in range(k):
        if keep[e]:
            if per_row[rows[e]] == 1 and per_col[cols[e]] == 1:
                out_rows[n_out], out_cols[n_out] = rows[e], cols[e]
                n_out += 1
            else:
                contested += 1
    if contested == 0:
        return out_rows[:n_out], out_cols[:n_out]
    # Components over rows (0..n_rows) and columns (n_rows..): union-find.
    parent = np.arange(n_rows + n_cols)
    edges = np.empty(contested, np.int64)
    n = 0
    for e in range(k):
        if keep[e] and not (per_row[rows[e]] == 1 and per_col[cols[e]] == 1):
            edges[n] = e
            n += 1
            union_sets(parent, rows[e], n_rows + cols[e])
    root = np.empty(contested, np.int64)
    for i in range(contested):
        root[i] = union_find_root(parent, rows[edges[i]])
    order = np.argsort(root, kind="mergesort")
    local = np.full(n_rows + n_cols, -1, np.int64)
    match = np.full(n_rows, -1, np.int64)
    i = 0
    while i < contested:
        j = i
        while j < contested and root[order[j]] == root[order[i]]:
            j += 1
        # Component edges order[i:j]: number its rows and columns. A row that may never
        # stay unmatched pays more for it than any pair costs.
        nr = nc = 0
        big = 1.0
        for q in range(i, j):
            e = edges[order[q]]
            if local[rows[e]] < 0:
                local[rows[e]] = nr
                nr += 1
                big += _miss(miss, rows[e], largest)
            if local[n_rows + cols[e]] < 0:
                local[n_rows + cols[e]] = nc
                nc += 1
            big += abs(cost[e])
        table = np.full((nr, nc + nr), big)
        row_of = np.empty(nr, np.int64)
        col_of = np.empty(nc, np.int64)
        for q in range(i, j):
            e = edges[order[q]]
            a, b = local[rows[e]], local[n_rows + cols[e]]
            table[a, b] = cost[e]
            table[a, nc + a] = _miss(miss, rows[e], largest)
            row_of[a], col_of[b] = rows[e], cols[e]
        chosen = _hungarian(table)
        for a in range(nr):
            b = chosen[a]
            if b < nc and table[a, b] < big:
                match[row_of[a]] = col_of[b]
        for q in range(i, j):
            e = edges[order[q]]
            local[rows[e]] = -1
            local[n_rows + cols[e]] = -1
        i = j
    for r in range(n_rows):
        if match[r] >= 0:
            out_rows[n_out], out_cols[n_out] = r, match[r]
            n_out += 1
    return out_rows[:n_out], out_cols[:n_out]


@_kernel
def _miss(miss: np.ndarray, row: int, largest: float) -> float:
    return miss[row] if np.isfinite(miss[row]) else 2.0 * largest + 1.0


@_kernel
def _hungarian(cost):
    """Minimum-cost assignment of every row of ``cost`` (n, m), n <= m: column per row."""
    n, m = cost.shape
    u = np.zeros(n + 1)
    v = np.zeros(m + 1)
    p = np.zeros(m + 1, np.int64)
    way = np.zeros(m + 1, np.int64)
    minv = np.empty(m + 1)
    done = np.empty(m + 1, np.bool_)
    for i in range(1, n + 1):
        p[0] = i
        j0 = 0
        for j in range(m + 1):
            minv[j] = np.inf
            done[j] = False
        while True:
            done[j0] = True
            i0 = p[j0]
            delta = np.inf
            j1 = 0
            for j in range(1, m + 1):
                if not done[j]:
                    cur = cost[i0 - 1, j - 1] - u[i0] - v[j]
                    if cur < minv[j]:
                        minv[j] = cur
                        way[j] = j0
                    if minv[j] < delta:
                        delta = minv[j]
                        j1 = j
            for j in range(m + 1):
                if done[j]:
                    u[p[j]] += delta
                    v[j] -= delta
                else:
                    minv[j] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while j0 != 0:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
    out = np.full(n, -1, np.int64)
    for j in range(1, m + 1):
        if p[j] != 0:
            out[p[j] - 1] = j - 1
    return out
