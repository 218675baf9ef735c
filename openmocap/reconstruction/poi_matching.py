"""Compiled kernels of cross-camera correspondence: one frame's POIs -> 3D points.

:func:`match_frame` is the whole of
:meth:`~openmocap.reconstruction.correspondence.Correspondence.find` (the
method is described there) as one numba kernel (``nogil``: other cameras'
threads run while it does), on packed arrays: the POIs of all cameras one
after the other, camera ``c``'s at rows ``offset[c]:offset[c + 1]``, a POI
named by that global row. The geometry is the same as the numpy reference
it replaces: the linear, depth-weighted triangulation of
:mod:`~openmocap.reconstruction.triangulation`, the full camera model for
reprojection, Newton's method for undistortion.

Lookups "which POIs of camera c lie within r px of (u, v)" go through each
camera's POIs sorted by x (a binary search for the x range, then a test of
the few inside), so they cost ``log n`` plus the POIs near the point, not n.

Global assignment: :func:`~openmocap.tracking.assignment.match_pairs`, the
trackers' own (uncontested pairs taken directly, each contested component
solved exactly).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from openmocap.reconstruction.triangulation import project_pixel, undistort_pixel
from openmocap.tracking.assignment import match_pairs
from openmocap.tracking.threshold import union_find_root, union_sets

_kernel = njit(cache=True, nogil=True, error_model="numpy")

# Indices into the parameter vector of :func:`match_frame`.
EPIPOLAR_PX, REPROJECTION_PX, MERGE, SEPARATION, MERGED_PX, MERGED_AREA, TWO_CAMERA_PX, \
    MIN_CAMERAS, TWO_CAMERA, LONE_MARGIN, MM_PER_UNIT, STEP_TOLERANCE = range(12)
N_PARAMETERS = 12

_UNDISTORT_ITERATIONS = 20
_UNDISTORT_TOLERANCE_PX = 1e-6


# --- camera model -------------------------------------------------------------------------


@_kernel
def _undistort(xy, camera, K, dist, step_tolerance, normal):
    """Distorted pixels (n, 2) of cameras ``camera`` (n,) -> normalised coordinates ``normal``
    (n, 2), as :func:`~openmocap.reconstruction.triangulation.undistort_points` (NaN where the
    distortion cannot be inverted)."""
    for g in range(len(xy)):
        normal[g, 0], normal[g, 1] = undistort_pixel(
            K, dist, camera[g], xy[g, 0], xy[g, 1], _UNDISTORT_ITERATIONS,
            _UNDISTORT_TOLERANCE_PX, step_tolerance,
        )


# --- small building blocks (plain loops: numba compiles these quickly) ----------------------


@_kernel
def _argsort(keys):
    """Stable ascending order of ``keys`` (n,) float64, no NaN (bottom-up merge sort)."""
    n = len(keys)
    a = np.empty(n, np.int64)
    b = np.empty(n, np.int64)
    for i in range(n):
        a[i] = i
    width = 1
    while width < n:
        for lo in range(0, n, 2 * width):
            mid, hi = min(lo + width, n), min(lo + 2 * width, n)
            i, j = lo, mid
            for k in range(lo, hi):
                if j < hi and (i >= mid or keys[a[j]] < keys[a[i]]):
                    b[k] = a[j]
                    j += 1
                else:
                    b[k] = a[i]
                    i += 1
        a, b = b, a
        width *= 2
    return a


@_kernel
def _bisect(sx, lo, hi, value, right):
    """First position in [lo, hi) of the sorted ``sx`` with ``sx >= value`` (``sx > value``
    when ``right``)."""
    while lo < hi:
        mid = (lo + hi) // 2
        if sx[mid] < value or (right and sx[mid] == value):
            lo = mid + 1
        else:
            hi = mid
    return lo


@_kernel
def _no_points(C):
    return np.empty((0, 3)), np.empty(0), np.empty((0, C), np.int64), np.empty(0, np.int64)


@_kernel
def _take(points, keep, flag=True):
    """The points (xyz, residual, sets, prior) where ``keep`` (k,) is ``flag``."""
    xyz, residual, sets, prior = points
    C = sets.shape[1]
    n = 0
    for p in range(len(keep)):
        if keep[p] == flag:
            n += 1
    out = (np.empty((n, 3)), np.empty(n), np.empty((n, C), np.int64), np.empty(n, np.int64))
    i = 0
    for p in range(len(keep)):
        if keep[p] == flag:
            _copy_point(points, p, out, i)
            i += 1
    return out


@_kernel
def _copy_point(source, p, target, i):
    for j in range(3):
        target[0][i, j] = source[0][p, j]
    target[1][i] = source[1][p]
    for c in range(source[2].shape[1]):
        target[2][i, c] = source[2][p, c]
    target[3][i] = source[3][p]


@_kernel
def _join(a, b):
    """Two point tuples, one after the other."""
    n, m = len(a[0]), len(b[0])
    C = a[2].shape[1]
    out = (np.empty((n + m, 3)), np.empty(n + m), np.empty((n + m, C), np.int64),
           np.empty(n + m, np.int64))
    for p in range(n):
        _copy_point(a, p, out, p)
    for p in range(m):
        _copy_point(b, p, out, n + p)
    return out


# --- triangulation and acceptance ---------------------------------------------------------


@_kernel
def _triangulate(normal, P, centre, scale, sel, X):
    """Linear depth-weighted triangulation of POIs ``sel`` (C,) (global rows, -1 unused) into
    X (3,), world units; NaN with fewer than two.

    The normal equations of the rows ``x P3 - P1``, ``y P3 - P2`` (conditioned projections
    ``P``), solved for the inhomogeneous point, once with unit weights and once with each
    camera's rows over the point's depth there."""
    C = len(sel)
    count = 0
    for c in range(C):
        if sel[c] >= 0:
            count += 1
    x0 = x1 = x2 = np.nan
    if count >= 2:
        for iteration in range(2):
            a00 = a01 = a02 = a03 = a11 = a12 = a13 = a22 = a23 = a33 = 0.0
            for c in range(C):
                g = sel[c]
                if g < 0:
                    continue
                w = 1.0
                if iteration == 1:
                    depth = abs(P[c, 2, 0] * x0 + P[c, 2, 1] * x1 + P[c, 2, 2] * x2 + P[c, 2, 3])
                    w = 1.0 / max(depth, 1e-3)
                for r in range(2):
                    v = normal[g, r]
                    r0 = (v * P[c, 2, 0] - P[c, r, 0]) * w
                    r1 = (v * P[c, 2, 1] - P[c, r, 1]) * w
                    r2 = (v * P[c, 2, 2] - P[c, r, 2]) * w
                    r3 = (v * P[c, 2, 3] - P[c, r, 3]) * w
                    a00 += r0 * r0
                    a01 += r0 * r1
                    a02 += r0 * r2
                    a03 += r0 * r3
                    a11 += r1 * r1
                    a12 += r1 * r2
                    a13 += r1 * r3
                    a22 += r2 * r2
                    a23 += r2 * r3
                    a33 += r3 * r3
            damping = 1e-12 * (a00 + a11 + a22 + a33) + 1e-30
            a00 += damping
            a11 += damping
            a22 += damping
            # The symmetric 3x3 system by its adjugate.
            c00, c01, c02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
            c11, c12, c22 = a00 * a22 - a02 * a02, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01
            det = a00 * c00 + a01 * c01 + a02 * c02
            x0 = -(c00 * a03 + c01 * a13 + c02 * a23) / det
            x1 = -(c01 * a03 + c11 * a13 + c12 * a23) / det
            x2 = -(c02 * a03 + c12 * a13 + c22 * a23) / det
    X[0] = x0 * scale + centre[0]
    X[1] = x1 * scale + centre[1]
    X[2] = x2 * scale + centre[2]


@_kernel
def _accept(rig, xy, normal, par, sel, X, err):
    """Triangulate POIs ``sel`` (C,), dropping the worst camera while it misses by more than
    the reprojection limit: whether the point is accepted, and its RMS error px. ``sel``, X
    (3,) and err (C,) (the reprojection errors px, NaN where unused) are set to the result."""
    R, t, K, dist, P, centre, scale = rig[0], rig[1], rig[2], rig[3], rig[4], rig[5], rig[6]
    C = len(sel)
    limit = par[REPROJECTION_PX]
    min_cameras = int(par[MIN_CAMERAS])
    for _ in range(C + 1):
        _triangulate(normal, P, centre, scale, sel, X)
        worst, largest, count = 0, -np.inf, 0
        for c in range(C):
            g = sel[c]
            err[c] = np.nan
            if g < 0:
                e = -1.0
            else:
                count += 1
                u, v = project_pixel(R, t, K, dist, c, X)
                err[c] = np.hypot(u - xy[g, 0], v - xy[g, 1])
                e = err[c] if np.isfinite(err[c]) else -1.0
            if e > largest:
                worst, largest = c, e
        bad = largest > limit or not (np.isfinite(X[0]) and np.isfinite(X[1])
                                      and np.isfinite(X[2]))
        if not (bad and count > min_cameras):
            break
        sel[worst] = -1
    count, total, fits = 0, 0.0, True
    for c in range(C):
        if sel[c] >= 0:
            count += 1
            total += err[c] * err[c]
            fits &= err[c] <= limit
    residual = np.sqrt(total / max(count, 1))
    good = np.isfinite(X[0]) and np.isfinite(X[1]) and np.isfinite(X[2])
    good = good and count >= min_cameras and fits
    good = good and (count > 2 or residual <= par[TWO_CAMERA_PX])
    return good, residual


@_kernel
def _accept_all(rig, xy, normal, par, sets, prior):
    """:func:`_accept` every hypothesis ``sets`` (k, C): the accepted points as
    (xyz (m, 3), residual (m,), sets (m, C), prior (m,)), in the order of ``sets``."""
    k, C = sets.shape
    points = (np.empty((k, 3)), np.empty(k), sets.copy(), prior.copy())
    keep = np.zeros(k, np.bool_)
    err = np.empty(C)
    for i in range(k):
        keep[i], points[1][i] = _accept(rig, xy, normal, par, points[2][i], points[0][i], err)
    return _take(points, keep)


@_kernel
def _n_used(sets, p):
    n = 0
    for c in range(sets.shape[1]):
        if sets[p, c] >= 0:
            n += 1
    return n


@_kernel
def _claim(used, sets):
    for k in range(sets.shape[0]):
        for c in range(sets.shape[1]):
            if sets[k, c] >= 0:
                used[sets[k, c]] = True


@_kernel
def _redo(rig, xy, normal, par, points, sets, changed):
    """``points`` with the rows ``changed`` solved again from ``sets`` (or dropped): the
    others first, then the re-solved ones."""
    k, C = sets.shape
    n = 0
    for p in range(k):
        n += changed[p]
    redo_sets = np.empty((n, C), np.int64)
    redo_prior = np.empty(n, np.int64)
    i = 0
    for p in range(k):
        if changed[p]:
            for c in range(C):
                redo_sets[i, c] = sets[p, c]
            redo_prior[i] = points[3][p]
            i += 1
    again = _accept_all(rig, xy, normal, par, redo_sets, redo_prior)
    return _join(_take(points, changed, False), again)


# --- spatial lookups ----------------------------------------------------------------------


@_kernel
def _sort_by_x(xy, offset, used):
    """Per camera, its POIs that are not ``used`` sorted by x: (global rows (n,), their x,
    offsets (C + 1,) into both)."""
    C = len(offset) - 1
    start = np.zeros(C + 1, np.int64)
    n = 0
    for g in range(len(xy)):
        if not used[g]:
            n += 1
    order = np.empty(n, np.int64)
    sx = np.empty(n)
    n = 0
    for c in range(C):
        begin = n
        for g in range(offset[c], offset[c + 1]):
            if not used[g]:
                order[n] = g
                sx[n] = xy[g, 0]
                n += 1
        start[c + 1] = n
        rows = order[begin:n].copy()
        ranked = _argsort(sx[begin:n].copy())
        for i in range(n - begin):
            order[begin + i] = rows[ranked[i]]
            sx[begin + i] = xy[rows[ranked[i]], 0]
    return order, sx, start


@_kernel
def _span(sx, start, c, x, r):
    """Positions [lo, hi) in camera c's sorted list of the POIs with |px - x| <= r."""
    lo, hi = start[c], start[c + 1]
    if not (x - r <= x + r):  # NaN
        return lo, lo
    return _bisect(sx, lo, hi, x - r, False), _bisect(sx, lo, hi, x + r, True)


