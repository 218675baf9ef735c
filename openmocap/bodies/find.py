"""Finding the rigid bodies in a take's reconstructed markers (``openmocap bodies``).

The columns of a marker table are track fragments: one marker may be several columns (its
track broke and started again). :func:`find_bodies`

1. measures every pair of moving columns seen together long enough: the median and the
   spread (robust standard deviation) of their distance;
2. splits the spreads into rigid and not at their widest gap (on a log scale): pairs on one
   body spread by the reconstruction's noise (sub-millimetre), pairs on different bodies by
   their motion (centimetres and more), so the threshold is the data's own;
3. joins the rigid pairs into clusters, and within a cluster merges the fragments of one
   marker (never seen together, the same distances to the others);
4. takes each cluster of 3 or more markers as a body, ``body1``..., with its layout
   averaged over every frame (Procrustes: each frame fitted with Kabsch and brought into
   the body frame), centred on its centroid (the pivot), axes the world's at the frame
   the layout started from;
5. warns when two bodies are too alike for :class:`~openmocap.bodies.solve.BodySolver` to
   tell apart, giving the distances.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from openmocap.bodies.model import RigidBody
from openmocap.bodies.solve import TOLERANCE_MM
from openmocap.reconstruction.rigid import rigid_fit

MIN_TOGETHER_S = 0.3
"""Two columns are compared only if seen together this long (s)."""
MIN_TRAVEL_MM = 50.0
"""A column that moves less than this (its positions' 5-95 % range) is static: a static
reflection, or a marker lying still, whose distances say nothing of rigidity."""
MAX_RIGID_SPREAD_MM = 5.0
"""Whatever the gap says: a pair whose distance spreads more than this is not rigid."""
NOISE_FACTOR = 5.0
"""The rigid threshold is at most this many times the tightest pairs' spread."""
MIN_TURN_DEG = 30.0
"""A marker seen less often than the body's others joins it only if it kept its place while
the body turned this much."""
MIN_GAP_RATIO = 3.0
"""The widest gap must separate the rigid spreads from the others by this factor."""


@dataclass
class FoundBodies:
    """What :func:`find_bodies` found.

    bodies : the bodies, ``body1``... in order of first appearance.
    columns : for each body, per marker, the table columns (fragments) that are it.
    noise_mm : the rigid pairs' median distance spread (robust std), mm.
    threshold_mm : the spread below which a pair was taken as rigid, mm.
    warnings : bodies too alike to tell apart, with their distances.
    """

    bodies: list[RigidBody]
    columns: list[list[list[int]]]
    noise_mm: float
    threshold_mm: float
    warnings: list[str] = field(default_factory=list)


def pair_statistics(xyz: np.ndarray, min_together: int) -> tuple[np.ndarray, ...]:
    """(together, median, spread, travel) of every pair of columns of ``xyz`` (F, n, 3) mm:
    frames seen together (n, n) int, the distance's median and robust standard deviation
    (n, n) mm (NaN where seen together fewer than ``min_together`` frames), and each
    column's travel (n,) mm."""
    n = xyz.shape[1]
    seen = np.isfinite(xyz).all(axis=-1)
    together = seen.T.astype(np.int64) @ seen.astype(np.int64)
    median = np.full((n, n), np.nan)
    spread = np.full((n, n), np.nan)
    with np.errstate(invalid="ignore"):
        lo, hi = np.nanpercentile(xyz, [5, 95], axis=0) if len(xyz) else (xyz[0], xyz[0])
    travel = np.nan_to_num(np.linalg.norm(hi - lo, axis=-1))
    for i in range(n):
        partners = np.flatnonzero((together[i] >= min_together) & (np.arange(n) > i))
        if not len(partners):
            continue
        d = np.linalg.norm(xyz[:, i:i + 1] - xyz[:, partners], axis=-1)  # (F, k), NaN unseen
        q = np.nanpercentile(d, [25, 50, 75], axis=0)
        median[i, partners] = median[partners, i] = q[1]
        spread[i, partners] = spread[partners, i] = (q[2] - q[0]) / 1.349
    return together, median, spread, travel


def rigid_threshold(spreads: np.ndarray) -> float | None:
    """The spread (mm) that separates rigid pairs from the rest.

    The tightest pairs (the median of the 6 lowest spreads: one 4-marker body's pairs)
    give the noise; the threshold is the geometric middle of the widest gap (at least
    :data:`MIN_GAP_RATIO`) between sorted log spreads with 3 pairs or more below it, but
    never above :data:`NOISE_FACTOR` times that noise nor :data:`MAX_RIGID_SPREAD_MM`
    (without such a gap, those limits). None when fewer than 3 pairs are within it."""
    s = np.sort(spreads[np.isfinite(spreads)])
    s = np.maximum(s, 1e-3)
    if len(s) < 3:
        return None
    limit = min(NOISE_FACTOR * float(np.median(s[:6])), MAX_RIGID_SPREAD_MM)
    threshold = limit
    if len(s) > 3:
        gaps = np.diff(np.log(s))
        gaps[:2] = -np.inf  # at least 3 pairs below (a triangle)
        gaps[s[:-1] > limit] = -np.inf
        k = int(np.argmax(gaps))
        if np.isfinite(gaps[k]) and gaps[k] >= np.log(MIN_GAP_RATIO):
            threshold = min(float(np.sqrt(s[k] * s[k + 1])), limit)
    if (s <= threshold).sum() < 3:
        return None
    return threshold


def find_bodies(xyz: np.ndarray, rate: float, tolerance: float = TOLERANCE_MM) -> FoundBodies:
    """The rigid bodies among the columns of ``xyz`` (F, n, 3) mm (NaN where unseen).

    ``rate`` (Hz) turns :data:`MIN_TOGETHER_S` into frames; ``tolerance`` (mm) is the
    solver's, for the warning about bodies too alike. Returns no body when nothing is
    rigid (the caller decides what that means).
    """
    xyz = np.asarray(xyz, np.float64)
    min_together = max(10, int(round(MIN_TOGETHER_S * rate)))
    together, median, spread, travel = pair_statistics(xyz, min_together)
    moving = travel >= MIN_TRAVEL_MM
    candidate = np.isfinite(spread) & moving[:, None] & moving[None]
    iu = np.triu_indices(len(spread), 1)
    threshold = rigid_threshold(spread[iu][candidate[iu]])
    if threshold is None:
        return FoundBodies([], [], float("nan"), float("nan"))
    rigid = candidate & (spread <= threshold)
    noise = float(np.median(spread[rigid]))
    merge_tol = max(threshold, 4.0 * noise)
    seen = np.isfinite(xyz).all(axis=-1)
    first = np.where(seen.any(axis=0), np.argmax(seen, axis=0), len(xyz))

    clusters = _components(rigid)
    found: list[tuple[int, list[list[int]]]] = []
    for cluster in clusters:
        markers = _merge_fragments(cluster, rigid, median, together, xyz, merge_tol)
        markers = [m for m in markers if sum(_rigid_partners(m, markers, rigid)) >= 2]
        if len(markers) >= 3:
            markers = _absorb(markers, xyz, merge_tol, 2.0 * noise)
        if markers is not None and len(markers) >= 3:
            found.append((min(int(first[c]) for m in markers for c in m), markers))
    found.sort(key=lambda f: f[0])
    bodies, columns = [], []
    for k, (_, markers) in enumerate(found):
        markers = sorted(markers, key=lambda m: min(first[m]))
        layout = body_layout(_track(xyz, markers), merge_tol)
        if layout is None:
            continue
        name = f"body{len(bodies) + 1}"
        bodies.append(RigidBody(name, len(bodies) + 1, layout,
                                tuple(f"{name}_{j + 1}" for j in range(len(layout))),
                                np.zeros(3)))
        columns.append([list(m) for m in markers])
        del k
    return FoundBodies(bodies, columns, noise, threshold, too_alike(bodies, tolerance))


def _track(xyz: np.ndarray, markers: list[list[int]]) -> np.ndarray:
    """(F, N, 3): each marker's samples, from the first of its columns that has one."""
    seen = np.isfinite(xyz).all(axis=-1)
    track = np.full((len(xyz), len(markers), 3), np.nan)
    for j, cols in enumerate(markers):
        for c in cols:
            fill = seen[:, c] & ~np.isfinite(track[:, j]).all(axis=1)
            track[fill, j] = xyz[fill, c]
    return track


def _absorb(markers: list[list[int]], xyz: np.ndarray, tol: float, still: float
            ) -> list[list[int]] | None:
    """The markers of a cluster, the short ones checked in the frame of the long ones.

    The markers seen in a quarter as many frames as the most seen one at least (3 or more
    of them) make the core; each other marker is brought into the core's body frame in the
    frames that see it with 3 core markers: one that stays put (its median distance to its
    median place within ``tol`` mm) is merged with the core marker at that place (when
    seldom seen with it); one that stays put as well as a marker does (within ``still``
    mm) while the body turns by :data:`MIN_TURN_DEG` or more (a ghost, two markers'
    images wrongly matched, moves with the body until it turns) is kept as a marker of its
    own; any other is dropped. None: no core."""
    seen = np.isfinite(xyz).all(axis=-1)
    counts = np.array([seen[:, m].any(axis=1).sum() for m in markers])
    is_core = counts >= 0.25 * counts.max()
    core = [m for m, c in zip(markers, is_core, strict=True) if c]
    if len(core) < 3:
        return None
    rest = [m for m, c in zip(markers, is_core, strict=True) if not c]
    if not rest:
        return markers
    track = _track(xyz, core)
    layout = body_layout(track, tol)
    if layout is None:
        return None
    shown = np.isfinite(track).all(axis=-1)
    frames = np.flatnonzero(shown.sum(axis=1) >= 3)
    if not len(frames):
        return core
    R, t, _ = rigid_fit(np.broadcast_to(layout, track[frames].shape), track[frames],
                        shown[frames].astype(np.float64))
    out = [list(m) for m in core]
    for m in rest:
        sample = _track(xyz, [m])[frames, 0]
        ok = np.isfinite(sample).all(axis=1)
        if ok.sum() < 5:
            continue
        local = np.einsum("fji,fj->fi", R[ok], sample[ok] - t[ok])
        place = np.median(local, axis=0)
        drift = float(np.median(np.linalg.norm(local - place, axis=1)))
        if drift > tol:
            continue  # not rigid with the core
        near = np.linalg.norm(layout - place, axis=1)
        j = int(np.argmin(near))
        overlap = int((seen[:, m].any(axis=1) & shown[:, j]).sum())
        if near[j] <= tol and overlap <= max(2.0, 0.25 * ok.sum()):
            out[j] += m
        elif near.min() > 2 * tol and drift <= still and _turned(R[ok]) >= MIN_TURN_DEG:
            out.append(list(m))
    return out


def _turned(R: np.ndarray) -> float:
    """The largest angle (degrees) between the rotations ``R`` (k, 3, 3) and the first."""
    cos = (np.einsum("kij,ij->k", R, R[0]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max())


def _components(edges: np.ndarray) -> list[list[int]]:
    """Connected components (of 3 columns or more) of a boolean adjacency matrix."""
    n = len(edges)
    label = np.full(n, -1)
    out = []
    for start in range(n):
        if label[start] >= 0 or not edges[start].any():
            continue
        stack, members = [start], []
        label[start] = start
        while stack:
            i = stack.pop()
            members.append(i)
            for j in np.flatnonzero(edges[i] & (label < 0)):
                label[j] = start
                stack.append(int(j))
        if len(members) >= 3:
            out.append(sorted(members))
    return out


def _merge_fragments(cluster: list[int], rigid: np.ndarray, median: np.ndarray,
                     together: np.ndarray, xyz: np.ndarray, tol: float) -> list[list[int]]:
    """The cluster's columns grouped by marker. Starting from one group per column, two
    groups merge when their distances to at least 2 other groups agree within ``tol`` mm
    and they are seen together in few frames (2, or a quarter of the shorter one's: a track
    that started again before the old one ended, one of the two astray) or only at the
    same place (within ``tol``); the best agreeing pair first, until none is left."""
    seen = np.isfinite(xyz).all(axis=-1)
    groups = [[c] for c in cluster]
    while len(groups) > 2:
        k = len(groups)
        dist = np.full((k, k), np.nan)
        for a in range(k):
            for b in range(a + 1, k):
                pairs = rigid[np.ix_(groups[a], groups[b])]
                if pairs.any():
                    dist[a, b] = dist[b, a] = median[np.ix_(groups[a], groups[b])][pairs].mean()
        frames = [seen[:, g].any(axis=1) for g in groups]
        best, best_err = None, np.inf
        single = []  # pairs that agree on one common partner only
        for a in range(k):
            for b in range(a + 1, k):
                common = np.isfinite(dist[a]) & np.isfinite(dist[b])
                common[[a, b]] = False
                if not common.any():
                    continue
                err = float(np.abs(dist[a, common] - dist[b, common]).max())
                if err > tol or (common.sum() >= 2 and err >= best_err):
                    continue
                overlap = int((frames[a] & frames[b]).sum())
                allowed = max(2.0, 0.25 * min(frames[a].sum(), frames[b].sum()))
                if overlap > allowed and not _same_place(xyz, groups[a], groups[b], tol):
                    continue
                if common.sum() >= 2:
                    best, best_err = [(a, b)], err
                else:
                    single.append((a, b, err))
        if best is None:
            # Several markers' tracks broke at once: a pair of them before (a, c) and after
            # (b, d) agree on their common partner and on the distance between the two.
            for (a, b, e1), (c, d, e2) in itertools.combinations(single, 2):
                if len({a, b, c, d}) < 4 or not (np.isfinite(dist[a, c])
                                                and np.isfinite(dist[b, d])):
                    continue
                err = max(e1, e2, abs(dist[a, c] - dist[b, d]))
                if err <= tol and err < best_err:
                    best, best_err = [(a, b), (c, d)], err
        if best is None:
            break
        drop = []
        for a, b in best:
            groups[a] = groups[a] + groups[b]
            drop.append(b)
        for b in sorted(drop, reverse=True):
            del groups[b]
    return groups


def _same_place(xyz: np.ndarray, one: list[int], other: list[int], tol: float) -> bool:
    """Every column of ``one`` lies within ``tol`` mm of every column of ``other`` wherever
    both are seen."""
    d = np.linalg.norm(xyz[:, one][:, :, None] - xyz[:, other][:, None], axis=-1)
    both = np.isfinite(d)
    return bool(both.any() and (d[both] <= tol).all())


def _rigid_partners(marker: list[int], markers: list[list[int]], rigid: np.ndarray
                    ) -> list[bool]:
    return [bool(rigid[np.ix_(marker, other)].any()) for other in markers if other is not marker]


def body_layout(track: np.ndarray, tol: float, rounds: int = 4) -> np.ndarray | None:
    """(N, 3) layout, mm, centred on its centroid, from one body's markers over time
    ``track`` (F, N, 3): started from the frame that sees most of them (its axes the
    world's), then refined by Procrustes averaging over every frame that sees 3 or more
    (frames that fit worse than ``tol`` mm on average are left out). None when no frame
    sees 3."""
    seen = np.isfinite(track).all(axis=-1)
    count = seen.sum(axis=1)
    use = count >= 3
    if not use.any():
        return None
    ref = int(np.argmax(count))
    layout = track[ref].copy()
    frames = track[use]
    w = seen[use].astype(np.float64)
    for _ in range(rounds):
        known = np.isfinite(layout).all(axis=1)
        weight = w * known
        fit = weight.sum(axis=1) >= 3
        R, t, _ = rigid_fit(np.broadcast_to(layout, frames.shape)[fit], frames[fit], weight[fit])
        local = np.einsum("fji,fnj->fni", R, frames[fit] - t[:, None])  # R^T (x - t)
        err = np.linalg.norm(local - layout, axis=-1)
        used = weight[fit] > 0
        good = np.where(used, err, 0.0).sum(axis=1) <= tol * used.sum(axis=1)
        if good.sum() < 1:
            break
        inlier = (w[fit][good] > 0)[..., None]
        total = np.where(inlier, local[good], 0.0).sum(axis=0)
        count = inlier.sum(axis=0)
        new = np.where(count > 0, total / np.maximum(count, 1), np.nan)
        layout = np.where(np.isfinite(new), new, layout)
    if not np.isfinite(layout).all():
        return None
    return layout - layout.mean(axis=0)


def signature_gap(a: np.ndarray, b: np.ndarray) -> tuple[float, tuple[int, ...]]:
    """The largest difference (mm) between the pairwise distances of layouts ``a`` and
    ``b`` (same size) under the marker matching that makes it smallest, and that matching
    (b's marker for each of a's)."""
    n = len(a)
    i, j = np.triu_indices(n, 1)
    da = np.linalg.norm(a[i] - a[j], axis=1)
    best, match = np.inf, tuple(range(n))
    perms = itertools.permutations(range(n)) if n <= 7 else [tuple(np.argsort(
        np.linalg.norm(b - b.mean(0), axis=1))[np.argsort(np.argsort(
            np.linalg.norm(a - a.mean(0), axis=1)))])]
    for p in perms:
        q = b[list(p)]
        gap = float(np.abs(da - np.linalg.norm(q[i] - q[j], axis=1)).max())
        if gap < best:
            best, match = gap, tuple(p)
    return best, match


def too_alike(bodies: list[RigidBody], tolerance: float = TOLERANCE_MM) -> list[str]:
    """A warning for each pair of bodies with as many markers whose distances all agree
    within twice ``tolerance`` (mm) under some marker matching: the solver cannot tell them
    apart by their signature (only by following them from a frame where they are apart)."""
    out = []
    for a, b in itertools.combinations(bodies, 2):
        if len(a.layout) != len(b.layout):
            continue
        gap, match = signature_gap(a.layout, b.layout)
        if gap < 2.0 * tolerance:
            i, j = np.triu_indices(len(a.layout), 1)
            da = a.distances[i, j]
            db = b.distances[np.array(match)[i], np.array(match)[j]]
            pairs = ", ".join(f"{x:.1f}/{y:.1f}" for x, y in zip(da, db, strict=True))
            out.append(f"bodies {a.name} and {b.name} are too alike to tell apart: their "
                       f"distances differ by {gap:.1f} mm at most (< {2 * tolerance:g}); "
                       f"{a.name}/{b.name} mm: {pairs}")
    return out
