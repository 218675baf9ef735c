"""Compiled per-frame steps of the 3D tracker (:mod:`~openmocap.tracking.tracks3d`).

Plain numpy-in, numpy-out kernels over the tracker's packed state: ``T``
tracks (rows), ``K`` points of the frame, ``C`` cameras. Positions are in
calibration units; ``rigid``, ``mean`` and ``spread`` are the (T, T) rigid
partner table of :meth:`Tracks3D.rigidity`. Rare events (births, deaths,
taking a name back) stay in Python. Compiled on first use and cached on disk
by numba (``NUMBA_CACHE_DIR``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from openmocap.tracking.assignment import match_pairs

_kernel = njit(cache=True, nogil=True, error_model="numpy")


@_kernel
def _merged(areas: np.ndarray, usual: np.ndarray, merge_ratio: float) -> bool:
    """Whether some camera's blob (``areas`` (C,) px) is ``merge_ratio`` times the track's
    ``usual`` one there (NaN never is): two markers merged into one blob."""
    for c in range(len(areas)):
        if areas[c] > merge_ratio * usual[c]:
            return True
    return False


@_kernel
def rigidity(n_pair: np.ndarray, sum_d: np.ndarray, sum_d2: np.ndarray, rigid_frames: float,
             rigid_spread: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From the (2, T, T) pair counts, sums of distances and of their squares in the previous
    and the current block (added up): ((T, T) bool rigid partners -- seen together
    ``rigid_frames`` times, distance spread at most ``rigid_spread`` --, (T, T) mean
    distance (NaN: not seen together), (T, T) spread)."""
    T = n_pair.shape[1]
    rigid = np.zeros((T, T), np.bool_)
    mean = np.full((T, T), np.nan)
    spread = np.full((T, T), np.nan)
    for i in range(T):
        for j in range(T):
            n = n_pair[0, i, j] + n_pair[1, i, j]
            if n > 0:
                m = (sum_d[0, i, j] + sum_d[1, i, j]) / n
                s = np.sqrt(max((sum_d2[0, i, j] + sum_d2[1, i, j]) / n - m * m, 0.0))
                mean[i, j] = m
                spread[i, j] = s
                rigid[i, j] = i != j and n >= rigid_frames and s <= rigid_spread
    return rigid, mean, spread


@_kernel
def accumulate_pairs(age: np.ndarray, confirmed: np.ndarray, x: np.ndarray, n_pair: np.ndarray,
                     sum_d: np.ndarray, sum_d2: np.ndarray) -> bool:
    """Add this frame's distance of every pair of confirmed tracks seen this frame (``age``
    0) to the current block's sums (``[1]`` of the (2, T, T) ones), in place. Returns
    whether there were two such tracks (else nothing changed)."""
    seen = np.flatnonzero((age == 0) & confirmed)
    if len(seen) < 2:
        return False
    for a in range(len(seen)):
        i = seen[a]
        for b in range(len(seen)):
            j = seen[b]
            d = np.sqrt((x[i, 0] - x[j, 0]) ** 2 + (x[i, 1] - x[j, 1]) ** 2
                        + (x[i, 2] - x[j, 2]) ** 2)
            n_pair[1, i, j] += 1.0
            sum_d[1, i, j] += d
            sum_d2[1, i, j] += d * d
    return True


