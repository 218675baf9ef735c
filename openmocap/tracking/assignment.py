"""Gated one-to-one assignment: the global matching step of every tracker here.

Candidates are given sparsely, as ``(row, column, cost)`` triples that have
already passed a gate. A row that takes no column pays its own ``miss``
cost, so a pair is taken only when it beats leaving both sides free. The
solution minimises the total cost over the whole problem at once (no
first-come order):

- a row with one candidate column that no other row wants is matched
  directly (in steady-state tracking that is nearly every row; one compiled
  pass, :func:`split_contested`, and nothing more when none is contested);
- the contested rest is solved exactly by ``scipy.optimize.linear_sum_assignment``
  on the contested rows and columns only, with one "unmatched" column per row.

The cost is therefore linear in the number of candidates plus a cubic term
in the contested rows only.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.optimize import linear_sum_assignment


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
        Cost of leaving a row unmatched; a pair costing more is never taken.
    n_rows, n_cols : int
        Sizes of the two sides.

    Returns
    -------
    (matched rows, matched columns), int arrays of equal length.
    """
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    cols = np.ascontiguousarray(cols, dtype=np.int64)
    cost = np.ascontiguousarray(cost, dtype=np.float64)
    miss = np.array(np.broadcast_to(np.asarray(miss, dtype=np.float64), (n_rows,)))
    if len(rows) == 0:
        return np.empty(0, dtype=np.intp), np.empty(0, dtype=np.intp)
    kind = split_contested(rows, cols, cost, miss, n_rows, n_cols)
    alone = kind == 1
    contested = kind == 2
    if not contested.any():
        return rows[alone].astype(np.intp), cols[alone].astype(np.intp)
    if not np.isfinite(miss).all():  # "never unmatched": any pair beats no pair
        kept = cost[kind > 0]
        miss = np.where(np.isfinite(miss), miss, 2.0 * np.abs(kept).max(initial=0.0) + 1.0)
    out_rows, out_cols = rows[alone], cols[alone]
    r, c, w = rows[contested], cols[contested], cost[contested]
    row_ids, r_local = np.unique(r, return_inverse=True)
    col_ids, c_local = np.unique(c, return_inverse=True)
    k, m = len(row_ids), len(col_ids)
    big = float(miss[row_ids].sum() + w.sum() + 1.0)
    full = np.full((k, m + k), big)
    full[r_local, c_local] = w
    full[np.arange(k), m + np.arange(k)] = miss[row_ids]
    sr, sc = linear_sum_assignment(full)
    real = sc < m
    sr, sc = sr[real], sc[real]
    ok = full[sr, sc] < big
    out_rows = np.concatenate([out_rows, row_ids[sr[ok]]])
    out_cols = np.concatenate([out_cols, col_ids[sc[ok]]])
    return out_rows.astype(np.intp), out_cols.astype(np.intp)


@njit(cache=True, nogil=True)
def split_contested(rows: np.ndarray, cols: np.ndarray, cost: np.ndarray, miss: np.ndarray,
                    n_rows: int, n_cols: int) -> np.ndarray:
    """(k,) int8 per candidate pair: 0 when it costs no less than its row's ``miss``
    (dropped), 1 when its row and column have no other pair left, 2 when contested."""
    per_row = np.zeros(n_rows, np.int64)
    per_col = np.zeros(n_cols, np.int64)
    kind = np.zeros(len(rows), np.int8)
    for p in range(len(rows)):
        if cost[p] < miss[rows[p]]:
            kind[p] = 2
            per_row[rows[p]] += 1
            per_col[cols[p]] += 1
    for p in range(len(rows)):
        if kind[p] and per_row[rows[p]] == 1 and per_col[cols[p]] == 1:
            kind[p] = 1
    return kind
