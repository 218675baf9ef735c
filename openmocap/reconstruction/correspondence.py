"""Which POIs in different cameras are images of the same marker (cross-camera correspondence).

One frame at a time, from every camera's POIs (distorted pixels) and the
calibration, :class:`Correspondence` finds 3D points and, for each, the POI
it uses in each camera. Every POI is undistorted once; all geometry then
works on ideal normalised coordinates.

Two sources of hypotheses, in this order:

1. **Priors** (optional: where a 3D tracker predicts its markers). Each
   prior's projection claims the nearest POI inside its gate in every
   camera, by one gated global assignment over all priors and cameras, so a
   POI is claimed by one prior at most.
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
within ``reprojection_px`` of a point's projection (again one global
assignment), and finally a POI that another accepted point also projects
onto (inside the blob) is taken away from its point: it is two markers
merged into one blob and its centroid is neither.

The global assignments take a candidate pair directly when neither side has
another candidate (nearly every pair, in steady state) and solve each
connected component of the contested rest exactly (Hungarian method, with
a "stay unmatched" cost per row): the optimum of the whole problem, not a
first-come order.

The whole step is compiled (:mod:`~openmocap.reconstruction.poi_matching`,
numba, ``nogil``) on packed arrays, so its cost is the arithmetic below and
not per-call overhead.

How the cost is bounded, for C cameras, n POIs per camera, m markers and T
priors (nothing enumerates camera subsets or marker combinations):

- lookups of the POIs near a projected point go through each camera's POIs
  sorted by x (``C n log n`` per frame to sort): ``log n`` plus the few
  POIs in the gate, so gating the priors is ``O(C T log n)`` and adding
  cameras ``O(C m log n)``;
- a candidate pair is in at most a few others' way, so the assignments are
  linear in the candidates, plus a cubic term in the size of each contested
  component (two or three priors whose projections overlap in one camera);
- triangulation and acceptance: ``O(C)`` per hypothesis per pass, at most
  ``C - 2`` passes (in practice one);
- epipolar search: ``O(C^2 r^2)`` pair tests over the r POIs per camera
  left free by the priors (in steady state r is the handful of new or lost
  markers and clutter; with no priors, at the first frame, r = n); the
  candidate matches are at most a constant per POI per camera pair (the
  epipolar band is ``2 * epipolar_px`` wide), grouping compares only the
  matches that share a POI (``O(C^2)`` per POI), and the ratio test is
  linear in the matches;
- duplicates and merged blobs: sweeps over points and projections sorted
  by x, ``O(m log m)`` and ``O(C m log m)`` plus the close pairs.

So the steady state grows as ``C m log n``: linear in markers x cameras up
to the logarithm.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from openmocap.reconstruction import poi_matching as kernels
from openmocap.reconstruction.triangulation import CameraArrays, Rig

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
    merged_px, merged_area : the merged-blob tests: a blob more than ``merged_area``
        times the point's typical one (blob area x depth^2, the median over its
        cameras) holds more than one marker; and a POI another point projects into
        (within twice the blob's radius plus a pixel) is dropped, with three cameras
        or more, when it lies more than ``merged_px`` from the point solved without it.
    two_camera_px : a point seen by two cameras only is accepted with at most this
        RMS reprojection error (a chance two-camera match fits less well than a
        true one; what is well below a tenth of a pixel on a perfect
        calibration is about the calibration's own error on a real one), px.
    min_cameras : fewest cameras a point needs (at least 2).
    two_camera : accept lone two-camera matches from the epipolar search.
    mm_per_unit : millimetres per calibration unit.

    The compiled kernels are compiled (or loaded from numba's disk cache) when the
    first instance is made.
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
        P = np.concatenate([R, ((R @ centre + t) / scale)[:, :, None]], axis=2)
        f64 = np.ascontiguousarray
        self._rig = (f64(R, np.float64), f64(t, np.float64), f64(self.rig.K, np.float64),
                     f64(self.rig.dist, np.float64), f64(P, np.float64), f64(centre, np.float64),
                     scale, f64(self.centres, np.float64), f64(self.essential, np.float64),
                     a.astype(np.int64), b.astype(np.int64))
        parameters = np.zeros(kernels.N_PARAMETERS)
        parameters[kernels.EPIPOLAR_PX] = self.epipolar_px
        parameters[kernels.REPROJECTION_PX] = self.reprojection_px
        parameters[kernels.MERGE] = self.merge
        parameters[kernels.SEPARATION] = self.separation
        parameters[kernels.MERGED_PX] = self.merged_px
        parameters[kernels.MERGED_AREA] = self.merged_area
        parameters[kernels.TWO_CAMERA_PX] = self.two_camera_px
        parameters[kernels.MIN_CAMERAS] = self.min_cameras
        parameters[kernels.TWO_CAMERA] = float(bool(two_camera))
        parameters[kernels.LONE_MARGIN] = LONE_MARGIN
        parameters[kernels.MM_PER_UNIT] = self.mm_per_unit
        parameters[kernels.STEP_TOLERANCE] = 1e-9 / float(self.rig.K[:, 0, 0].max())
        self._parameters = parameters
        self.epipolar_matches = -1
        """Candidate matches of the last frame's epipolar search (-1: nothing to search)."""
        self._no_priors = (np.empty((0, 3)), np.empty(0), np.empty((0, self.n_cameras)))
        self.find([np.empty((0, 2))] * self.n_cameras)  # compile, or load the compiled kernels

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
            How far a marker may be from its prior, mm (default 10).
        prior_area : (T, C) float, optional
            Each prior's usual blob area per camera, px (NaN: unknown): a prior
            does not claim a POI more than ``merge_ratio`` times that (a blob
            of merged markers).
        """
        C = self.n_cameras
        if len(pixels) != C:
            raise ValueError(f"expected POIs of {C} cameras, got {len(pixels)}")
        offset = np.array([0, *itertools.accumulate(len(p) for p in pixels)], np.int64)
        xy = _packed(np.concatenate(pixels).reshape(-1, 2))
        if areas is None:
            area = np.full(len(xy), np.nan)
        else:
            area = _packed(np.concatenate(areas).reshape(-1))
        if priors is None or len(priors) == 0:
            seeds, gate, usual = self._no_priors
        else:
            seeds = _packed(np.reshape(priors, (-1, 3)))
            gate = np.asarray(10.0 if prior_gate is None else prior_gate, np.float64)
            if gate.shape != (len(seeds),):
                gate = np.broadcast_to(gate, (len(seeds),))
            gate = _packed(gate)
            if prior_area is None or not np.isfinite(merge_ratio):
                usual = self._no_priors[2]
            else:
                usual = _packed(np.reshape(prior_area, (-1, C)))
        xyz, residual, pois, prior, used_area, matches = kernels.match_frame(
            self._rig, self._parameters, xy, area, offset, seeds, gate, usual,
            float(merge_ratio))
        self.epipolar_matches = int(matches)
        return Points3D(xyz, residual, pois, prior, used_area)


def _packed(array: np.ndarray) -> np.ndarray:
    """``array`` as the kernels take it (float64, C-contiguous, writable: one compiled
    version), copied only when it is not."""
    if (array.dtype == np.float64 and array.flags.c_contiguous
            and array.flags.writeable):
        return array
    return np.array(array, dtype=np.float64, order="C")