@_kernel
def candidate_pairs(predicted: np.ndarray, gate: np.ndarray, xyz: np.ndarray, weak: np.ndarray,
                    areas: np.ndarray, track_area: np.ndarray, merge_ratio: float,
                    age: np.ndarray, confirmed: np.ndarray, rigid: np.ndarray,
                    mean: np.ndarray, spread: np.ndarray, vote_tolerance: float, base: float,
                    hold: int, weak_refind: float, extra: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The gated (track, point) pairs and their costs (see :meth:`Tracks3D._assign`).

    ``predicted`` (T, 3) and ``gate`` (T,) units: where each track is expected;
    ``weak`` (K,) two-camera points, allowed only within ``base`` of a
    prediction; ``areas`` (K, C) and ``track_area`` (T, C) blob areas (a point
    with a blob ``merge_ratio`` times the track's usual is not the track's);
    each pair is checked against the track's rigid partners seen in the last
    frame (at their predictions): all must agree within three spreads plus
    ``vote_tolerance``. Without partners a coasting track takes a weak point
    only within ``weak_refind * base`` of a prediction no older than ``hold``
    frames. Returns (track rows, point rows, costs).
    """
    T, K = predicted.shape[0], xyz.shape[0]
    usable = np.zeros(T, np.bool_)
    for j in range(T):
        usable[j] = age[j] == 0 and confirmed[j]
    out_t = np.empty(T * K, np.int64)
    out_k = np.empty(T * K, np.int64)
    out_c = np.empty(T * K)
    n = 0
    refind2 = (weak_refind * base) ** 2
    for t in range(T):
        g2 = gate[t] * gate[t]
        s = gate[t] / 3.0
        log_s = 6.0 * np.log(s)
        for k in range(K):
            d2 = ((predicted[t, 0] - xyz[k, 0]) ** 2 + (predicted[t, 1] - xyz[k, 1]) ** 2
                  + (predicted[t, 2] - xyz[k, 2]) ** 2)
            if not d2 <= g2:
                continue
            if weak[k] and not d2 <= base * base:
                continue
            if _merged(areas[k], track_area[t], merge_ratio):
                continue
            checked = 0
            consistent = 0
            for j in range(T):
                if rigid[t, j] and usable[j]:
                    checked += 1
                    dist = np.sqrt((xyz[k, 0] - predicted[j, 0]) ** 2
                                   + (xyz[k, 1] - predicted[j, 1]) ** 2
                                   + (xyz[k, 2] - predicted[j, 2]) ** 2)
                    if abs(dist - mean[t, j]) <= 3.0 * spread[t, j] + vote_tolerance:
                        consistent += 1
            if consistent != checked:
                continue
            fresh = age[t] <= hold and d2 <= refind2
            if not (checked > 0 or age[t] == 0 or not weak[k] or fresh):
                continue
            out_t[n] = t
            out_k[n] = k
            out_c[n] = d2 / (s * s) + log_s + extra[t] - 8.0 * consistent
            n += 1
    return out_t[:n], out_k[:n], out_c[:n]


@_kernel
def rigid_keep(rows: np.ndarray, xyz: np.ndarray, rigid: np.ndarray, mean: np.ndarray,
               spread: np.ndarray, tolerance: float) -> np.ndarray:
    """(n,) which matches (track ``rows``, points ``xyz`` (n, 3)) keep their distances to
    their matched rigid partners more often than not.

    With every match of the frame in place, a track whose distances to its
    matched rigid partners are more often off (by more than three spreads plus
    ``tolerance``) than right has taken another marker's point: it is unmatched
    (the worst first), and the check runs again without it. Each partner's vote
    weighs the inverse of its tolerance, so a steady partner outweighs a loose
    one; a tie keeps the match."""
    n = len(rows)
    weight = np.zeros((n, n))
    off = np.zeros((n, n), np.bool_)
    any_rigid = False
    for a in range(n):
        for b in range(n):
            i, j = rows[a], rows[b]
            if not rigid[i, j]:
                continue
            any_rigid = True
            allowed = 3.0 * spread[i, j] + tolerance
            d = np.sqrt((xyz[a, 0] - xyz[b, 0]) ** 2 + (xyz[a, 1] - xyz[b, 1]) ** 2
                        + (xyz[a, 2] - xyz[b, 2]) ** 2)
            off[a, b] = abs(d - mean[i, j]) > allowed
            weight[a, b] = 1.0 / allowed
    keep = np.ones(n, np.bool_)
    if not any_rigid:
        return keep
    for _ in range(n):
        worst = -1
        worst_score = -np.inf
        for a in range(n):
            if not keep[a]:
                continue
            wrong = 0.0
            right = 0.0
            for b in range(n):
                if keep[b] and weight[a, b] > 0:
                    if off[a, b]:
                        wrong += weight[a, b]
                    else:
                        right += weight[a, b]
            if wrong > right and wrong - right > worst_score:
                worst, worst_score = a, wrong - right
        if worst < 0:
            break
        keep[worst] = False
    return keep


@_kernel
def update_tracks(rows: np.ndarray, xyz: np.ndarray, n_cameras: np.ndarray, areas: np.ndarray,
                  x: np.ndarray, v: np.ndarray, age: np.ndarray,
                  seen_by: np.ndarray, hits: np.ndarray, evidence: np.ndarray,
                  area: np.ndarray, offset: np.ndarray, dt: float, beta: float) -> None:
    """Update the tracks ``rows`` with their points ``xyz`` (n, 3), in place: position,
    alpha-beta velocity (the gap's mean velocity after a miss or on the second frame),
    usual blob areas, counts; age every other track by a frame; refresh the (T, T, 3)
    offsets of each measured track from the others (NaN from those not measured)."""
    T = x.shape[0]
    matched = np.zeros(T, np.bool_)
    for a in range(len(rows)):
        r = rows[a]
        matched[r] = True
        for c in range(area.shape[1]):
            new, usual = areas[a, c], area[r, c]
            if np.isnan(new):
                continue
            area[r, c] = new if np.isnan(usual) else 0.9 * usual + 0.1 * new
        gap = age[r] + 1
        young = hits[r] == 1
        for d in range(3):
            if gap > 1 or young:
                v[r, d] = (xyz[a, d] - x[r, d]) / (dt * gap)
            else:  # v += beta / dt * (z - (x + v dt)), written so that a difference dies out
                v[r, d] = (1.0 - beta) * v[r, d] + (beta / dt) * (xyz[a, d] - x[r, d])
            x[r, d] = xyz[a, d]
        age[r] = 0
        seen_by[r] = n_cameras[a]
        hits[r] += 1
        evidence[r] += min(n_cameras[a] - 1, 3)
    for r in range(T):
        if not matched[r]:
            age[r] += 1
    for i in range(T):
        if age[i] != 0:
            continue
        for j in range(T):
            for d in range(3):
                offset[i, j, d] = x[i, d] - x[j, d] if age[j] == 0 else np.nan


@_kernel
def associate_points(ids: np.ndarray, predicted: np.ndarray, gate: np.ndarray, miss: np.ndarray,
                     xyz: np.ndarray, pois: np.ndarray, areas: np.ndarray,
                     track_area: np.ndarray, merge_ratio: float, age: np.ndarray,
                     confirmed: np.ndarray, rigid: np.ndarray, mean: np.ndarray,
                     spread: np.ndarray, vote_tolerance: float, base: float, hold: int,
                     weak_refind: float, extra: np.ndarray, rigid_tolerance: float,
                     x: np.ndarray, v: np.ndarray, seen_by: np.ndarray, hits: np.ndarray,
                     evidence: np.ndarray, offset: np.ndarray, dt: float, beta: float,
                     coast_limit: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One frame's assignment of points to tracks, and the update (see
    :meth:`Tracks3D.associate`), in one call: :func:`candidate_pairs`, the gated
    assignment (a track left unmatched pays ``miss`` (T,)), :func:`rigid_keep`,
    :func:`update_tracks` (in place). ``pois`` (K, C) are the points' POIs (-1: camera
    unused). Returns ((K,) the id of the track each point went to, -1 for none; (K,)
    each point's number of cameras; (T,) the tracks that die now -- unmatched and
    tentative, or coasted longer than ``coast_limit`` frames)."""
    K, C = pois.shape
    T = len(age)
    n_cameras = np.zeros(K, np.int64)
    for k in range(K):
        for c in range(C):
            if pois[k, c] >= 0:
                n_cameras[k] += 1
    rows = np.empty(0, np.int64)
    cols = np.empty(0, np.int64)
    if T > 0 and K > 0:
        t, k, cost = candidate_pairs(predicted, gate, xyz, n_cameras <= 2, areas, track_area,
                                     merge_ratio, age, confirmed, rigid, mean, spread,
                                     vote_tolerance, base, hold, weak_refind, extra)
        rows, cols = match_pairs(t, k, cost, miss, T, K)
        if len(rows) >= 2:
            keep = rigid_keep(rows, xyz[cols], rigid, mean, spread, rigid_tolerance)
            rows, cols = rows[keep], cols[keep]
    update_tracks(rows, xyz[cols], n_cameras[cols], areas[cols], x, v, age, seen_by, hits,
                  evidence, track_area, offset, dt, beta)
    matched = np.zeros(T, np.bool_)
    track_of_point = np.full(K, -1, np.int64)
    for a in range(len(rows)):
        matched[rows[a]] = True
        track_of_point[cols[a]] = ids[rows[a]]
    dead = np.zeros(T, np.bool_)
    for r in range(T):
        dead[r] = not matched[r] and (age[r] > coast_limit or not confirmed[r])
    return track_of_point, n_cameras, dead


@_kernel
def _symmetric_eigen(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (3,), largest first, and eigenvectors (3, 3) (columns) of a symmetric
    3 x 3 matrix, by Jacobi rotations (no LAPACK: quick to compile)."""
    a = A.copy()
    V = np.eye(3)
    for _ in range(50):
        off = a[0, 1] ** 2 + a[0, 2] ** 2 + a[1, 2] ** 2
        if off <= 1e-30 * (a[0, 0] ** 2 + a[1, 1] ** 2 + a[2, 2] ** 2) or off == 0.0:
            break
        for pair in range(3):
            p, q = (0, 0, 1)[pair], (1, 2, 2)[pair]
            if a[p, q] == 0.0:
                continue
            theta = (a[q, q] - a[p, p]) / (2.0 * a[p, q])
            t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))
            c = 1.0 / np.sqrt(t * t + 1.0)
            s = t * c
            for k in range(3):  # a <- J^T a J, V <- V J
                akp, akq = a[k, p], a[k, q]
                a[k, p], a[k, q] = c * akp - s * akq, s * akp + c * akq
            for k in range(3):
                apk, aqk = a[p, k], a[q, k]
                a[p, k], a[q, k] = c * apk - s * aqk, s * apk + c * aqk
            for k in range(3):
                vkp, vkq = V[k, p], V[k, q]
                V[k, p], V[k, q] = c * vkp - s * vkq, s * vkp + c * vkq
    w = np.array([a[0, 0], a[1, 1], a[2, 2]])
    for i in range(2):  # sort, largest first
        for j in range(2 - i):
            if w[j] < w[j + 1]:
                w[j], w[j + 1] = w[j + 1], w[j]
                for k in range(3):
                    V[k, j], V[k, j + 1] = V[k, j + 1], V[k, j]
    return w, V


@_kernel
def _rigid_carry(now: np.ndarray, off: np.ndarray, keep: np.ndarray, out: np.ndarray
                 ) -> np.ndarray:
    """Into ``out`` (3,): the point that keeps its offsets ``off`` (p, 3) from the kept
    partners, now at ``now`` (p, 3), under their best rigid motion (Kabsch); returns how
    far each partner is from where that motion puts it (inf for those not kept)."""
    p = now.shape[0]
    m = 0
    mean_then = np.zeros(3)
    mean_now = np.zeros(3)
    for j in range(p):
        if keep[j]:
            m += 1
            for d in range(3):
                mean_then[d] -= off[j, d]
                mean_now[d] += now[j, d]
    mean_then /= m
    mean_now /= m
    H = np.zeros((3, 3))
    for j in range(p):
        if keep[j]:
            for r in range(3):
                for c in range(3):
                    H[r, c] += (-off[j, r] - mean_then[r]) * (now[j, c] - mean_now[c])
    # H = U S V^T: V from the eigenvectors of H^T H, U = H V / S (the third, when the
    # points are coplanar, completes the frame).
    G = np.zeros((3, 3))  # H^T H
    for r in range(3):
        for c in range(3):
            G[r, c] = H[0, r] * H[0, c] + H[1, r] * H[1, c] + H[2, r] * H[2, c]
    _, V = _symmetric_eigen(G)
    U = np.zeros((3, 3))
    for i in range(2):
        u = np.zeros(3)
        for r in range(3):
            u[r] = H[r, 0] * V[0, i] + H[r, 1] * V[1, i] + H[r, 2] * V[2, i]
        norm = np.sqrt((u * u).sum())
        if norm > 0:
            U[:, i] = u / norm
    U[0, 2] = U[1, 0] * U[2, 1] - U[2, 0] * U[1, 1]
    U[1, 2] = U[2, 0] * U[0, 1] - U[0, 0] * U[2, 1]
    U[2, 2] = U[0, 0] * U[1, 1] - U[1, 0] * U[0, 1]
    R = np.zeros((3, 3))
    for r in range(3):
        for c in range(3):
            R[r, c] = V[r, 0] * U[c, 0] + V[r, 1] * U[c, 1] + V[r, 2] * U[c, 2]
    det = (R[0, 0] * (R[1, 1] * R[2, 2] - R[1, 2] * R[2, 1])
           - R[0, 1] * (R[1, 0] * R[2, 2] - R[1, 2] * R[2, 0])
           + R[0, 2] * (R[1, 0] * R[2, 1] - R[1, 1] * R[2, 0]))
    if det < 0:  # a reflection: flip the least certain axis
        for r in range(3):
            for c in range(3):
                R[r, c] -= 2.0 * V[r, 2] * U[c, 2]
    miss = np.full(p, np.inf)
    for j in range(p):
        if not keep[j]:
            continue
        e = 0.0
        for r in range(3):
            moved = mean_now[r]
            for c in range(3):
                moved += R[r, c] * (-off[j, c] - mean_then[c])
            e += (moved - now[j, r]) ** 2
        miss[j] = np.sqrt(e)
    for r in range(3):
        out[r] = mean_now[r]
        for c in range(3):
            out[r] -= R[r, c] * mean_then[c]
    return miss


@_kernel
def _carry(now: np.ndarray, off: np.ndarray, tolerance: float) -> np.ndarray:
    """(3,) where partners now at ``now`` (p, 3) put a point that had offsets ``off`` (p, 3)
    from them, NaN when they disagree by more than ``tolerance``: three or more (not
    nearly collinear) by a rigid fit, refitted without the worst partner while one misses
    by more than ``tolerance``; fewer by the mean of the carried offsets."""
    p = now.shape[0]
    keep = np.ones(p, np.bool_)
    out = np.zeros(3)
    m = p
    while m >= 3:
        mean = np.zeros(3)
        for j in range(p):
            if keep[j]:
                mean += off[j]
        mean /= m
        S = np.zeros((3, 3))
        for j in range(p):
            if keep[j]:
                for r in range(3):
                    for c in range(3):
                        S[r, c] += (off[j, r] - mean[r]) * (off[j, c] - mean[c])
        sv, _ = _symmetric_eigen(S)  # squared singular values of the centred offsets
        if np.sqrt(max(sv[1], 0.0)) <= 0.2 * np.sqrt(max(sv[0], 0.0)):
            break
        miss = _rigid_carry(now, off, keep, out)
        worst = np.argmax(miss)
        if miss[worst] <= tolerance:
            return out
        keep[worst] = False
        m -= 1
    for d in range(3):
        lo, hi, total = np.inf, -np.inf, 0.0
        for j in range(p):
            if keep[j]:
                e = now[j, d] + off[j, d]
                lo, hi, total = min(lo, e), max(hi, e), total + e
        if hi - lo > tolerance:
            return np.full(3, np.nan)
        out[d] = total / m
    return out


@_kernel
def _two_spheres(a: np.ndarray, b: np.ndarray, ra: float, rb: float, guess: np.ndarray
                 ) -> np.ndarray:
    """(3,) the point at ``ra`` from ``a`` and ``rb`` from ``b`` (a circle) nearest ``guess``;
    NaN when the spheres do not meet."""
    axis = b - a
    length = np.sqrt((axis * axis).sum())
    if length < 1e-9:
        return np.full(3, np.nan)
    axis = axis / length
    along = (length * length + ra * ra - rb * rb) / (2.0 * length)
    radius2 = ra * ra - along * along
    if radius2 < 0:
        return np.full(3, np.nan)
    centre = a + along * axis
    out = guess - centre
    out = out - (out * axis).sum() * axis
    norm = np.sqrt((out * out).sum())
    if norm < 1e-9:
        return np.full(3, np.nan)
    return centre + out * (np.sqrt(radius2) / norm)


@_kernel
def partner_prediction(rows: np.ndarray, predicted: np.ndarray, age: np.ndarray,
                       confirmed: np.ndarray, offset: np.ndarray, rigid: np.ndarray,
                       mean: np.ndarray, spread: np.ndarray, tolerance: float,
                       n_partners: int) -> np.ndarray:
    """(len(rows), 3): where rigid partners say each coasting track ``rows`` is in the
    coming frame, NaN where they cannot say (see :meth:`Tracks3D.predict`).

    Each track's partners are its ``n_partners`` steadiest; those measured in the
    last frame (``age`` 1 counted to the coming frame) and confirmed, at their
    ``predicted`` positions, carry it by its ``offset`` from them: three or more
    by a rigid fit (``tolerance`` units), two by the point at its mean distances
    from both nearest where their offsets put it.
    """
    T = predicted.shape[0]
    out = np.full((len(rows), 3), np.nan)
    chosen = np.empty(n_partners, np.int64)
    for i in range(len(rows)):
        row = rows[i]
        k = 0  # the steadiest partners, by insertion into a short sorted list
        for j in range(T):
            if not rigid[row, j]:
                continue
            q = min(k, n_partners - 1) if k == n_partners else k
            if k == n_partners and spread[row, j] >= spread[row, chosen[q]]:
                continue
            while q > 0 and spread[row, chosen[q - 1]] > spread[row, j]:
                chosen[q] = chosen[q - 1]
                q -= 1
            chosen[q] = j
            k = min(k + 1, n_partners)
        use = np.empty(k, np.int64)
        m = 0
        for q in range(k):
            j = chosen[q]
            finite = (np.isfinite(offset[row, j, 0]) and np.isfinite(offset[row, j, 1])
                      and np.isfinite(offset[row, j, 2]))
            if finite and age[j] == 1 and confirmed[j]:
                use[m] = j
                m += 1
        if m >= 3:
            now = np.empty((m, 3))
            off = np.empty((m, 3))
            for q in range(m):
                now[q] = predicted[use[q]]
                off[q] = offset[row, use[q]]
            out[i] = _carry(now, off, tolerance)
        if m == 2 or (m >= 3 and not np.isfinite(out[i]).all()):
            pa, pb = use[0], use[1]
            guess = 0.5 * (predicted[pa] + offset[row, pa] + predicted[pb] + offset[row, pb])
            out[i] = _two_spheres(predicted[pa].copy(), predicted[pb].copy(), mean[row, pa],
                                  mean[row, pb], guess)
    return out


@_kernel
def continuation_pairs(x: np.ndarray, area: np.ndarray, seen_by: np.ndarray,
                       partner_rows: np.ndarray, distance: np.ndarray, spread: np.ndarray,
                       record_area: np.ndarray, position: np.ndarray, reach: np.ndarray,
                       predicted: np.ndarray, coasting: np.ndarray, where_now: np.ndarray,
                       usable: np.ndarray, merge_ratio: float, tolerance: float,
                       alone_reach: float
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which new tracks may continue which lost or coasting ones (see
    :meth:`Tracks3D._reacquire`): (new-track indices, record indices, scores).

    New tracks: ``x`` (R, 3) positions, ``area`` (R, C) blob areas, ``seen_by``
    (R,) cameras. Records: ``partner_rows`` (L, P) rows of their partners (-1:
    none or gone), with the ``distance`` and ``spread`` (L, P) kept to each,
    ``record_area`` (L, C), and either (``coasting``) two predictions
    ``predicted`` (L, 2, 3) within ``reach`` (L,), or a last ``position`` (L, 3)
    within ``reach``. ``where_now`` (T, 3) is each track's position now;
    ``usable`` (T,) the partners that can be asked. The score is the mean
    deviation of the partner distances in units of three spreads plus ``tolerance``. A
    coasting record with no usable partner is continued only within ``alone_reach``.
    """
    R, L, P = x.shape[0], partner_rows.shape[0], partner_rows.shape[1]
    out_i = np.empty(R * L, np.int64)
    out_j = np.empty(R * L, np.int64)
    out_s = np.empty(R * L)
    n = 0
    for j in range(L):
        n_partners = 0
        for q in range(P):
            p = partner_rows[j, q]
            if p >= 0 and usable[p]:
                n_partners += 1
        if n_partners == 0 and not coasting[j]:
            continue
        for i in range(R):
            if coasting[j]:
                gap = np.inf
                for m in range(2):
                    g = np.sqrt((x[i, 0] - predicted[j, m, 0]) ** 2
                                + (x[i, 1] - predicted[j, m, 1]) ** 2
                                + (x[i, 2] - predicted[j, m, 2]) ** 2)
                    gap = min(gap, g)
            else:
                gap = np.sqrt((x[i, 0] - position[j, 0]) ** 2 + (x[i, 1] - position[j, 1]) ** 2
                              + (x[i, 2] - position[j, 2]) ** 2)
            near = gap <= reach[j]
            if not near:
                continue
            close = coasting[j]
            if _merged(area[i], record_area[j], merge_ratio):
                continue
            fits = True
            score = 0.0
            for q in range(P):
                p = partner_rows[j, q]
                if p < 0 or not usable[p]:
                    continue
                d = np.sqrt((x[i, 0] - where_now[p, 0]) ** 2 + (x[i, 1] - where_now[p, 1]) ** 2
                            + (x[i, 2] - where_now[p, 2]) ** 2)
                deviation = abs(d - distance[j, q]) / (3.0 * spread[j, q] + tolerance)
                if not deviation <= 1.0:
                    fits = False
                    break
                score += deviation
            if not fits:
                continue
            if n_partners == 1 and not (seen_by[i] >= 3 or close):
                continue
            # With no partner to vouch for it, a coasting track is re-found only within
            # alone_reach of where it is predicted, not anywhere in its widened gate: a ghost
            # that lingers near where a marker was lost must not take the marker's name.
            if n_partners == 0 and not (close and gap <= alone_reach):
                continue
            out_i[n] = i
            out_j[n] = j
            out_s[n] = score / max(n_partners, 1)
            n += 1
    return out_i[:n], out_j[:n], out_s[:n]


@_kernel
def predict_tracks(x: np.ndarray, v: np.ndarray, age: np.ndarray, confirmed: np.ndarray,
                   offset: np.ndarray, rigid: np.ndarray, mean: np.ndarray, spread: np.ndarray,
                   dt: float, hold: int, gate_mm: float, coast_rate: float, max_gate: float,
                   tolerance: float, n_partners: int) -> tuple[np.ndarray, np.ndarray]:
    """((T, 3) predicted positions, units; (T,) gates, mm) for the coming frame (see
    :meth:`Tracks3D.predict`): each track moves on with its velocity for at most ``hold``
    frames, its gate ``gate_mm`` widening by ``coast_rate`` mm a frame coasted (at most
    ``max_gate``); a coasting track its partners can place (:func:`partner_prediction`)
    is put there, in the gate of a fresh one."""
    T = x.shape[0]
    predicted = np.empty((T, 3))
    gate = np.empty(T)
    n_coasting = 0
    for i in range(T):
        a = age[i] + 1
        step = dt * min(a, hold)
        for d in range(3):
            predicted[i, d] = x[i, d] + v[i, d] * step
        gate[i] = gate_mm + coast_rate * (a - 1)
        if a > 1:
            n_coasting += 1
    if n_coasting:
        rows = np.empty(n_coasting, np.int64)
        m = 0
        for i in range(T):
            if age[i] > 0:
                rows[m] = i
                m += 1
        by_partners = partner_prediction(rows, predicted, age + 1, confirmed, offset, rigid,
                                         mean, spread, tolerance, n_partners)
        for q in range(n_coasting):
            if (np.isfinite(by_partners[q, 0]) and np.isfinite(by_partners[q, 1])
                    and np.isfinite(by_partners[q, 2])):
                predicted[rows[q]] = by_partners[q]
                gate[rows[q]] = gate_mm
    for i in range(T):
        gate[i] = min(gate[i], max_gate)
    return predicted, gate


@_kernel
def grow_pairs(offset: np.ndarray, n_pair: np.ndarray, sum_d: np.ndarray, sum_d2: np.ndarray,
               x: np.ndarray, measured: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The (T, T, 3) offsets and (2, T, T) pair sums grown to the ``n`` tracks of ``x`` (n, 3)
    (the new ones last): offsets between a new track and every track ``measured`` (n,) in
    the last frame, NaN for the others; the new tracks' sums zero."""
    T, n = offset.shape[0], x.shape[0]
    grown = np.full((n, n, 3), np.nan)
    grown_n = np.zeros((2, n, n))
    grown_d = np.zeros((2, n, n))
    grown_d2 = np.zeros((2, n, n))
    for i in range(T):
        for j in range(T):
            for d in range(3):
                grown[i, j, d] = offset[i, j, d]
            for b in range(2):
                grown_n[b, i, j] = n_pair[b, i, j]
                grown_d[b, i, j] = sum_d[b, i, j]
                grown_d2[b, i, j] = sum_d2[b, i, j]
    for i in range(T, n):
        for j in range(n):
            if measured[j]:
                for d in range(3):
                    grown[i, j, d] = x[i, d] - x[j, d]
    for i in range(T):
        if measured[i]:
            for j in range(T, n):
                for d in range(3):
                    grown[i, j, d] = x[i, d] - x[j, d]
    return grown, grown_n, grown_d, grown_d2


@_kernel
def keep_pairs(rows: np.ndarray, offset: np.ndarray, n_pair: np.ndarray, sum_d: np.ndarray,
               sum_d2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The (T, T, 3) offsets and (2, T, T) pair sums of the tracks ``rows`` (m,) only."""
    m = len(rows)
    kept = np.empty((m, m, 3))
    kept_n = np.empty((2, m, m))
    kept_d = np.empty((2, m, m))
    kept_d2 = np.empty((2, m, m))
    for a in range(m):
        i = rows[a]
        for b in range(m):
            j = rows[b]
            for d in range(3):
                kept[a, b, d] = offset[i, j, d]
            for k in range(2):
                kept_n[k, a, b] = n_pair[k, i, j]
                kept_d[k, a, b] = sum_d[k, i, j]
                kept_d2[k, a, b] = sum_d2[k, i, j]
    return kept, kept_n, kept_d, kept_d2


@_kernel
def track_rows(ids: np.ndarray, track_ids: np.ndarray) -> np.ndarray:
    """(k,) the row of each of ``track_ids`` (k,) in ``ids`` (T,) (unique, ascending), -1
    where none; all -2 when ``ids`` are not ascending."""
    T = len(ids)
    out = np.full(len(track_ids), -1, np.int64)
    for i in range(1, T):
        if ids[i] <= ids[i - 1]:
            out[:] = -2
            return out
    for i in range(len(track_ids)):
        lo, hi = 0, T  # binary search: the first row whose id is not below this one
        while lo < hi:
            mid = (lo + hi) // 2
            if ids[mid] < track_ids[i]:
                lo = mid + 1
            else:
                hi = mid
        if lo < T and ids[lo] == track_ids[i]:
            out[i] = lo
    return out


@_kernel
def coasting_candidates(coasting: np.ndarray, rows: np.ndarray, x: np.ndarray, v: np.ndarray,
                        age: np.ndarray, predicted: np.ndarray, gate: np.ndarray,
                        area: np.ndarray, dt: float, unit: float, rigid: np.ndarray,
                        mean: np.ndarray, spread: np.ndarray, n_partners: int
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                   np.ndarray, np.ndarray, np.ndarray]:
    """The coasting tracks ``coasting`` (L,) some new track ``rows`` lies near (see
    :meth:`Tracks3D._reacquire`), within their ``gate`` (mm, times ``unit``) of where
    they are ``predicted`` or where their velocity has taken them, as
    :func:`~.tracks3d._pack` packs records (partner rows, not ids): ((n,) rows,
    (n, P) their ``n_partners`` steadiest rigid partners (-1 pads), mean distances and
    spreads (0 pads), (n, C) usual ``area``, (n, 3) position, (n, 2, 3) the two
    predictions, (n,) gate in units)."""
    L, R, T = len(coasting), len(rows), x.shape[0]
    near = np.zeros(L, np.bool_)
    moved = np.empty((L, 3))
    n = 0
    for a in range(L):
        r = coasting[a]
        step = dt * age[r]
        for d in range(3):
            moved[a, d] = x[r, d] + v[r, d] * step
        g = gate[r] * unit
        for b in range(R):
            i = rows[b]
            d1 = np.sqrt((predicted[r, 0] - x[i, 0]) ** 2 + (predicted[r, 1] - x[i, 1]) ** 2
                         + (predicted[r, 2] - x[i, 2]) ** 2)
            d2 = np.sqrt((moved[a, 0] - x[i, 0]) ** 2 + (moved[a, 1] - x[i, 1]) ** 2
                         + (moved[a, 2] - x[i, 2]) ** 2)
            if not (np.isnan(d1) or np.isnan(d2)) and min(d1, d2) <= g:
                near[a] = True
                n += 1
                break
    out_rows = np.empty(n, np.int64)
    partners = np.full((n, n_partners), -1, np.int64)
    distance = np.zeros((n, n_partners))
    spreads = np.zeros((n, n_partners))
    out_area = np.empty((n, area.shape[1]))
    position = np.empty((n, 3))
    two = np.empty((n, 2, 3))
    out_gate = np.empty(n)
    m = 0
    for a in range(L):
        if not near[a]:
            continue
        r = coasting[a]
        out_rows[m] = r
        k = 0  # the steadiest, in order (ties by row), by insertion into a short sorted list
        for j in range(T):
            if not rigid[r, j]:
                continue
            if k == n_partners and spread[r, j] >= spread[r, partners[m, k - 1]]:
                continue
            q = min(k, n_partners - 1)
            while q > 0 and spread[r, partners[m, q - 1]] > spread[r, j]:
                partners[m, q] = partners[m, q - 1]
                q -= 1
            partners[m, q] = j
            k = min(k + 1, n_partners)
        for q in range(k):
            distance[m, q] = mean[r, partners[m, q]]
            spreads[m, q] = spread[r, partners[m, q]]
        for c in range(area.shape[1]):
            out_area[m, c] = area[r, c]
        for d in range(3):
            position[m, d] = x[r, d]
            two[m, 0, d] = predicted[r, d]
            two[m, 1, d] = moved[a, d]
        out_gate[m] = gate[r] * unit
        m += 1
    return out_rows, partners, distance, spreads, out_area, position, two, out_gate


@_kernel
def confirm_tracks(evidence: np.ndarray, hits: np.ndarray, age: np.ndarray,
                   column: np.ndarray, since: np.ndarray, confirmed: np.ndarray, frame: int,
                   birth_evidence: float, birth_frames: int, young_frames: int) -> np.ndarray:
    """Confirm (in ``confirmed``) the tracks with ``birth_evidence`` and ``birth_frames``
    hits; return the rows that may continue a lost track (see :meth:`Tracks3D._confirm`):
    seen now, on their second frame or later, with no column or one given at most
    ``young_frames`` frames ago (``since``)."""
    T = len(evidence)
    out = np.empty(T, np.int64)
    n = 0
    for i in range(T):
        if evidence[i] >= birth_evidence and hits[i] >= birth_frames:
            confirmed[i] = True
        if age[i] != 0 or hits[i] < 2:
            continue
        if column[i] < 0:
            out[n] = i
            n += 1
        elif frame - since[i] <= young_frames:
            out[n] = i
            n += 1
    return out[:n]


@_kernel
def point_columns(rows_of: np.ndarray, column: np.ndarray, confirmed: np.ndarray
                  ) -> np.ndarray:
    """(k,) the output column of each point's track ``rows_of`` (k,) (-1: none), -1 where
    there is none or it is tentative."""
    out = np.full(len(rows_of), -1, np.int64)
    for i in range(len(rows_of)):
        r = rows_of[i]
        if r >= 0 and confirmed[r]:
            out[i] = column[r]
    return out


@_kernel
def scatter_columns(column: np.ndarray, xyz: np.ndarray, residual: np.ndarray,
                    pois: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frame's points (``xyz`` (k, 3), ``residual`` (k,), ``pois`` (k, C)) in their output
    ``column`` (k,) (-1: none) of ``n``: ((n, 3) positions, (n,) residuals, NaN where no
    point; (n, C) which cameras each used)."""
    C = pois.shape[1]
    out_xyz = np.full((n, 3), np.nan)
    out_residual = np.full(n, np.nan)
    cameras = np.zeros((n, C), np.bool_)
    for k in range(len(column)):
        c = column[k]
        if c < 0:
            continue
        for d in range(3):
            out_xyz[c, d] = xyz[k, d]
        out_residual[c] = residual[k]
        for j in range(C):
            cameras[c, j] = pois[k, j] >= 0
    return out_xyz, out_residual, cameras
