"""Labelled POIs in one camera: frame 0's binding, then a 2D tracker.

And :class:`Feedback3D`: where the reconstruction placed a marker that a
camera's tracker lost or followed onto another marker, the tracker is put
back on the POI at the marker's projection.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from openmocap.labels.labels_file import bind_labels
from openmocap.reconstruction.triangulation import (
    UNDISTORT_ITERATIONS,
    UNDISTORT_TOLERANCE_PX,
    CameraArrays,
    project_pixel,
    project_points,
    solve_point,
    undistort_pixel,
)
from openmocap.tracking.base import Tracker2D
from openmocap.tracking.gating import gated_pairs
from openmocap.types import CameraView, Markers3D, POIs, Tracked2D


class LabelTracking:
    """One camera's labels: bound to POIs in the first frame, then tracked.

    ``clicks`` maps label -> (x, y) px in the first frame (SPEC section 3);
    a label with no POI within ``bind_distance`` px, or not clicked in this
    camera, starts unseen (NaN). With ``merge_ratio``, a label whose POI is
    that many times larger than its usual area (a running mean) is on a
    blob that merges it with another marker: the label follows the blob but
    is not counted as measured, since the blob's centroid is neither marker.
    """

    def __init__(
        self,
        tracker: Tracker2D,
        names: list[str],
        clicks: dict[str, tuple[float, float]],
        bind_distance: float,
        dt: float,
        merge_ratio: float | None = None,
    ) -> None:
        self.tracker = tracker
        self.names = list(names)
        self._names = np.array(self.names, dtype=object)
        self.clicks = clicks
        self.bind_distance = bind_distance
        self.dt = dt
        self.merge_ratio = merge_ratio
        self.area = np.full(len(names), np.nan)
        """(m,) px: each label's usual blob area in this camera, NaN until measured."""
        self.started = False

    def step(self, pois: POIs) -> Tracked2D:
        """This frame's labelled state; names the measured POIs in ``pois.labels``."""
        if self.started:
            tracked = self.tracker.update(pois)
        else:
            tracked = self._start(pois)
        rows, columns = _matched(tracked, pois.xy)
        area = pois.area[columns].astype(np.float64)
        if self.merge_ratio is not None:
            merged = area > self.merge_ratio * self.area[rows]  # NaN area: never merged
            tracked.measured[rows[merged]] = False
            rows, columns, area = rows[~merged], columns[~merged], area[~merged]
        usual = self.area[rows]
        self.area[rows] = np.where(np.isnan(usual), area, 0.9 * usual + 0.1 * area)
        pois.labels[columns] = self._names[rows]
        return tracked

    def accepts(self, rows: np.ndarray, area: np.ndarray) -> np.ndarray:
        """(k, n) bool: whether label ``rows[i]`` may take a POI of ``area[j]`` px."""
        if self.merge_ratio is None:
            return np.ones((len(rows), len(area)), dtype=bool)
        limit = self.merge_ratio * self.area[rows]
        return ~(area[None, :] > limit[:, None])

    def _start(self, pois: POIs) -> Tracked2D:
        self.started = True
        bound = bind_labels(self.clicks, pois.xy, self.bind_distance)
        xy = np.full((len(self.names), 2), np.nan)
        rows = [i for i, name in enumerate(self.names) if name in bound]
        xy[rows] = pois.xy[[bound[self.names[i]] for i in rows]]
        measured = np.zeros(len(self.names), dtype=bool)
        measured[rows] = True
        self.tracker.start(self.names, xy, self.dt)
        return Tracked2D(list(self.names), xy, measured)