@_kernel
def _assign(candidates, k, miss, n_pois):
    """:func:`~openmocap.tracking.assignment.match_pairs` of the candidate table's first k
    rows (row, POI, cost): (matched rows, their POIs)."""
    rows = np.empty(k, np.int64)
    pois = np.empty(k, np.int64)
    cost = np.empty(k)
    for e in range(k):
        rows[e], pois[e], cost[e] = int(candidates[e, 0]), int(candidates[e, 1]), \
            candidates[e, 2]
    return match_pairs(rows, pois, cost, miss, len(miss), n_pois)


@_kernel
def _grown(table, n):
    """``table`` (m, w) copied into one of at least n rows (twice as long)."""
    bigger = np.empty((max(2 * len(table), n), table.shape[1]), table.dtype)
    for i in range(len(table)):
        for j in range(table.shape[1]):
            bigger[i, j] = table[i, j]
    return bigger


# --- hypotheses from priors ---------------------------------------------------------------


@_kernel
def _from_priors(rig, xy, normal, area, offset, used, par, priors, gate_mm, usual, ratio):
    """Points seeded by predictions ``priors`` (T, 3): each prior's projection claims the
    nearest free POI inside its gate in every camera (one global assignment), then is
    accepted by reprojection. ``usual`` (T, C) or (0, C): usual blob areas."""
    R, t, K, dist = rig[0], rig[1], rig[2], rig[3]
    C = len(offset) - 1
    index = np.empty(len(priors), np.int64)
    T = 0
    for i in range(len(priors)):
        if np.isfinite(priors[i, 0]) and np.isfinite(priors[i, 1]) and np.isfinite(priors[i, 2]):
            index[T] = i
            T += 1
    seeds = np.empty(T, np.int64)
    for i in range(T):
        seeds[i] = index[i]
    order, sx, start = _sort_by_x(xy, offset, used)
    limit = par[REPROJECTION_PX]
    with_area = len(usual) == len(priors) and np.isfinite(ratio)
    cand = np.empty((4 * T * C + 16, 3))
    miss = np.empty(C * T)
    n = 0
    for ti in range(T):
        i = seeds[ti]
        X = priors[i]
        for c in range(C):
            u, v = project_pixel(R, t, K, dist, c, X)
            depth = R[c, 2, 0] * X[0] + R[c, 2, 1] * X[1] + R[c, 2, 2] * X[2] + t[c, 2]
            gate = gate_mm[i] / par[MM_PER_UNIT] * K[c, 0, 0] / (depth if depth > 0 else np.inf)
            gate = max(gate, limit)
            gate2 = gate * gate
            miss[c * T + ti] = gate2 + 1e-9
            lo, hi = _span(sx, start, c, u, gate)
            for q in range(lo, hi):
                g = order[q]
                d2 = (u - xy[g, 0]) ** 2 + (v - xy[g, 1]) ** 2
                if not d2 <= gate2:
                    continue
                if with_area and area[g] > ratio * usual[i, c]:
                    continue
                if n == len(cand):
                    cand = _grown(cand, n + 1)
                cand[n, 0], cand[n, 1], cand[n, 2] = c * T + ti, g, d2
                n += 1
    rows, pois = _assign(cand, n, miss, len(xy))
    sets = np.full((T, C), -1, np.int64)
    for q in range(len(rows)):
        sets[rows[q] % T, rows[q] // T] = pois[q]
    points = _accept_all(rig, xy, normal, par, sets, seeds)
    _claim(used, points[2])
    return points


@_kernel
def _add_cameras(rig, xy, normal, offset, used, par, points):
    """Give each point the free POI at its projection in the cameras it does not use yet (one
    global assignment); keep the new solution where it still holds every camera it had."""
    R, t, K, dist = rig[0], rig[1], rig[2], rig[3]
    xyz, sets = points[0], points[2]
    k, C = sets.shape
    if k == 0:
        return points
    order, sx, start = _sort_by_x(xy, offset, used)
    limit = par[REPROJECTION_PX]
    tol2 = limit * limit
    cand = np.empty((k + 16, 3))
    n = 0
    for p in range(k):
        for c in range(C):
            if sets[p, c] >= 0:
                continue
            u, v = project_pixel(R, t, K, dist, c, xyz[p])
            lo, hi = _span(sx, start, c, u, limit)
            for q in range(lo, hi):
                g = order[q]
                d2 = (u - xy[g, 0]) ** 2 + (v - xy[g, 1]) ** 2
                if d2 <= tol2:
                    if n == len(cand):
                        cand = _grown(cand, n + 1)
                    cand[n, 0], cand[n, 1], cand[n, 2] = c * k + p, g, d2
                    n += 1
    if n == 0:
        return points
    miss = np.full(C * k, tol2 + 1e-12)
    rows, pois = _assign(cand, n, miss, len(xy))
    out_xyz, out_res, out_sets = xyz.copy(), points[1].copy(), sets.copy()
    changed = np.zeros(k, np.bool_)
    trial = sets.copy()
    for q in range(len(rows)):
        trial[rows[q] % k, rows[q] // k] = pois[q]
        changed[rows[q] % k] = True
    X = np.empty(3)
    err = np.empty(C)
    for p in range(k):
        if not changed[p]:
            continue
        good, residual = _accept(rig, xy, normal, par, trial[p], X, err)
        if not good:
            continue
        holds = True
        for c in range(C):
            holds &= trial[p, c] >= 0 or sets[p, c] < 0
        if holds:
            for i in range(3):
                out_xyz[p, i] = X[i]
            out_res[p] = residual
            for c in range(C):
                out_sets[p, c] = trial[p, c]
    _claim(used, out_sets)
    return out_xyz, out_res, out_sets, points[3]


# --- hypotheses from epipolar geometry ----------------------------------------------------


@_kernel
def _epipolar_matches(rig, normal, offset, used, par):
    """Candidate matches between the free POIs of every pair of cameras: (n, 8) rows of
    (camera a, camera b, POI a, POI b, x, y, z of the two-view midpoint, distance from the
    epipolar lines px), in order of camera pair, then POI a, then POI b; and whether the
    search ran (two cameras or more with free POIs)."""
    R, K, centres, essential, pair_a, pair_b = rig[0], rig[2], rig[7], rig[8], rig[9], rig[10]
    C = len(offset) - 1
    free = np.empty(len(normal), np.int64)
    start = np.zeros(C + 1, np.int64)
    n = 0
    with_free = 0
    for c in range(C):
        for g in range(offset[c], offset[c + 1]):
            if not used[g]:
                free[n] = g
                n += 1
        start[c + 1] = n
        with_free += n > start[c]
    edges = np.empty((64, 8))
    m = 0
    if with_free < 2:
        return _rows_of(edges, 0), False
    eps = par[EPIPOLAR_PX]
    line_a = np.empty((n, 3))
    da = np.empty(3)
    db = np.empty(3)
    for p in range(len(pair_a)):
        a, b = pair_a[p], pair_b[p]
        E = essential[p]
        fa, fb = K[a, 0, 0], K[b, 0, 0]
        for q in range(start[b], start[b + 1]):  # lines in a of b's points
            x0, x1 = normal[free[q], 0], normal[free[q], 1]
            for i in range(3):
                line_a[q, i] = E[0, i] * x0 + E[1, i] * x1 + E[2, i]
        for qa in range(start[a], start[a + 1]):
            ga = free[qa]
            y0, y1 = normal[ga, 0], normal[ga, 1]
            l0 = E[0, 0] * y0 + E[0, 1] * y1 + E[0, 2]
            l1 = E[1, 0] * y0 + E[1, 1] * y1 + E[1, 2]
            l2 = E[2, 0] * y0 + E[2, 1] * y1 + E[2, 2]
            norm_b = np.hypot(l0, l1)
            for qb in range(start[b], start[b + 1]):
                gb = free[qb]
                x0, x1 = normal[gb, 0], normal[gb, 1]
                algebraic = abs(x0 * l0 + x1 * l1 + l2)
                in_b = algebraic / norm_b * fb
                in_a = algebraic / np.hypot(line_a[qb, 0], line_a[qb, 1]) * fa
                if not (in_b <= eps and in_a <= eps):
                    continue
                # Two-view midpoint of the rays; both depths must be positive.
                for i in range(3):
                    da[i] = R[a, 0, i] * y0 + R[a, 1, i] * y1 + R[a, 2, i]
                    db[i] = R[b, 0, i] * x0 + R[b, 1, i] * x1 + R[b, 2, i]
                aa = ab = bb = d = e = 0.0
                for i in range(3):
                    w = centres[a, i] - centres[b, i]
                    aa += da[i] * da[i]
                    ab += da[i] * db[i]
                    bb += db[i] * db[i]
                    d += da[i] * w
                    e += db[i] * w
                denom = aa * bb - ab * ab
                s = (ab * e - bb * d) / denom
                u = (aa * e - ab * d) / denom
                if not (s > 0 and u > 0):
                    continue
                if m == len(edges):
                    edges = _grown(edges, m + 1)
                edges[m, 0], edges[m, 1], edges[m, 2], edges[m, 3] = a, b, ga, gb
                for i in range(3):
                    edges[m, 4 + i] = 0.5 * (centres[a, i] + s * da[i] + centres[b, i]
                                             + u * db[i])
                edges[m, 7] = max(in_b, in_a)
                m += 1
    return _rows_of(edges, m), True


@_kernel
def _rows_of(table, n):
    """The first n rows of ``table`` (m, w), copied."""
    out = np.empty((n, table.shape[1]), table.dtype)
    for i in range(n):
        for j in range(table.shape[1]):
            out[i, j] = table[i, j]
    return out


@_kernel
def _incidence(edges, n_pois):
    """POI -> the matches that use it: (offsets (n_pois + 1,), match rows), CSR."""
    m = len(edges)
    start = np.zeros(n_pois + 1, np.int64)
    for e in range(m):
        start[int(edges[e, 2]) + 1] += 1
        start[int(edges[e, 3]) + 1] += 1
    for g in range(n_pois):
        start[g + 1] += start[g]
    fill = start[:-1].copy()
    rows = np.empty(2 * m, np.int64)
    for e in range(m):
        for side in (2, 3):
            g = int(edges[e, side])
            rows[fill[g]] = e
            fill[g] += 1
    return start, rows


@_kernel
def _group_sets(edges, n_pois, C, merge):
    """Matches that share a POI and whose points lie within ``merge`` are one marker: the
    connected groups of two matches or more as POI sets (g, C), per camera the POI most of
    the group's matches use (the lower row on a tie), groups in order of their first match."""
    m = len(edges)
    start, rows = _incidence(edges, n_pois)
    parent = np.empty(m, np.int64)
    for e in range(m):
        parent[e] = e
    merge2 = merge * merge
    for g in range(n_pois):
        for i in range(start[g], start[g + 1]):
            e = rows[i]
            for j in range(i + 1, start[g + 1]):
                f = rows[j]
                d2 = ((edges[e, 4] - edges[f, 4]) ** 2 + (edges[e, 5] - edges[f, 5]) ** 2
                      + (edges[e, 6] - edges[f, 6]) ** 2)
                if d2 <= merge2:
                    union_sets(parent, e, f)
    root = np.empty(m, np.int64)
    size = np.zeros(m, np.int64)
    for e in range(m):
        root[e] = union_find_root(parent, e)
        size[root[e]] += 1
    n_sets = 0
    slot = np.full(m, -1, np.int64)
    for e in range(m):  # roots are each group's first match
        if root[e] == e and size[e] > 1:
            slot[e] = n_sets
            n_sets += 1
    # Per group (its matches one after the other), the votes of each POI, then the choice.
    group = np.empty(m, np.int64)
    keys = np.empty(m)
    for e in range(m):
        group[e] = slot[root[e]] if slot[root[e]] >= 0 else n_sets
        keys[e] = group[e]
    order = _argsort(keys)
    votes = np.zeros(n_pois, np.int64)
    sets = np.full((n_sets, C), -1, np.int64)
    best = np.zeros(C, np.int64)
    i = 0
    while i < m and group[order[i]] < n_sets:
        s = group[order[i]]
        j = i
        while j < m and group[order[j]] == s:
            votes[int(edges[order[j], 2])] += 1
            votes[int(edges[order[j], 3])] += 1
            j += 1
        for c in range(C):
            best[c] = 0
        for q in range(i, j):
            e = order[q]
            for side in (2, 3):
                c, g = int(edges[e, side - 2]), int(edges[e, side])
                if votes[g] > best[c] or (votes[g] == best[c] and g < sets[s, c]):
                    best[c], sets[s, c] = votes[g], g
        for q in range(i, j):
            votes[int(edges[order[q], 2])] = 0
            votes[int(edges[order[q], 3])] = 0
        i = j
    return sets


@_kernel
def _resolve(rig, xy, normal, par, points, n_pois):
    """A POI in two or more points stays with the one it fits best; the others re-solve."""
    R, t, K, dist = rig[0], rig[1], rig[2], rig[3]
    xyz, sets = points[0], points[2]
    k, C = sets.shape
    if k < 2:
        return points
    count = np.zeros(n_pois, np.int64)
    for p in range(k):
        for c in range(C):
            if sets[p, c] >= 0:
                count[sets[p, c]] += 1
    shared = False
    for g in range(n_pois):
        shared |= count[g] > 1
    if not shared:
        return points
    err = np.full((k, C), np.nan)
    best = np.full(n_pois, np.inf)
    for p in range(k):
        for c in range(C):
            g = sets[p, c]
            if g >= 0 and count[g] > 1:
                u, v = project_pixel(R, t, K, dist, c, xyz[p])
                err[p, c] = np.hypot(u - xy[g, 0], v - xy[g, 1])
                if np.isnan(err[p, c]) or np.isnan(best[g]):
                    best[g] = np.nan
                else:
                    best[g] = min(best[g], err[p, c])
    trial = sets.copy()
    changed = np.zeros(k, np.bool_)
    for p in range(k):
        for c in range(C):
            g = sets[p, c]
            if g >= 0 and count[g] > 1 and err[p, c] > best[g]:
                trial[p, c] = -1
                changed[p] = True
    if not changed.any():
        return points
    return _redo(rig, xy, normal, par, points, trial, changed)


@_kernel
def _from_epipolar(rig, xy, normal, offset, used, par):
    """Points of three cameras or more from the epipolar matches of the free POIs (with
    :func:`_add_cameras` done), and the matches."""
    C = len(offset) - 1
    edges, searched = _epipolar_matches(rig, normal, offset, used, par)
    sets = _group_sets(edges, len(xy), C, par[MERGE])
    points = _accept_all(rig, xy, normal, par, sets, np.full(len(sets), -1, np.int64))
    three = np.zeros(len(points[0]), np.bool_)
    for p in range(len(three)):
        three[p] = _n_used(points[2], p) >= 3
    points = _resolve(rig, xy, normal, par, _take(points, three), len(xy))
    _claim(used, points[2])
    return _add_cameras(rig, xy, normal, offset, used, par, points), edges, searched


@_kernel
def _near_any(xyz, points, radius):
    """(n,) bool: whether some row of ``points`` (k, 3) is within ``radius`` of each xyz."""
    out = np.zeros(len(xyz), np.bool_)
    if len(points) == 0:
        return out
    keys = np.empty(len(points))
    for j in range(len(points)):
        keys[j] = points[j, 0]
    order = _argsort(keys)
    sx = np.empty(len(points))
    for j in range(len(points)):
        sx[j] = points[order[j], 0]
    r2 = radius * radius
    for i in range(len(xyz)):
        lo = _bisect(sx, 0, len(sx), xyz[i, 0] - radius, False)
        hi = _bisect(sx, 0, len(sx), xyz[i, 0] + radius, True)
        for q in range(lo, hi):
            j = order[q]
            d2 = ((xyz[i, 0] - points[j, 0]) ** 2 + (xyz[i, 1] - points[j, 1]) ** 2
                  + (xyz[i, 2] - points[j, 2]) ** 2)
            if d2 <= r2:
                out[i] = True
                break
    return out


@_kernel
def _lone_pairs(rig, xy, normal, used, par, edges, found):
    """Two-camera matches between free POIs that are each POI's best by ``LONE_MARGIN``
    against every other candidate match (a ratio test), unique, and not another view of a
    point already ``found``."""
    C = len(rig[0])
    n_pois = len(xy)
    keep = np.zeros(len(edges), np.bool_)
    for e in range(len(edges)):
        keep[e] = not used[int(edges[e, 2])] and not used[int(edges[e, 3])]
    m = 0
    for e in range(len(edges)):
        m += keep[e]
    live = np.empty((m, edges.shape[1]))
    i = 0
    for e in range(len(edges)):
        if keep[e]:
            for j in range(edges.shape[1]):
                live[i, j] = edges[e, j]
            i += 1
    best = np.full(n_pois, np.inf)
    for e in range(m):
        for side in (2, 3):
            g = int(live[e, side])
            best[g] = min(best[g], live[e, 7])
    second = np.full(n_pois, np.inf)
    ties = np.zeros(n_pois, np.int64)
    for e in range(m):
        for side in (2, 3):
            g = int(live[e, side])
            if live[e, 7] <= best[g]:
                ties[g] += 1
            else:
                second[g] = min(second[g], live[e, 7])
    margin = par[LONE_MARGIN]
    lone = np.zeros(m, np.bool_)
    for e in range(m):
        ga, gb, miss = int(live[e, 2]), int(live[e, 3]), live[e, 7]
        lone[e] = (miss <= best[ga] and miss <= best[gb] and ties[ga] == 1 and ties[gb] == 1
                   and miss * margin <= second[ga] and miss * margin <= second[gb])
    n = 0
    for e in range(m):
        n += lone[e]
    where = np.empty((n, 3))
    rows = np.empty(n, np.int64)
    i = 0
    for e in range(m):
        if lone[e]:
            for j in range(3):
                where[i, j] = live[e, 4 + j]
            rows[i] = e
            i += 1
    taken = _near_any(where, found, par[SEPARATION])
    n_sets = 0
    for i in range(n):
        n_sets += not taken[i]
    sets = np.full((n_sets, C), -1, np.int64)
    s = 0
    for i in range(n):
        if not taken[i]:
            e = rows[i]
            sets[s, int(live[e, 0])] = int(live[e, 2])
            sets[s, int(live[e, 1])] = int(live[e, 3])
            s += 1
    points = _accept_all(rig, xy, normal, par, sets, np.full(len(sets), -1, np.int64))
    _claim(used, points[2])
    return points


# --- clean-up -----------------------------------------------------------------------------


@_kernel
def _drop_duplicates(points, separation, reprojection_px):
    """Of two points closer than ``separation`` (one marker found twice), keep the one with
    more cameras (then the lower residual)."""
    xyz = points[0]
    k = len(xyz)
    if k < 2:
        return points
    score = np.empty(k)
    for p in range(k):
        score[p] = _n_used(points[2], p) - points[1][p] / (10.0 * reprojection_px)
    keys = np.empty(k)
    for p in range(k):
        keys[p] = xyz[p, 0]
    order = _argsort(keys)
    keep = np.ones(k, np.bool_)
    s2 = separation * separation
    for i in range(k):
        for j in range(i + 1, k):
            e, f = order[i], order[j]
            if xyz[f, 0] - xyz[e, 0] > separation:
                break
            d2 = ((xyz[e, 0] - xyz[f, 0]) ** 2 + (xyz[e, 1] - xyz[f, 1]) ** 2
                  + (xyz[e, 2] - xyz[f, 2]) ** 2)
            if d2 <= s2:
                first, last = min(e, f), max(e, f)
                keep[last if score[first] >= score[last] else first] = False
    if keep.all():
        return points
    return _take(points, keep)


@_kernel
def _drop_merged(rig, xy, normal, area, radius, par, points):
    """Take away from its point a POI that is probably two markers merged into one blob.

    Two tests. A marker's blob area times its squared depth is about the same in every
    camera (the disk's area falls as 1 / depth^2), so a blob more than ``merged_area``
    times the point's typical one (the lower median over its cameras, or the smaller of
    two) holds more than one marker. And a POI is suspect when another point, which does
    not use that camera, projects inside the blob (within twice its radius plus a pixel):
    most such points are simply hidden there, but a merged blob shows as a centroid pulled
    off the point, so with three cameras or more the POI is dropped when it lies more than
    ``merged_px`` from the point solved without it. The points that lose a POI are solved
    again (:func:`_redo`)."""
    R, t, K, dist, P, centre, scale = rig[0], rig[1], rig[2], rig[3], rig[4], rig[5], rig[6]
    xyz, sets = points[0], points[2]
    k, C = sets.shape
    if k == 0:
        return points
    trial = sets.copy()
    changed = np.zeros(k, np.bool_)
    n_cams = np.zeros(k, np.int64)
    scaled = np.empty(C)
    for p in range(k):
        n = 0
        for c in range(C):
            g = sets[p, c]
            if g >= 0:
                n_cams[p] += 1
                depth = (R[c, 2, 0] * xyz[p, 0] + R[c, 2, 1] * xyz[p, 1]
                         + R[c, 2, 2] * xyz[p, 2] + t[c, 2])
                value = area[g] * depth * depth
                if np.isfinite(value):
                    scaled[n] = value
                    n += 1
        if n == 0:
            continue
        for i in range(1, n):  # insertion sort: n <= C
            v = scaled[i]
            j = i - 1
            while j >= 0 and scaled[j] > v:
                scaled[j + 1] = scaled[j]
                j -= 1
            scaled[j + 1] = v
        typical = scaled[(n - 1) // 2 if n >= 3 else 0]
        for c in range(C):
            g = sets[p, c]
            if g >= 0:
                depth = (R[c, 2, 0] * xyz[p, 0] + R[c, 2, 1] * xyz[p, 1]
                         + R[c, 2, 2] * xyz[p, 2] + t[c, 2])
                if area[g] * depth * depth > par[MERGED_AREA] * typical:
                    trial[p, c] = -1
                    changed[p] = True
    if k >= 2:
        # Per camera, the points that do not use it, sorted by the x of their projection.
        proj = np.empty((C, k, 2))
        for c in range(C):
            for p in range(k):
                proj[c, p, 0], proj[c, p, 1] = project_pixel(R, t, K, dist, c, xyz[p])
        X = np.empty(3)
        sel = np.empty(C, np.int64)
        for c in range(C):
            others = np.empty(k, np.int64)
            n = 0
            for p in range(k):
                if sets[p, c] < 0 and np.isfinite(proj[c, p, 0]):
                    others[n] = p
                    n += 1
            if n == 0:
                continue
            keys = np.empty(n)
            for i in range(n):
                keys[i] = proj[c, others[i], 0]
            ranked = _argsort(keys)
            near = np.empty(n, np.int64)
            sx = np.empty(n)
            for i in range(n):
                near[i] = others[ranked[i]]
                sx[i] = keys[ranked[i]]
            for p in range(k):
                g = sets[p, c]
                if g < 0 or n_cams[p] < 3:
                    continue
                reach = 2.0 * radius[g] + 1.0
                lo = _bisect(sx, 0, n, xy[g, 0] - reach, False)
                hi = _bisect(sx, 0, n, xy[g, 0] + reach, True)
                suspect = False
                for q in range(lo, hi):
                    j = near[q]
                    if np.hypot(proj[c, j, 0] - xy[g, 0], proj[c, j, 1] - xy[g, 1]) <= reach:
                        suspect = True
                        break
                if not suspect:
                    continue
                for i in range(C):
                    sel[i] = sets[p, i]
                sel[c] = -1
                _triangulate(normal, P, centre, scale, sel, X)
                u, v = project_pixel(R, t, K, dist, c, X)
                if not np.hypot(u - xy[g, 0], v - xy[g, 1]) <= par[MERGED_PX]:
                    trial[p, c] = -1
                    changed[p] = True
    if not changed.any():
        return points
    return _redo(rig, xy, normal, par, points, trial, changed)


# --- the frame ----------------------------------------------------------------------------


@_kernel
def match_frame(rig, par, xy, area, offset, priors, gate_mm, usual, ratio):
    """One frame's 3D points from every camera's POIs.

    Parameters
    ----------
    rig : tuple
        (R (C, 3, 3), t (C, 3), K (C, 3, 3), dist (C, 5), P (C, 3, 4) conditioned
        projections, centre (3,), scale, camera centres (C, 3), essential matrices
        (C(C-1)/2, 3, 3), pair_a, pair_b (C(C-1)/2,) int64), as
        :class:`~openmocap.reconstruction.correspondence.Correspondence` lays them out.
    par : (N_PARAMETERS,) float64, indexed by the constants of this module.
    xy : (n, 2) float64
        All cameras' POIs, distorted pixels; camera c's are rows ``offset[c]:offset[c+1]``.
    area : (n,) float64
        Blob areas px (NaN: unknown).
    offset : (C + 1,) int64
    priors : (T, 3) float64, gate_mm (T,) float64
        Predicted positions (calibration units; NaN rows ignored) and their gates, mm.
    usual : (T, C) float64, or (0, C) for none
        Each prior's usual blob area per camera, px; a prior does not claim a POI more
        than ``ratio`` times that.

    Returns
    -------
    xyz (k, 3), residual (k,), pois (k, C) each camera's POI row (-1: camera unused),
    prior (k,) int64, area (k, C) the blob areas of the POIs used (NaN where unused), and
    the number of epipolar candidate matches (-1: no search).
    """
    C = len(offset) - 1
    n = len(xy)
    camera = np.empty(n, np.int64)
    used = np.empty(n, np.bool_)
    radius = np.empty(n)
    for c in range(C):
        for g in range(offset[c], offset[c + 1]):
            camera[g] = c
    for g in range(n):
        used[g] = not (np.isfinite(xy[g, 0]) and np.isfinite(xy[g, 1]))
        a = area[g] if np.isfinite(area[g]) else np.pi
        radius[g] = np.sqrt(max(a, 1.0) / np.pi)
    normal = np.empty((n, 2))
    _undistort(xy, camera, rig[2], rig[3], par[STEP_TOLERANCE], normal)
    if len(priors):
        points = _from_priors(rig, xy, normal, area, offset, used, par, priors, gate_mm, usual,
                              ratio)
        points = _add_cameras(rig, xy, normal, offset, used, par, points)
    else:
        points = _no_points(C)
    found, edges, searched = _from_epipolar(rig, xy, normal, offset, used, par)
    points = _join(points, found)
    if par[TWO_CAMERA] > 0 and par[MIN_CAMERAS] <= 2 and len(edges):
        points = _join(points, _lone_pairs(rig, xy, normal, used, par, edges, points[0]))
    points = _drop_duplicates(points, par[SEPARATION], par[REPROJECTION_PX])
    points = _drop_merged(rig, xy, normal, area, radius, par, points)
    xyz, residual, sets, prior = points
    pois = np.full(sets.shape, -1, np.int64)
    used_area = np.full(sets.shape, np.nan)
    for p in range(len(sets)):
        for c in range(C):
            if sets[p, c] >= 0:
                pois[p, c] = sets[p, c] - offset[c]
                used_area[p, c] = area[sets[p, c]]
    return xyz, residual, pois, prior, used_area, len(edges) if searched else -1
