"""Which POIs in different cameras are images of the same marker (cross-camera correspondence).

One frame at a time, from every camera's POIs (distorted pixels) and the
calibration, :class:`Correspondence` finds 3D points and, for each, the POI
it uses in each camera. Every POI is undistorted once; all geometry then
works on ideal normalised coordinates.

Two sources of hypotheses, in this order:

1. **Priors** (optional: where a 3D tracker predicts its markers). Each
   prior's projection claims the nearest POI inside its gate in every
   camera, by one gated global assignment over all priors and cameras
   (:func:`~openmocap.tracking.assignment.gated_assignment`), so a POI is
   claimed by one prior at most.
2. **Epipolar search** over the POIs no accepted point uses: for every pair
   of cameras, the pairs of POIs within ``epipolar_px`` of each other's
   epipolar line are candidate matches; each is triangulated (two-view
   midpoint). Candidate matches that share a POI and whose 3D points lie
   within ``merge_mm`` of each other are the same marker: the connected
   groups of such matches are marker hypotheses, with the POIs of all their
   cameras. A match that agrees with no other one (two cameras only) is
   kept only when it is each of its POIs' best match by a wide margin (a
   ratio test against every other candidate partner) -- two-camera
   coincidences are where ghosts come from.

Every hypothesis is triangulated from all its cameras (linear, depth-weighted,
see :mod:`~openmocap.reconstruction.triangulation`) and accepted by
reprojection: while its worst camera is farther than ``reprojection_px``
from the point's projection, that camera is dropped and the point solved
again; fewer than ``min_cameras`` left, it is rejected. Conflicts (one POI
in two accepted points) are resolved for all points at once: the POI stays
with the point it fits best. Then cameras are added where a free POI lies
within ``reprojection_px`` of a point's projection, and finally a POI that
another accepted point also projects onto (inside the blob) is taken away
from its point: it is two markers merged into one blob and its centroid is
neither.

Cost, for C cameras, n POIs per camera, m markers and T priors (all
vectorized, no Python loop over points):

- priors: projecting T points into C cameras and gating them against the
  POIs, ``O(C T n)`` distance tests (dense; a few microseconds each
  thousand), then assignment of the candidates, linear in them except for
  the contested few;
- epipolar search: ``O(C^2 r^2)`` over the r POIs per camera left free by
  the priors (in steady state r is the handful of new or lost markers and
  clutter; with no priors, at the first frame, r = n), and the
  candidate matches are at most a constant per POI per camera pair (the
  epipolar band is ``2 * epipolar_px`` wide);
- triangulation and acceptance: ``O(C m)`` per pass, at most ``C - 2``
  passes (in practice one or two).

So the steady state grows as C * n * m for the gating (a dense test whose
constant is tiny; a spatial index would make it C * n log n) and linearly
in C * m for the rest; nothing enumerates camera subsets or marker
combinations.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from openmocap.reconstruction.triangulation import (
    CameraArrays,
    Rig,
    undistort_points,
)
from openmocap.tracking.assignment import gated_assignment

LONE_MARGIN = 4.0
"""A two-camera match is kept when it fits its epipolar line this many times better than any
other candidate match of its two POIs."""


@dataclass
class Points3D:
    """One frame's 3D points and the POIs they were built from.

    Attributes
    ----------
    xyz : (k, 3) float64
        Positions, calibration units.
    residual : (k,) float64
        RMS reprojection error over the cameras used, px.
    pois : (k, C) int64
        Row of the POI used in each camera, -1 where the camera is not used.
    prior : (k,) int64
        The prior that seeded each point, -1 for the epipolar search.
    area : (k, C) float64 or None
        Blob area of each POI used, px (NaN where unused); set by
        :meth:`Correspondence.find`.
    """

    xyz: np.ndarray
    residual: np.ndarray
    pois: np.ndarray
    prior: np.ndarray
    area: np.ndarray | None = None

    @property
    def cameras(self) -> np.ndarray:
        """(k, C) bool: the cameras each point uses."""
        return self.pois >= 0

    @property
    def n_cameras(self) -> np.ndarray:
        return (self.pois >= 0).sum(axis=1)

    def __len__(self) -> int:
        return len(self.xyz)

    def __getitem__(self, index: np.ndarray | slice) -> Points3D:
        """The points ``index`` (an index array, a mask or a slice)."""
        return Points3D(self.xyz[index], self.residual[index], self.pois[index],
                        self.prior[index], None if self.area is None else self.area[index])

    @classmethod
    def empty(cls, n_cameras: int) -> Points3D:
        return cls(np.empty((0, 3)), np.empty(0), np.empty((0, n_cameras), np.int64),
                   np.empty(0, np.int64))


@dataclass
class _Frame:
    """One frame's POIs, packed: ``pixels`` and ``normal`` (C, N, 2), NaN-padded."""

    pixels: np.ndarray
    normal: np.ndarray
    counts: np.ndarray
    radius: np.ndarray  # (C, N) px: blob radius from its area
    area: np.ndarray  # (C, N) px, NaN where unknown
    used: np.ndarray = field(default=None)  # type: ignore[assignment]  # (C, N) bool

    def __post_init__(self) -> None:
        self.used = ~np.isfinite(self.pixels[..., 0])