def _matched(tracked: Tracked2D, pois_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(label rows, POI rows) of the measured labels: the POI at each one's position."""
    return _sitting_on(
        np.ascontiguousarray(tracked.xy, dtype=np.float64),
        np.ascontiguousarray(tracked.measured, dtype=np.bool_),
        np.ascontiguousarray(pois_xy, dtype=np.float64).reshape(-1, 2),
        1e-9,
    )


@njit(cache=True, nogil=True)
def _sitting_on(xy, measured, pois_xy, tolerance):
    """Rows of ``measured`` labels at ``xy`` (m, 2) and the first POI of ``pois_xy``
    (n, 2) within ``tolerance`` px of each (in both coordinates)."""
    rows = np.empty(xy.shape[0], dtype=np.intp)
    cols = np.empty(xy.shape[0], dtype=np.intp)
    k = 0
    for i in range(xy.shape[0]):
        if not measured[i]:
            continue
        for j in range(pois_xy.shape[0]):
            if (abs(pois_xy[j, 0] - xy[i, 0]) <= tolerance
                    and abs(pois_xy[j, 1] - xy[i, 1]) <= tolerance):
                rows[k] = i
                cols[k] = j
                k += 1
                break
    return rows[:k], cols[:k]


JITTER_MM = 10.0
"""How far a marker may stray from a constant-velocity prediction, whatever the rate, mm."""
MAX_ACCELERATION = 15_000.0
"""How fast a marker's velocity is taken to change while it is missing, mm/s^2."""


class Feedback3D:
    """The 3D result keeping every camera's labels on their markers.

    Each frame:

    - :meth:`before` (after 2D tracking, before reconstruction) withdraws a
      camera's measurement of a label that lies too far from the projection
      of the label's predicted 3D position (constant velocity from where it
      was last reconstructed, for up to ``max_coast`` frames): that camera's
      tracker has followed something else, and restarts from the projection.
      The tolerance is ``2 * radius_px`` plus :meth:`allowance` at the
      marker's depth.
    - :meth:`after` (after reconstruction) gives every reconstructed marker
      that a camera did not contribute to the free POI nearest its
      projection, within ``radius_px`` and unambiguous (no other marker
      projects as near). A label measured in one camera only is looked for
      in the others: a free POI near its epipolar line in a second camera
      whose triangulation a third camera confirms, the only such candidate.
      Returns the markers that gained cameras, to triangulate again.
    - :meth:`remember` keeps the frame's final positions for the next prediction.
    """

    def __init__(
        self,
        rig: CameraArrays,
        tracking: list[LabelTracking],
        radius_px: float,
        dt: float,
        mm_per_unit: float = 1.0,
        max_coast: int = 50,
    ) -> None:
        self.rig = rig
        self.tracking = tracking
        self.trackers = [t.tracker for t in tracking]
        self.radius = radius_px
        self.dt = dt
        self.mm_per_unit = mm_per_unit
        self.max_coast = max_coast
        self._position: np.ndarray | None = None  # (m, 3) where last reconstructed
        self._velocity: np.ndarray | None = None  # (m, 3) per frame
        self._age: np.ndarray | None = None  # (m,) frames since then

    def predict(self) -> tuple[np.ndarray, np.ndarray] | None:
        """((m, 3) predicted positions, NaN where unknown; (m,) frames since last seen)."""
        if self._position is None:
            return None
        age = self._age + 1  # frames from the last reconstruction to this one
        predicted = self._position + self._velocity * age[:, None]
        predicted[age > self.max_coast] = np.nan
        return predicted, age

    def before(self, views: list[CameraView]) -> None:
        prediction = self.predict()
        if prediction is None or not np.isfinite(prediction[0]).any():
            return
        predicted, age = prediction
        projected = project_points(self.rig, predicted)
        tracked = [view.tracked for view in views]
        astray = _astray(
            np.stack([t.xy for t in tracked]), np.stack([t.measured for t in tracked]),  # type: ignore[union-attr]
            projected, predicted, self.rig.R, self.rig.t, self.rig.K[:, 0, 0],
            2 * self.radius, self.allowance(age) / self.mm_per_unit,
        )
        for c, rows in enumerate(astray):
            if rows.any():
                rows = np.flatnonzero(rows)
                self._withdraw(c, tracked[c], rows, projected[c, rows])  # type: ignore[arg-type]

    def allowance(self, age: np.ndarray) -> np.ndarray:
        """(m,) mm: how far from its prediction a marker missing ``age`` frames may be."""
        return JITTER_MM + 0.5 * MAX_ACCELERATION * (age * self.dt) ** 2

    def after(self, views: list[CameraView], markers: Markers3D) -> np.ndarray:
        gained = np.zeros(len(markers.names), dtype=bool)
        found = np.isfinite(markers.xyz).all(axis=1)
        projected = project_points(self.rig, markers.xyz)  # (C, m, 2)
        free = [self._free(c, v, markers, projected[c], found) for c, v in enumerate(views)]
        for c, view in enumerate(views):
            tracked = view.tracked
            assert tracked is not None
            want = np.flatnonzero(found & ~markers.cameras[:, c])
            if len(want) == 0:
                continue
            allowed = self.tracking[c].accepts(want, view.pois.area[free[c]])
            take, where = gated_pairs(
                projected[c, want], view.pois.xy[free[c]], self.radius, squared=False,
                allowed=allowed,
            )
            if len(take):
                self._give(c, tracked, want[take], view.pois.xy[free[c][where]])
                gained[want[take]] = True
                free[c] = np.delete(free[c], where)
            keep = tracked.measured[want]  # measured, and not given a POI here: withdrawn
            keep[take] = False
            rejected = want[keep]
            if len(rejected):
                self._withdraw(c, tracked, rejected, projected[c, rejected])
        measured = np.stack([v.tracked.measured for v in views])  # type: ignore[union-attr]
        alone = np.flatnonzero(~found & (measured.sum(axis=0) == 1))
        if len(alone):
            gained[alone] |= self._seed(views, free, alone, np.argmax(measured[:, alone], axis=0))
        return gained

    def remember(self, markers: Markers3D) -> None:
        xyz = markers.xyz
        seen = np.isfinite(xyz).all(axis=1)
        if self._position is None:
            self._position = xyz.copy()
            self._velocity = np.zeros_like(xyz)
            self._age = np.where(seen, 0, self.max_coast + 1)
            return
        first = seen & (self._age > self.max_coast)
        again = seen & ~first
        steps = (self._age[again] + 1)[:, None]
        self._velocity[again] = (xyz[again] - self._position[again]) / steps
        self._velocity[first] = 0.0
        self._position[seen] = xyz[seen]
        self._age += 1
        self._age[seen] = 0

    def _free(
        self, c: int, view: CameraView, markers: Markers3D, projected: np.ndarray,
        found: np.ndarray,
    ) -> np.ndarray:
        """POIs of camera ``c`` that no used label sits on and no two markers project near."""
        tracked = view.tracked
        assert tracked is not None
        taken = tracked.xy[markers.cameras[:, c] & tracked.measured]
        return _free_unambiguous(
            np.ascontiguousarray(view.pois.xy, dtype=np.float64).reshape(-1, 2),
            np.ascontiguousarray(taken, dtype=np.float64),
            np.ascontiguousarray(projected[found]), float(self.radius),
        )

    def _seed(self, views: list[CameraView], free: list[np.ndarray], rows: np.ndarray,
              cameras: np.ndarray) -> np.ndarray:
        """Find labels ``rows``, each measured in ``cameras[i]`` only, in two more cameras
        (see :func:`_seed_labels`), from the ``free`` POIs of each camera. Returns
        (len(rows),) which were found."""
        offset = np.zeros(len(views) + 1, np.int64)
        np.cumsum([len(v.pois) for v in views], out=offset[1:])
        is_free = np.zeros(offset[-1], np.bool_)
        for c, rows_free in enumerate(free):
            is_free[offset[c] + rows_free] = True
        xy = np.ascontiguousarray(np.concatenate([v.pois.xy for v in views]), np.float64)
        point = np.stack([views[a].tracked.xy[row]  # type: ignore[union-attr]
                          for row, a in zip(rows.tolist(), cameras.tolist(), strict=True)])
        rig = self.rig
        P, scale, centre = rig.conditioned
        chosen = _seed_labels(
            np.ascontiguousarray(cameras, np.int64), np.ascontiguousarray(point, np.float64),
            xy, offset, is_free, rig.K, rig.dist, rig.R, rig.t, P, scale, centre,
            float(self.radius), UNDISTORT_ITERATIONS, UNDISTORT_TOLERANCE_PX)
        for i, row in enumerate(rows.tolist()):
            for c in np.flatnonzero(chosen[i] >= 0).tolist():
                tracked = views[c].tracked
                assert tracked is not None
                poi = int(chosen[i, c])
                self._give(c, tracked, np.array([row]), views[c].pois.xy[[poi]])
        return (chosen >= 0).any(axis=1)

    def _give(self, c: int, tracked: Tracked2D, rows: np.ndarray, xy: np.ndarray) -> None:
        self.trackers[c].correct(rows, xy, measured=True)
        tracked.xy[rows] = xy
        tracked.measured[rows] = True

    def _withdraw(self, c: int, tracked: Tracked2D, rows: np.ndarray, xy: np.ndarray) -> None:
        self.trackers[c].correct(rows, xy, measured=False)
        tracked.xy[rows] = xy
        tracked.measured[rows] = False


@njit(cache=True, nogil=True)
def _astray(xy, measured, projected, predicted, R, t, focal, base_px, allowance):
    """(C, m) bool: the measured labels (``xy`` (C, m, 2), ``measured`` (C, m)) farther
    from their predicted marker's projection than ``base_px`` plus ``allowance`` (m,),
    in calibration units, seen at the marker's depth in each camera."""
    n_cams, m = measured.shape
    out = np.zeros((n_cams, m), dtype=np.bool_)
    for c in range(n_cams):
        for i in range(m):
            if not measured[c, i]:
                continue
            depth = (R[c, 2, 0] * predicted[i, 0] + R[c, 2, 1] * predicted[i, 1]
                     + R[c, 2, 2] * predicted[i, 2] + t[c, 2])
            tolerance = base_px + allowance[i] * focal[c] / depth
            distance = np.hypot(xy[c, i, 0] - projected[c, i, 0], xy[c, i, 1] - projected[c, i, 1])
            out[c, i] = distance > tolerance
    return out


@njit(cache=True, nogil=True)
def _free_unambiguous(pois_xy, taken_xy, projections, radius):
    """Indices of the POIs (n, 2) that no label of ``taken_xy`` (k, 2) sits on (within
    1e-6 px) and that at most one of ``projections`` (p, 2) lies within ``radius`` of."""
    out = np.empty(pois_xy.shape[0], dtype=np.intp)
    k = 0
    radius2 = radius * radius
    for j in range(pois_xy.shape[0]):
        x, y = pois_xy[j, 0], pois_xy[j, 1]
        taken = False
        for i in range(taken_xy.shape[0]):
            if max(abs(x - taken_xy[i, 0]), abs(y - taken_xy[i, 1])) <= 1e-6:
                taken = True
                break
        if taken:
            continue
        near = 0
        for i in range(projections.shape[0]):
            dx, dy = x - projections[i, 0], y - projections[i, 1]
            if dx * dx + dy * dy <= radius2:
                near += 1
        if near <= 1:
            out[k] = j
            k += 1
    return out[:k]


@njit(cache=True, nogil=True)
def _seed_labels(cameras, point, xy, offset, free, K, dist, R, t, P, scale, centre, radius,
                 iterations, tolerance_px):
    """For each label measured in one camera only (``cameras`` (r,), at ``point`` (r, 2)
    px), in order: the free POIs of two more cameras that see it, as (r, C) POI rows
    (-1: none; a row of -1 where the label was not found). ``xy`` (n, 2) px are all
    cameras' POIs, camera c's at rows ``offset[c]:offset[c + 1]``; ``free`` (n,) which
    are free (updated as labels take them); the rig as
    :class:`~openmocap.reconstruction.triangulation.CameraArrays` holds it, ``P``,
    ``scale``, ``centre`` its conditioned projections.

    Every free POI of every other camera is a candidate partner; a candidate whose
    two-view triangulation reprojects within half of ``radius`` px in both views, and
    that the nearest free POI of some third camera confirms (as near), counts. The
    label is given (the first candidate with its confirmations) only if all such
    candidates agree within 10 units."""
    C, n = len(offset) - 1, len(xy)
    step_tolerance = 1e-3 * tolerance_px / K[:, 0, 0].max()
    owner = np.empty(n, np.int64)
    normal = np.empty((n, 2))
    for c in range(C):
        for g in range(offset[c], offset[c + 1]):
            owner[g] = c
            normal[g, 0], normal[g, 1] = undistort_pixel(
                K, dist, c, xy[g, 0], xy[g, 1], iterations, tolerance_px, step_tolerance)
    tight = radius / 2
    chosen = np.full((len(cameras), C), -1, np.int64)
    pair = np.full((C, 1, 2), np.nan)
    use = np.zeros(C, np.bool_)
    for i in range(len(cameras)):
        a = cameras[i]
        candidates = np.empty(n, np.int64)
        m = 0
        for g in range(n):
            if free[g] and owner[g] != a:
                candidates[m] = g
                m += 1
        if m == 0:
            continue
        na = undistort_pixel(K, dist, a, point[i, 0], point[i, 1], iterations, tolerance_px,
                             step_tolerance)
        xyz = np.full((m, 3), np.nan)
        confirm = np.full((m, C), -1, np.int64)
        good = np.zeros(m, np.bool_)
        for j in range(m):
            g = candidates[j]
            b = owner[g]
            pair[a, 0, 0], pair[a, 0, 1] = na
            pair[b, 0, 0], pair[b, 0, 1] = normal[g, 0], normal[g, 1]
            use[a] = np.isfinite(na[0]) and np.isfinite(na[1])
            use[b] = np.isfinite(normal[g, 0]) and np.isfinite(normal[g, 1])
            if use[a] and use[b]:
                solve_point(pair, 0, use, P, scale, centre, xyz[j])
            use[a] = use[b] = False
            pair[a, 0, 0] = pair[a, 0, 1] = pair[b, 0, 0] = pair[b, 0, 1] = np.nan
            ua, va = project_pixel(R, t, K, dist, a, xyz[j])
            ub, vb = project_pixel(R, t, K, dist, b, xyz[j])
            ea = np.sqrt((ua - point[i, 0]) ** 2 + (va - point[i, 1]) ** 2)
            eb = np.sqrt((ub - xy[g, 0]) ** 2 + (vb - xy[g, 1]) ** 2)
            if not max(ea, eb) <= tight:
                continue
            for c in range(C):
                if c == a or c == b:
                    continue
                u, v = project_pixel(R, t, K, dist, c, xyz[j])
                nearest, gap = -1, np.inf
                for h in range(offset[c], offset[c + 1]):
                    if free[h]:
                        d = np.sqrt((u - xy[h, 0]) ** 2 + (v - xy[h, 1]) ** 2)
                        if d < gap:
                            nearest, gap = h, d
                if nearest >= 0 and gap <= tight:
                    confirm[j, c] = nearest
                    good[j] = True
        first = -1
        low = np.full(3, np.inf)
        high = np.full(3, -np.inf)
        for j in range(m):
            if good[j]:
                if first < 0:
                    first = j
                for k in range(3):
                    low[k] = min(low[k], xyz[j, k])
                    high[k] = max(high[k], xyz[j, k])
        if first < 0 or (high - low).max() > 10.0:  # none, or ambiguous
            continue
        g = candidates[first]
        chosen[i, owner[g]] = g - offset[owner[g]]
        free[g] = False
        for c in range(C):
            h = confirm[first, c]
            if h >= 0:
                chosen[i, c] = h - offset[c]
                free[h] = False
    return chosen
