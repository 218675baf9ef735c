"""Gated one-to-one assignment: the global matching step of every tracker here.

Candidates are given sparsely, as ``(row, column, cost)`` triples that have
already passed a gate. A row that takes no column pays its own ``miss``
cost, so a pair is taken only when it beats leaving both sides free. The
solution minimises the total cost over the whole problem at once (no
first-come order):

- a row with one candidate column that no other row wants is matched
  directly (in steady-state tracking that is nearly every row; a compiled
  pass, :func:`~openmocap.tracking.tracks3d_kernels.split_contested`);
- the contested rest is solved exactly by ``scipy.optimize.linear_sum_assignment``
  on the contested rows and columns only, with one "unmatched" column per row.

The cost is therefore linear in the number of candidates plus a cubic term
in the contested rows only.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from openmocap.tracking.tracks3d_kernels import split_contested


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
    if not np.isfinite(miss).all():  # "never unmatched": any pair beats no pair
        kept = cost[kind > 0]
        miss = np.where(np.isfinite(miss), miss, 2.0 * np.abs(kept).max(initial=0.0) + 1.0)
    alone = kind == 1
    out_rows, out_cols = rows[alone], cols[alone]
    contested = kind == 2
    if contested.any():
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