class Correspondence:
    """Cross-camera correspondence for one rig (see the module docstring).

    Parameters
    ----------
    rig : Calibration, sequence of CameraModel or CameraArrays
    epipolar_px : a candidate match lies within this of the epipolar line, px.
    reprojection_px : a camera whose POI is farther than this from the
        point's projection is not used for it, px.
    merge_mm : candidate matches of one marker agree within this, mm.
    separation_mm : two markers are never closer than this (their diameter, less
        a margin): points closer are one marker found twice, mm.
    merged_px, merged_area : the merged-blob tests (see :meth:`_drop_merged`).
    two_camera_px : a point seen by two cameras only is accepted with at most this
        RMS reprojection error (a chance two-camera match fits less well than a
        true one; what is well below a tenth of a pixel on a perfect
        calibration is about the calibration's own error on a real one), px.
    min_cameras : fewest cameras a point needs (at least 2).
    two_camera : accept lone two-camera matches from the epipolar search.
    mm_per_unit : millimetres per calibration unit.
    """

    def __init__(
        self,
        rig: Rig,
        *,
        epipolar_px: float = 1.5,
        reprojection_px: float = 1.5,
        merge_mm: float = 10.0,
        separation_mm: float = 10.0,
        merged_px: float = 0.5,
        merged_area: float = 1.8,
        two_camera_px: float = 0.3,
        min_cameras: int = 2,
        two_camera: bool = True,
        mm_per_unit: float = 1.0,
    ) -> None:
        self.rig = CameraArrays.of(rig)
        self.epipolar_px = float(epipolar_px)
        self.reprojection_px = float(reprojection_px)
        self.mm_per_unit = float(mm_per_unit)
        self.merge = float(merge_mm) / mm_per_unit
        self.separation = float(separation_mm) / mm_per_unit
        self.merged_px = float(merged_px)
        self.two_camera_px = float(two_camera_px)
        self.merged_area = float(merged_area)
        self.min_cameras = max(2, int(min_cameras))
        self.two_camera = two_camera
        R, t = self.rig.R, self.rig.t
        self.n_cameras = len(R)
        self.centres = -np.einsum("cji,cj->ci", R, t)
        self.focal = self.rig.K[:, 0, 0]
        a, b = np.triu_indices(self.n_cameras, k=1)
        self.pair_a, self.pair_b = a, b
        # x_b^T E x_a = 0 for normalised homogeneous points of one world point.
        Rab = R[b] @ R[a].transpose(0, 2, 1)
        tab = t[b] - np.einsum("pij,pj->pi", Rab, t[a])
        skew = np.zeros((len(a), 3, 3))
        skew[:, 0, 1], skew[:, 0, 2] = -tab[:, 2], tab[:, 1]
        skew[:, 1, 0], skew[:, 1, 2] = tab[:, 2], -tab[:, 0]
        skew[:, 2, 0], skew[:, 2, 1] = -tab[:, 1], tab[:, 0]
        self.essential = skew @ Rab
        self.extrinsics = self.rig.extrinsics
        # Triangulation in a world moved and scaled to put the rig at unit size (see
        # :mod:`~openmocap.reconstruction.triangulation`), fixed for the rig.
        centre = self.centres.mean(axis=0)
        scale = float(np.sqrt(((self.centres - centre) ** 2).sum(axis=1).mean())) or 1.0
        self._centre, self._scale = centre, scale
        self._P = np.concatenate([R, ((R @ centre + t) / scale)[:, :, None]], axis=2)
        self._project = _Projector(self.rig)

    # --- the public step -------------------------------------------------------------------

    def find(
        self,
        pixels: list[np.ndarray],
        areas: list[np.ndarray] | None = None,
        priors: np.ndarray | None = None,
        prior_gate: np.ndarray | float | None = None,
        prior_area: np.ndarray | None = None,
        merge_ratio: float = np.inf,
    ) -> Points3D:
        """This frame's 3D points.

        Parameters
        ----------
        pixels : C arrays (n_c, 2) float64
            Each camera's POIs, distorted pixels, in calibration order.
        areas : C arrays (n_c,), optional
            Blob areas in pixels (for the merged-blob test; without them a
            blob is taken to be 2 px across).
        priors : (T, 3) float64, optional
            Predicted marker positions, calibration units (NaN rows ignored).
        prior_gate : float or (T,) float
            How far a marker may be from its prior, mm.
        prior_area : (T, C) float, optional
            Each prior's usual blob area per camera, px (NaN: unknown): a prior
            does not claim a POI more than ``merge_ratio`` times that (a blob
            of merged markers).
        """
        frame = self._pack(pixels, areas)
        found: list[Points3D] = []
        if priors is not None and len(priors):
            points = self._from_priors(frame, np.asarray(priors, np.float64), prior_gate,
                                       prior_area, merge_ratio)
            found.append(self._add_cameras(frame, points))
        found.append(self._add_cameras(frame, self._from_epipolar(frame)))
        if self.two_camera and self.min_cameras <= 2:
            found.append(self._lone_pairs(frame, _concat(found, self.n_cameras)))
        points = self._drop_duplicates(_concat(found, self.n_cameras))
        points = self._drop_merged(frame, points)
        k, c = np.nonzero(points.pois >= 0)
        points.area = np.full(points.pois.shape, np.nan)
        points.area[k, c] = frame.area[c, points.pois[k, c]]
        return points

    # --- packing ---------------------------------------------------------------------------

    def _pack(self, pixels: list[np.ndarray], areas: list[np.ndarray] | None) -> _Frame:
        if len(pixels) != self.n_cameras:
            raise ValueError(f"expected POIs of {self.n_cameras} cameras, got {len(pixels)}")
        counts = np.array([len(p) for p in pixels], dtype=np.intp)
        n = max(int(counts.max(initial=0)), 1)
        packed = np.full((self.n_cameras, n, 2), np.nan)
        area = np.full((self.n_cameras, n), np.nan)
        for c, xy in enumerate(pixels):
            packed[c, : len(xy)] = xy
            if areas is not None:
                area[c, : len(xy)] = areas[c]
        radius = np.sqrt(np.maximum(np.nan_to_num(area, nan=np.pi), 1.0) / np.pi)
        normal = undistort_points(self.rig, packed)
        return _Frame(packed, normal, counts, radius, area)

    # --- hypotheses from priors ------------------------------------------------------------

    def _from_priors(self, frame: _Frame, priors: np.ndarray, gate_mm, prior_area,
                     merge_ratio: float) -> Points3D:
        C, N = frame.pixels.shape[:2]
        ok = np.isfinite(priors).all(axis=1)
        index = np.flatnonzero(ok)
        T = len(index)
        if T == 0:
            return Points3D.empty(C)
        xyz = priors[index]
        gate = np.broadcast_to(np.asarray(
            10.0 if gate_mm is None else gate_mm, dtype=np.float64), (len(priors),))[index]
        projected = self._project(xyz)  # (C, T, 2)
        depth = np.einsum("cj,tj->ct", self.rig.R[:, 2], xyz) + self.rig.t[:, None, 2]
        gate_px = gate[None, :] / self.mm_per_unit * self.focal[:, None] / np.where(
            depth > 0, depth, np.inf)
        gate_px = np.maximum(gate_px, self.reprojection_px)
        diff = projected[:, :, None, :] - frame.pixels[:, None, :, :]  # (C, T, N, 2)
        d2 = diff[..., 0] ** 2 + diff[..., 1] ** 2
        inside = d2 <= (gate_px ** 2)[:, :, None]
        inside &= ~frame.used[:, None, :]
        if prior_area is not None and np.isfinite(merge_ratio):
            usual = np.asarray(prior_area, np.float64)[index].T  # (C, T)
            with np.errstate(invalid="ignore"):
                inside &= ~(frame.area[:, None, :] > merge_ratio * usual[:, :, None])
        c, t, i = np.nonzero(inside)
        rows, cols = gated_assignment(
            c * T + t, c * N + i, d2[c, t, i], (gate_px ** 2).ravel() + 1e-9, C * T, C * N
        )
        sets = np.full((T, C), -1, dtype=np.int64)
        sets[rows % T, rows // T] = cols % N
        points, kept = self._accept(frame, sets)
        points.prior = index[kept]
        self._claim(frame, points)
        return points

    # --- hypotheses from epipolar geometry -------------------------------------------------

    def _from_epipolar(self, frame: _Frame) -> Points3D:
        C = self.n_cameras
        free = ~frame.used  # (C, N)
        rank = np.cumsum(free, axis=1) - 1
        r = int(free.sum(axis=1).max(initial=0))
        self._edges = None
        if r == 0 or (free.sum(axis=1) > 0).sum() < 2:
            return Points3D.empty(C)
        # The free POIs of each camera, packed to (C, r): their rows in the frame.
        rows = np.full((C, r), -1, dtype=np.intp)
        cam, poi = np.nonzero(free)
        rows[cam, rank[cam, poi]] = poi
        valid = rows >= 0
        x = np.ones((C, r, 3))
        x[..., :2] = np.where(valid[..., None], frame.normal[np.arange(C)[:, None],
                                                             np.maximum(rows, 0)], np.nan)
        a, b = self.pair_a, self.pair_b
        xa, xb = x[a], x[b]  # (P, r, 3)
        line_b = np.einsum("pij,pnj->pni", self.essential, xa)  # lines in b of a's points
        line_a = np.einsum("pji,pmj->pmi", self.essential, xb)  # lines in a of b's points
        algebraic = np.einsum("pmk,pnk->pnm", xb, line_b)  # (P, n_a, m_b)
        with np.errstate(invalid="ignore", divide="ignore"):
            in_b = np.abs(algebraic) / np.hypot(line_b[..., 0], line_b[..., 1])[:, :, None]
            in_a = np.abs(algebraic) / np.hypot(line_a[..., 0], line_a[..., 1])[:, None, :]
            distance = np.maximum(in_b * self.focal[b, None, None],
                                  in_a * self.focal[a, None, None])
        p, i, j = np.nonzero(distance <= self.epipolar_px)
        if len(p) == 0:
            return Points3D.empty(C)
        ca, cb = a[p], b[p]
        pa, pb = rows[ca, i], rows[cb, j]
        miss = distance[p, i, j]
        xyz, s, u = self._midpoint(ca, frame.normal[ca, pa], cb, frame.normal[cb, pb])
        front = (s > 0) & (u > 0)
        ca, cb, pa, pb, xyz, miss = (ca[front], cb[front], pa[front], pb[front], xyz[front],
                                     miss[front])
        if len(ca) == 0:
            return Points3D.empty(C)
        N = frame.pixels.shape[1]
        node_a, node_b = ca * N + pa, cb * N + pb
        group = self._groups(xyz, node_a, node_b)
        size = np.bincount(group)
        # Hypotheses of 3+ cameras: each group's POIs, per camera the one most of its
        # matches use.
        strong = size[group] > 1
        sets = _group_sets(group[strong], ca[strong], pa[strong], cb[strong], pb[strong], C)
        self._edges = (ca, pa, cb, pb, xyz, miss)
        points = self._accept(frame, sets)[0]
        points = self._resolve(frame, points[points.n_cameras >= 3])
        self._claim(frame, points)
        return points

    def _midpoint(self, ca, xa, cb, xb) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Two-view midpoint of rays through normalised points ``xa`` in cameras ``ca`` and
        ``xb`` in ``cb``: (k, 3) points and the depths along each ray."""
        R = self.rig.R
        da = np.einsum("kji,kj->ki", R[ca], np.concatenate([xa, np.ones((len(xa), 1))], 1))
        db = np.einsum("kji,kj->ki", R[cb], np.concatenate([xb, np.ones((len(xb), 1))], 1))
        oa, ob = self.centres[ca], self.centres[cb]
        w = oa - ob
        aa = (da * da).sum(1)
        ab = (da * db).sum(1)
        bb = (db * db).sum(1)
        d = (da * w).sum(1)
        e = (db * w).sum(1)
        denom = aa * bb - ab * ab
        with np.errstate(invalid="ignore", divide="ignore"):
            s = (ab * e - bb * d) / denom
            u = (aa * e - ab * d) / denom
        xyz = 0.5 * (oa + s[:, None] * da + ob + u[:, None] * db)
        return xyz, s, u

    def _groups(self, xyz: np.ndarray, node_a: np.ndarray, node_b: np.ndarray) -> np.ndarray:
        """Connected groups of matches that share a POI and agree in 3D: (k,) group ids."""
        k = len(xyz)
        if k == 1:
            return np.zeros(1, dtype=np.intp)
        pairs = cKDTree(xyz).query_pairs(self.merge, output_type="ndarray")
        if len(pairs):
            e, f = pairs[:, 0], pairs[:, 1]
            share = ((node_a[e] == node_a[f]) | (node_a[e] == node_b[f])
                     | (node_b[e] == node_a[f]) | (node_b[e] == node_b[f]))
            e, f = e[share], f[share]
        else:
            e = f = np.empty(0, dtype=np.intp)
        graph = coo_matrix((np.ones(len(e)), (e, f)), shape=(k, k))
        return connected_components(graph, directed=False)[1]

    def _lone_pairs(self, frame: _Frame, found: Points3D) -> Points3D:
        """Two-camera matches between free POIs: each POI's best partner, when they are each
        other's best, the match is at least ``LONE_MARGIN`` times closer to its epipolar line
        than any other match of either POI (a ratio test), and it is not another view of a
        point already found."""
        C, N = frame.pixels.shape[:2]
        if self._edges is None:
            return Points3D.empty(C)
        ca, pa, cb, pb, xyz, miss = self._edges
        free = ~frame.used[ca, pa] & ~frame.used[cb, pb]
        ca, pa, cb, pb, xyz, miss = (ca[free], pa[free], cb[free], pb[free], xyz[free],
                                     miss[free])
        if len(ca) == 0:
            return Points3D.empty(C)
        na, nb = ca * N + pa, cb * N + pb
        nodes = np.concatenate([na, nb])
        both = np.concatenate([miss, miss])
        best = np.full(C * N, np.inf)
        np.minimum.at(best, nodes, both)
        is_best = np.concatenate([miss <= best[na], miss <= best[nb]])
        second = np.full(C * N, np.inf)
        np.minimum.at(second, nodes[~is_best], both[~is_best])
        # Ties: two matches equally best at one POI leave it ambiguous.
        ties = np.bincount(nodes[is_best], minlength=C * N)
        lone = (miss <= best[na]) & (miss <= best[nb]) & (ties[na] == 1) & (ties[nb] == 1)
        lone &= (miss * LONE_MARGIN <= second[na]) & (miss * LONE_MARGIN <= second[nb])
        if len(found) and lone.any():
            gap = cKDTree(found.xyz).query(xyz[lone])[0]
            lone[np.flatnonzero(lone)[gap <= self.separation]] = False
        sets = np.full((int(lone.sum()), C), -1, dtype=np.int64)
        k = np.arange(len(sets))
        sets[k, ca[lone]] = pa[lone]
        sets[k, cb[lone]] = pb[lone]
        points = self._accept(frame, sets)[0]
        self._claim(frame, points)
        return points

    def _drop_duplicates(self, points: Points3D) -> Points3D:
        """Of two points closer than ``separation`` (one marker found twice), keep the one
        with more cameras."""
        if len(points) < 2:
            return points
        d2 = ((points.xyz[:, None, :] - points.xyz[None, :, :]) ** 2).sum(axis=2)
        pairs = np.argwhere(np.triu(d2 <= self.separation ** 2, k=1))
        if len(pairs) == 0:
            return points
        n = points.n_cameras
        score = n - points.residual / (10.0 * self.reprojection_px)  # cameras first
        e, f = pairs[:, 0], pairs[:, 1]
        loser = np.where(score[e] >= score[f], f, e)
        keep = np.ones(len(points), bool)
        keep[loser] = False
        return points[keep]

    # --- acceptance ------------------------------------------------------------------------

    def _solve(self, frame: _Frame, sets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Triangulate POI sets (k, C): (k, 3) points and (C, k) reprojection errors px.

        The linear method of :func:`~openmocap.reconstruction.triangulation.triangulate`
        (conditioned, rows weighted by the depth of a first estimate), solved for the
        inhomogeneous point: every point here is in front of its cameras.
        """
        C = self.n_cameras
        use = (sets >= 0).T  # (C, k)
        picked = np.maximum(sets, 0).T
        cams = np.arange(C)[:, None]
        xy = np.where(use[..., None], frame.normal[cams, picked], 0.0)  # (C, k, 2)
        P = self._P
        rows = xy[..., None] * P[:, None, 2:3, :] - P[:, None, :2, :]  # (C, k, 2, 4)
        rows *= use[..., None, None]
        xyz = None
        for _ in range(2):
            M = np.einsum("ckri,ckrj->kij", rows, rows)
            damping = (1e-12 * np.trace(M, axis1=1, axis2=2) + 1e-30)[:, None, None] * np.eye(3)
            with np.errstate(all="ignore"):
                xyz = np.linalg.solve(M[:, :3, :3] + damping, -M[:, :3, 3:])[:, :, 0]
            if _ == 0:
                depth = np.abs(np.einsum("ci,ki->ck", P[:, 2, :3], xyz) + P[:, 2, 3:4])
                rows = rows / np.maximum(depth, 1e-3)[..., None, None]
        xyz = xyz * self._scale + self._centre
        xyz[use.sum(axis=0) < 2] = np.nan
        pixels = np.where(use[..., None], frame.pixels[cams, picked], np.nan)
        diff = self._project(xyz) - pixels
        return xyz, np.hypot(diff[..., 0], diff[..., 1])

    def _accept(self, frame: _Frame, sets: np.ndarray) -> tuple[Points3D, np.ndarray]:
        """Triangulate hypotheses ``sets`` (k, C), dropping each one's worst camera while it
        misses by more than ``reprojection_px``: (the accepted points, their rows in ``sets``)."""
        C = self.n_cameras
        if len(sets) == 0:
            return Points3D.empty(C), np.empty(0, dtype=np.intp)
        sets = sets.copy()
        xyz, errors = self._solve(frame, sets)
        active = np.arange(len(sets))
        for _ in range(C):
            err = np.where(np.isfinite(errors[:, active]), errors[:, active], -1.0)
            worst = np.argmax(err, axis=0)
            bad = err[worst, np.arange(len(active))] > self.reprojection_px
            bad |= ~np.isfinite(xyz[active]).all(axis=1)
            retry = bad & ((sets[active] >= 0).sum(axis=1) > self.min_cameras)
            if not retry.any():
                break
            active = active[retry]
            sets[active, worst[retry]] = -1
            xyz[active], errors[:, active] = self._solve(frame, sets[active])
        count = (sets >= 0).sum(axis=1)
        err = np.where(sets.T >= 0, errors, 0.0)
        good = np.isfinite(xyz).all(axis=1) & (count >= self.min_cameras)
        good &= (err <= self.reprojection_px).all(axis=0)
        residual = np.sqrt((err ** 2).sum(axis=0) / np.maximum(count, 1))
        good &= (count > 2) | (residual <= self.two_camera_px)
        kept = np.flatnonzero(good)
        return Points3D(xyz[kept], residual[kept], sets[kept],
                        np.full(len(kept), -1, np.int64)), kept

    def _claim(self, frame: _Frame, points: Points3D) -> None:
        k, c = np.nonzero(points.pois >= 0)
        frame.used[c, points.pois[k, c]] = True

    def _resolve(self, frame: _Frame, points: Points3D) -> Points3D:
        """A POI in two or more points stays with the one it fits best; the others re-solve."""
        if len(points) < 2:
            return points
        C, N = frame.pixels.shape[:2]
        k, c = np.nonzero(points.pois >= 0)
        node = c * N + points.pois[k, c]
        count = np.bincount(node, minlength=C * N)
        shared = count[node] > 1
        if not shared.any():
            return points
        projected = self._project(points.xyz)  # (C, k, 2)
        err = np.linalg.norm(projected[c, k] - frame.pixels[c, points.pois[k, c]], axis=1)
        best = np.full(C * N, np.inf)
        np.minimum.at(best, node, err)
        lose = shared & (err > best[node])
        if not lose.any():
            return points
        sets = points.pois.copy()
        sets[k[lose], c[lose]] = -1
        return self._redo(frame, points, sets, np.unique(k[lose]))

    def _redo(self, frame: _Frame, points: Points3D, sets: np.ndarray, changed: np.ndarray
              ) -> Points3D:
        """``points`` with rows ``changed`` solved again from ``sets`` (or dropped)."""
        again, kept = self._accept(frame, sets[changed])
        again.prior = points.prior[changed][kept]
        keep = np.ones(len(points), bool)
        keep[changed] = False
        return _concat([points[keep], again], self.n_cameras)

    def _add_cameras(self, frame: _Frame, points: Points3D) -> Points3D:
        """Give each point the free POI at its projection in cameras it does not use yet."""
        if len(points) == 0:
            return points
        C = self.n_cameras
        projected = self._project(points.xyz)  # (C, k, 2)
        free = ~frame.used  # (C, N)
        diff = projected[:, :, None, :] - frame.pixels[:, None, :, :]
        d2 = diff[..., 0] ** 2 + diff[..., 1] ** 2  # (C, k, N)
        d2[~np.broadcast_to(free[:, None, :], d2.shape)] = np.inf
        d2[(points.pois >= 0).T] = np.inf
        tol2 = self.reprojection_px ** 2
        cam, k, i = np.nonzero(d2 <= tol2)
        if len(cam) == 0:
            return points
        N = frame.pixels.shape[1]
        rows, cols = gated_assignment(cam * len(points) + k, cam * N + i, d2[cam, k, i],
                                      tol2 + 1e-12, C * len(points), C * N)
        sets = points.pois.copy()
        sets[rows % len(points), rows // len(points)] = cols % N
        changed = np.unique(rows % len(points))
        again, kept = self._accept(frame, sets[changed])
        # Keep the new solution where it still holds every camera it had before.
        holds = ((again.pois >= 0) | (points.pois[changed[kept]] < 0)).all(axis=1)
        rows = changed[kept[holds]]
        out = points[np.arange(len(points))]
        out.xyz[rows], out.residual[rows], out.pois[rows] = (
            again.xyz[holds], again.residual[holds], again.pois[holds])
        self._claim(frame, out)
        return out

    def _drop_merged(self, frame: _Frame, points: Points3D) -> Points3D:
        """Take away from its point a POI that is probably two markers merged into one blob.

        Two tests. A marker's blob area times its squared depth is about the
        same in every camera (the disk's area falls as 1 / depth^2), so a blob
        more than ``merged_area`` times the point's typical one (the median
        over its cameras, or the smaller of two) holds more than one marker.
        And a POI is suspect when another point, which does not use that
        camera, projects inside the blob: most such points are simply hidden
        there (behind the body), but a merged blob shows as a centroid pulled
        off the point, so with three cameras or more the POI is dropped when
        it lies more than ``merged_px`` from the point solved without it.
        """
        if len(points) == 0:
            return points
        k, c = np.nonzero(points.pois >= 0)
        poi = points.pois[k, c]
        merged = self._oversized(frame, points, k, c, poi)
        if len(points) >= 2:
            merged |= self._pulled(frame, points, k, c, poi)
        if not merged.any():
            return points
        sets = points.pois.copy()
        sets[k[merged], c[merged]] = -1
        return self._redo(frame, points, sets, np.unique(k[merged]))

    def _oversized(self, frame: _Frame, points: Points3D, k, c, poi) -> np.ndarray:
        """(uses,) bool: blobs too large (for their depth) to be one marker."""
        area = frame.area[c, poi]
        if not np.isfinite(area).any():
            return np.zeros(len(k), bool)
        depth = np.einsum("uj,uj->u", self.rig.R[c, 2], points.xyz[k]) + self.rig.t[c, 2]
        scaled = np.full(points.pois.shape, np.nan)
        scaled[k, c] = area * depth * depth
        n = np.isfinite(scaled).sum(axis=1)
        ordered = np.sort(scaled, axis=1)  # NaN last
        middle = np.where(n >= 3, (n - 1) // 2, 0)  # the (lower) median, or the smaller of two
        typical = ordered[np.arange(len(n)), middle]
        with np.errstate(invalid="ignore"):
            return scaled[k, c] > self.merged_area * typical[k]

    def _pulled(self, frame: _Frame, points: Points3D, k, c, poi) -> np.ndarray:
        """(uses,) bool: blobs another point projects into, off the point solved without them."""
        projected = self._project(points.xyz)  # (C, k, 2)
        # (uses, k): distance from each used POI to every point's projection in its camera.
        gap = np.linalg.norm(projected[c] - frame.pixels[c, poi][:, None, :], axis=2)
        gap[np.arange(len(k)), k] = np.inf
        gap[points.pois[:, c].T >= 0] = np.inf  # that point has its own POI there
        reach = 2.0 * frame.radius[c, poi] + 1.0
        suspect = (gap <= reach[:, None]).any(axis=1) & (points.n_cameras[k] >= 3)
        out = np.zeros(len(k), bool)
        if not suspect.any():
            return out
        s = np.flatnonzero(suspect)
        sets = points.pois[k[s]].copy()
        sets[np.arange(len(s)), c[s]] = -1
        xyz, _ = self._solve(frame, sets)
        seen = self._project(xyz)[c[s], np.arange(len(s))]
        out[s] = ~(np.linalg.norm(seen - frame.pixels[c[s], poi[s]], axis=1) <= self.merged_px)
        return out


class _Projector:
    """:func:`~openmocap.reconstruction.triangulation.project_points` for one rig, with its
    arrays laid out once: world points (k, 3) -> distorted pixels (C, k, 2)."""

    def __init__(self, rig: CameraArrays) -> None:
        self.R, self.t = rig.R, rig.t[:, None, :]
        self.fx, self.fy = rig.K[:, 0, 0, None], rig.K[:, 1, 1, None]
        self.skew, self.cx, self.cy = rig.K[:, 0, 1, None], rig.K[:, 0, 2, None], \
            rig.K[:, 1, 2, None]
        self.k1, self.k2, self.p1, self.p2, self.k3 = (rig.dist[:, i, None] for i in range(5))

    def __call__(self, xyz: np.ndarray) -> np.ndarray:
        cam = np.einsum("cij,kj->cki", self.R, xyz) + self.t
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            x, y = cam[..., 0] / cam[..., 2], cam[..., 1] / cam[..., 2]
            r2 = x * x + y * y
            radial = 1 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
            xy2 = 2 * x * y
            xd = x * radial + self.p1 * xy2 + self.p2 * (r2 + 2 * x * x)
            yd = y * radial + self.p1 * (r2 + 2 * y * y) + self.p2 * xy2
        out = np.empty(cam.shape[:2] + (2,))
        out[..., 0] = self.fx * xd + self.skew * yd + self.cx
        out[..., 1] = self.fy * yd + self.cy
        return out


def _group_sets(group, ca, pa, cb, pb, n_cameras: int) -> np.ndarray:
    """(g, C) POI sets of match groups: per camera the POI most of the group's matches use."""
    if len(group) == 0:
        return np.empty((0, n_cameras), dtype=np.int64)
    ids, g = np.unique(group, return_inverse=True)
    gg = np.concatenate([g, g])
    cam = np.concatenate([ca, cb])
    poi = np.concatenate([pa, pb])
    key = np.stack([gg, cam, poi], axis=1)
    uniq, counts = np.unique(key, axis=0, return_counts=True)
    # Most-used POI first within each (group, camera).
    order = np.lexsort((-counts, uniq[:, 1], uniq[:, 0]))
    uniq = uniq[order]
    first = np.ones(len(uniq), bool)
    first[1:] = (uniq[1:, 0] != uniq[:-1, 0]) | (uniq[1:, 1] != uniq[:-1, 1])
    sets = np.full((len(ids), n_cameras), -1, dtype=np.int64)
    sets[uniq[first, 0], uniq[first, 1]] = uniq[first, 2]
    return sets


def _concat(parts: list[Points3D], n_cameras: int) -> Points3D:
    parts = [p for p in parts if len(p)]
    if not parts:
        return Points3D.empty(n_cameras)
    if len(parts) == 1:
        return parts[0]
    return Points3D(
        np.concatenate([p.xyz for p in parts]),
        np.concatenate([p.residual for p in parts]),
        np.concatenate([p.pois for p in parts]),
        np.concatenate([p.prior for p in parts]),
    )
