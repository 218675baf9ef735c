"""Metric calibration of N >= 2 cameras from wand samples: initial poses, then bundle adjustment.

1. **Initial poses.** Each camera starts with focal length ``initial_focal``
   (1.2 x the image width when not given: a 53 degree lens), the principal
   point at the image centre and no distortion. The camera pairs that share
   most wand frames form a maximum spanning tree of the camera graph; along
   each of its edges an essential matrix (``cv2.findEssentialMat``, RANSAC)
   and ``cv2.recoverPose`` give the relative rotation and the direction of
   the translation, whose length is set so that the wand triangulated by that
   pair measures its known length. The poses are chained from the camera with
   the most shared frames, which becomes the world frame.
2. **Bundle adjustment.** ``scipy.optimize.least_squares`` (``trf``)
   minimises the reprojection errors of every wand marker in every camera
   over, per camera, the pose (Rodrigues vector, translation), the focal
   length (square pixels), the principal point and the radial distortion
   k1, k2, and, per wand sample, the two end markers; the middle marker is
   held on the stick at its known fraction, and one residual per sample,
   ``length_weight * (|B - A| - wand_length)``, holds the wand at its
   length: that is what gives the metric scale. The root camera's pose is
   fixed (the gauge). Jacobians are analytic.

   The default solver (``solver="reduced"``) eliminates the wand points,
   as the Schur complement of a sparse bundle adjustment does: for given
   cameras every sample's two end markers are solved at once by batched
   6 x 6 Gauss-Newton, and least squares runs over the ~10 unknowns per
   camera alone with the point-projected Jacobian (variable projection),
   solving every trust-region step exactly. ``solver="joint"`` hands the
   whole sparse problem (cameras and points) to ``least_squares`` with
   LSMR, the analytic sparse Jacobian filled into a pattern built once, or
   with ``jacobian="2-point"`` that pattern as ``jac_sparsity`` for finite
   differences: the same optimum, 5-20 times slower (LSMR steps are
   inexact on a bundle adjustment's conditioning).
3. **Outlier rejection.** A coarse pass on a subset of the samples with a
   robust (Huber) loss, from the cold start; then passes over all samples,
   each after rejecting every view (a camera's sight of one sample) whose
   worst marker lies beyond ``outlier_threshold`` robust standard deviations
   of the current model (and ``min_outlier_px``); a sample left with fewer
   than two views is dropped. A rejected view comes back when a better
   model explains it.

Known intrinsics (``intrinsics=``, e.g. from a chessboard) are held fixed:
the observations are undistorted with them first and only the poses move.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.linalg import cholesky, solve_triangular
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import breadth_first_order, minimum_spanning_tree

from openmocap.calibration.base import Calibrator
from openmocap.calibration.camera import Calibration, CameraModel
from openmocap.calibration.floor import level_frame, transform
from openmocap.calibration.report import (
    CalibrationReport,
    Cancelled,
    Progress,
    camera_report,
    report_progress,
)
from openmocap.calibration.wand import MIDDLE_FRACTION, WandSamples
from openmocap.errors import InputError
from openmocap.reconstruction.triangulation import CameraArrays, triangulate, undistort_points

N_PARAMS = 11
"""Per camera: Rodrigues vector (3), translation (3), f, cx, cy, k1, k2."""
POSE, INTRINSICS = slice(0, 6), slice(6, 11)
DEFAULT_FOCAL_FRACTION = 1.2
"""Initial focal length, as a multiple of the image width, when none is given."""


@dataclass
class WandOptions:
    """How :func:`calibrate_wand` works; the defaults suit a 500 mm wand 2-6 m away.

    Attributes
    ----------
    wand_length : distance between the end markers, mm (sets the units).
    middle_fraction : the middle marker's place from the 0 mm end (180 / 500).
    initial_focal : px, one value or one per camera; None: 1.2 x image width.
    intrinsics : a calibration whose cameras (matched by name) have known
        intrinsics and distortion, held fixed; cameras it lacks are estimated.
    distortion : estimate k1 and k2 (else they stay 0).
    length_weight : px of residual per mm of wand length error.
    max_samples, coarse_samples : wand frames used in the fine and coarse
        passes (spread evenly over the take).
    passes : fine passes after the coarse one, each followed by outlier rejection.
    outlier_threshold, min_outlier_px : the rejection limit, robust standard
        deviations of the reprojection error and at least this many px.
    jacobian : ``"analytic"`` or ``"2-point"`` (finite differences on the
        sparsity pattern, slower; for checking).
    """

    wand_length: float = 500.0
    middle_fraction: float = MIDDLE_FRACTION
    initial_focal: float | Sequence[float] | None = None
    intrinsics: Calibration | None = None
    distortion: bool = True
    length_weight: float = 10.0
    max_samples: int = 2500
    coarse_samples: int = 150
    passes: int = 2
    outlier_threshold: float = 5.0
    min_outlier_px: float = 0.3
    jacobian: str = "analytic"
    solver: str = "reduced"


@dataclass
class BundleResult:
    """What the bundle adjustment leaves: everything the report needs.

    ``params`` (C, 11) per camera, ``wand`` (S, 2, 3) end markers in mm, and
    the observations used: ``obs_*`` (n,) with ``inlier`` (n,) bool.
    """

    params: np.ndarray
    wand: np.ndarray
    obs_px: np.ndarray
    obs_cam: np.ndarray
    obs_sample: np.ndarray
    obs_point: np.ndarray
    inlier: np.ndarray
    residual_px: np.ndarray
    sample_frames: np.ndarray
    log: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------
# Rotations


def rodrigues(r: np.ndarray) -> np.ndarray:
    """Rotation vectors ``(n, 3)`` -> matrices ``(n, 3, 3)`` (as ``cv2.Rodrigues``)."""
    r = np.asarray(r, dtype=np.float64).reshape(-1, 3)
    theta = np.linalg.norm(r, axis=1)
    small = theta < 1e-12
    k = r / np.where(small, 1.0, theta)[:, None]
    K = _skew(k)
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    R = np.eye(3) + s * K + (1 - c) * (K @ K)
    R[small] = np.eye(3) + _skew(r[small])
    return R


def _skew(v: np.ndarray) -> np.ndarray:
    """(n, 3) -> (n, 3, 3) cross-product matrices ``[v]x``."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def rotated_point_jacobian(r: np.ndarray, R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``d(R(r) v) / dr``, ``(n, 3, 3)``, for rotation vectors ``r`` (n, 3), their matrices
    ``R`` (n, 3, 3) and points ``v`` (n, 3).

    The closed form of Gallego & Yezzi, "A compact formula for the derivative of a 3-D
    rotation in exponential coordinates" (2015): ``-R [v]x (r rᵀ + (Rᵀ - I)[r]x) / |r|²``.
    """
    theta2 = (r * r).sum(axis=1)
    small = theta2 < 1e-16
    inner = r[:, :, None] * r[:, None, :] + (R.transpose(0, 2, 1) - np.eye(3)) @ _skew(r)
    out = -(R @ _skew(v)) @ inner / np.where(small, 1.0, theta2)[:, None, None]
    out[small] = -_skew(v[small])
    return out


# ---------------------------------------------------------------------------------------------
# Projection with the model estimated here: f, cx, cy, k1, k2


def _project(params: np.ndarray, cam: np.ndarray, X: np.ndarray, with_jacobian: bool = False):
    """Pixels (n, 2) of world points ``X`` (n, 3) in cameras ``cam`` (n,) of ``params``.

    With ``with_jacobian`` also returns d(u, v) / d(camera params) (n, 2, 11) and
    d(u, v) / dX (n, 2, 3).
    """
    P = params[cam]
    Rs = rodrigues(params[:, :3])
    R = Rs[cam]
    Xc = np.einsum("nij,nj->ni", R, X) + P[:, 3:6]
    z = Xc[:, 2]
    x, y = Xc[:, 0] / z, Xc[:, 1] / z
    f, cx, cy, k1, k2 = P[:, 6], P[:, 7], P[:, 8], P[:, 9], P[:, 10]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * k2)
    uv = np.column_stack([f * x * radial + cx, f * y * radial + cy])
    if not with_jacobian:
        return uv
    n = len(X)
    g = 2 * (k1 + 2 * k2 * r2)
    D = np.empty((n, 2, 2))
    D[:, 0, 0] = f * (radial + x * x * g)
    D[:, 0, 1] = D[:, 1, 0] = f * x * y * g
    D[:, 1, 1] = f * (radial + y * y * g)
    Pz = np.zeros((n, 2, 3))
    Pz[:, 0, 0] = Pz[:, 1, 1] = 1 / z
    Pz[:, 0, 2], Pz[:, 1, 2] = -x / z, -y / z
    J_xc = D @ Pz
    J_cam = np.empty((n, 2, N_PARAMS))
    J_cam[:, :, 0:3] = J_xc @ rotated_point_jacobian(P[:, :3], R, X)
    J_cam[:, :, 3:6] = J_xc
    J_cam[:, 0, 6], J_cam[:, 1, 6] = x * radial, y * radial
    J_cam[:, :, 7:9] = np.eye(2)
    J_cam[:, 0, 9], J_cam[:, 1, 9] = f * x * r2, f * y * r2
    J_cam[:, 0, 10], J_cam[:, 1, 10] = f * x * r2 * r2, f * y * r2 * r2
    return uv, J_cam, J_xc @ R


# ---------------------------------------------------------------------------------------------
# The least-squares problem


class _Problem:
    """Residuals and sparse Jacobian of the wand bundle adjustment.

    The unknowns are the free camera parameters, then 6 per sample (end markers A, B).
    """

    def __init__(self, obs_px: np.ndarray, obs_cam: np.ndarray, obs_sample: np.ndarray,
                 obs_point: np.ndarray, n_samples: int, free: np.ndarray, params: np.ndarray,
                 middle: float, length: float, length_weight: float) -> None:
        self.obs_px, self.obs_cam, self.obs_sample = obs_px, obs_cam, obs_sample
        self.n_samples = n_samples
        self.free = free
        self.fixed_params = params.copy()
        self.length, self.length_weight = length, length_weight
        weights = np.array([[1.0, 0.0], [1.0 - middle, middle], [0.0, 1.0]])
        self.wA, self.wB = weights[obs_point, 0], weights[obs_point, 1]
        self.n_cam_free = int(free.sum())
        colmap = np.full(free.shape, -1)
        colmap[free] = np.arange(self.n_cam_free)
        self.colmap = colmap
        self._build_pattern()

    @property
    def n_obs(self) -> int:
        return len(self.obs_px)

    def _build_pattern(self) -> None:
        n, C = self.n_obs, self.n_cam_free
        cam_cols = self.colmap[self.obs_cam]  # (n, 11), -1 where fixed
        self.cam_keep = cam_cols >= 0
        rows_obs = (2 * np.arange(n))[:, None] + np.arange(2)[None, :]  # (n, 2)
        cam_r = np.broadcast_to(rows_obs[:, :, None], (n, 2, N_PARAMS))
        cam_c = np.broadcast_to(cam_cols[:, None, :], (n, 2, N_PARAMS))
        keep = np.broadcast_to(self.cam_keep[:, None, :], (n, 2, N_PARAMS))
        pt_cols = C + 6 * self.obs_sample[:, None] + np.arange(6)[None, :]  # (n, 6)
        pt_r = np.broadcast_to(rows_obs[:, :, None], (n, 2, 6))
        pt_c = np.broadcast_to(pt_cols[:, None, :], (n, 2, 6))
        s = np.arange(self.n_samples)
        len_r = np.repeat(2 * n + s, 6)
        len_c = (C + 6 * s[:, None] + np.arange(6)).ravel()
        rows = np.concatenate([cam_r[keep], pt_r.ravel(), len_r])
        cols = np.concatenate([cam_c[keep], pt_c.ravel(), len_c])
        self._keep3 = keep
        shape = (2 * n + self.n_samples, C + 6 * self.n_samples)
        order = coo_matrix((np.arange(1, len(rows) + 1, dtype=np.float64), (rows, cols)),
                           shape=shape).tocsr()
        self._perm = order.data.astype(np.int64) - 1
        self._csr = order
        self.pattern = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=shape)

    def x0(self, params: np.ndarray, wand: np.ndarray) -> np.ndarray:
        """Zeros: the unknowns are offsets from ``params`` and ``wand`` (see :class:`_Reduced`)."""
        self.fixed_params = params.copy()
        self._wand0 = wand.reshape(-1).copy()
        return np.zeros(self.n_cam_free + len(self._wand0))

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        params = self.fixed_params.copy()
        params[self.free] += x[: self.n_cam_free]
        return params, (self._wand0 + x[self.n_cam_free :]).reshape(self.n_samples, 2, 3)

    def x_scale(self, length: float) -> np.ndarray:
        """:meth:`_Reduced.x_scale` for the cameras, 2 % of the wand length for the points."""
        typical = np.array([0.02, 0.02, 0.02] + [0.02 * length] * 3 + [10.0, 3.0, 3.0, 0.02, 0.02])
        cams = np.broadcast_to(typical, self.free.shape)[self.free]
        return np.concatenate([cams, np.full(len(self._wand0), 0.02 * length)])

    def _points(self, wand: np.ndarray) -> np.ndarray:
        A, B = wand[self.obs_sample, 0], wand[self.obs_sample, 1]
        return self.wA[:, None] * A + self.wB[:, None] * B

    def residuals(self, x: np.ndarray) -> np.ndarray:
        params, wand = self.unpack(x)
        uv = _project(params, self.obs_cam, self._points(wand))
        lengths = np.linalg.norm(wand[:, 1] - wand[:, 0], axis=1)
        return np.concatenate([(uv - self.obs_px).ravel(),
                               self.length_weight * (lengths - self.length)])

    def jacobian(self, x: np.ndarray) -> csr_matrix:
        params, wand = self.unpack(x)
        _, J_cam, J_X = _project(params, self.obs_cam, self._points(wand), with_jacobian=True)
        J_pt = np.concatenate([self.wA[:, None, None] * J_X, self.wB[:, None, None] * J_X],
                              axis=2)
        d = wand[:, 1] - wand[:, 0]
        u = d / np.linalg.norm(d, axis=1, keepdims=True) * self.length_weight
        J_len = np.concatenate([-u, u], axis=1)
        data = np.concatenate([J_cam[self._keep3], J_pt.ravel(), J_len.ravel()])
        J = self._csr.copy()
        J.data = data[self._perm]
        return J


def _regularised(M: np.ndarray) -> np.ndarray:
    """(S, 6, 6) normal matrices, slightly damped, non-finite ones replaced by NaN-free
    identities (their solutions are then meaningless but finite)."""
    bad = ~np.isfinite(M).all(axis=(1, 2))
    M = np.where(bad[:, None, None], np.eye(6), M)
    scale = np.trace(M, axis1=1, axis2=2)[:, None, None] / 6
    return M + 1e-10 * scale * np.eye(6) + 1e-300 * np.eye(6)


class _Reduced:
    """The same problem with the wand points eliminated (variable projection).

    The unknowns are the free camera parameters only. For given cameras, every
    sample's end markers are solved by Gauss-Newton (independent 6 x 6 systems,
    all samples at once); the residuals are those at that optimum, and the
    Jacobian is the camera Jacobian projected off each sample's point Jacobian
    (``(I - J_p J_p⁺) J_c``, Kaufman's approximation), which is what the Schur
    complement of a sparse bundle adjustment computes. The outer problem has
    only ~10 unknowns per camera, so every step is solved exactly.
    """

    def __init__(self, pixels: np.ndarray, use: np.ndarray, free: np.ndarray,
                 params: np.ndarray, wand: np.ndarray, middle: float, length: float,
                 length_weight: float, compress: bool = False) -> None:
        C, S = use.shape
        self.compress = compress
        self._cache: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.C, self.S = C, S
        self.obs = pixels.transpose(1, 0, 2, 3)  # (S, C, 3, 2)
        self.use = use.T  # (S, C)
        self.free = free
        self.fixed_params = params.copy()
        self.length, self.length_weight = length, length_weight
        self.wand = wand.copy()
        weights = np.array([[1.0, 0.0], [1.0 - middle, middle], [0.0, 1.0]])
        self.weights = weights  # (3 points, A/B)
        self.cam = np.tile(np.repeat(np.arange(C), 3), S)
        self.n_free = int(free.sum())
        self.colmap = np.full(free.shape, -1)
        self.colmap[free] = np.arange(self.n_free)
        self._rows = np.concatenate(
            [np.repeat(self.use[:, :, None], 6, axis=2).reshape(S, 6 * C), np.ones((S, 1), bool)],
            axis=1,
        )  # (S, 6C + 1): the residual rows that exist
        self._x = None

    def x0(self) -> np.ndarray:
        """The unknowns are offsets from the starting parameters, so that trf's first trust
        region is one ``x_scale`` wide rather than as wide as the parameters."""
        return np.zeros(self.n_free)

    def unpack(self, x: np.ndarray) -> np.ndarray:
        params = self.fixed_params.copy()
        params[self.free] += x
        return params

    def x_scale(self, length: float) -> np.ndarray:
        """A typical size of the first corrections: 1 degree, 2 % of the wand length, 10 px
        of focal length, 3 px of principal point, 0.02 of k1 and k2."""
        typical = np.array([0.02, 0.02, 0.02] + [0.02 * length] * 3 + [10.0, 3.0, 3.0, 0.02, 0.02])
        return np.broadcast_to(typical, self.free.shape)[self.free]

    def _points(self, wand: np.ndarray) -> np.ndarray:
        """(S, 3, 3) the three markers of each sample from its ends."""
        return np.einsum("kw,swi->ski", self.weights, wand)

    def _linearise(self, params: np.ndarray, wand: np.ndarray, cameras: bool = False):
        """Padded residuals (S, 6C + 1) (zero where a camera did not see a sample), the
        point Jacobian (S, 6C + 1, 6) and, with ``cameras``, each observation's Jacobian with
        respect to its own camera's parameters (S, C, 3, 2, 11)."""
        S, C = self.S, self.C
        X = np.repeat(self._points(wand)[:, None], C, axis=1).reshape(-1, 3)
        uv, J_cam, J_X = _project(params, self.cam, X, with_jacobian=True)
        res = (uv.reshape(S, C, 3, 2) - self.obs)
        res = np.where(self.use[:, :, None, None], res, 0.0).reshape(S, 6 * C)
        J_X = J_X.reshape(S, C, 3, 2, 3)
        J_p = np.concatenate([self.weights[None, None, :, 0, None, None] * J_X,
                              self.weights[None, None, :, 1, None, None] * J_X], axis=4)
        J_p = np.where(self.use[:, :, None, None, None], J_p, 0.0).reshape(S, 6 * C, 6)
        d = wand[:, 1] - wand[:, 0]
        norm = np.linalg.norm(d, axis=1)
        u = d / norm[:, None] * self.length_weight
        res = np.concatenate([res, (self.length_weight * (norm - self.length))[:, None]], axis=1)
        J_p = np.concatenate([J_p, np.concatenate([-u, u], axis=1)[:, None, :]], axis=1)
        if not cameras:
            return res, J_p
        J_cam = np.where(self.use[:, :, None, None, None], J_cam.reshape(S, C, 3, 2, N_PARAMS),
                         0.0)
        return res, J_p, J_cam

    def _solve_points(self, params: np.ndarray, iterations: int = 12) -> np.ndarray:
        """Gauss-Newton on every sample's two end markers, from the last solution."""
        wand = self.wand.copy()
        with np.errstate(all="ignore"):  # a wild trial step gives NaN, which trf refuses
            for _ in range(iterations):
                res, J_p = self._linearise(params, wand)
                M = _regularised(np.einsum("sri,srj->sij", J_p, J_p))
                g = np.einsum("sri,sr->si", J_p, res)
                step = np.linalg.solve(M, -g[:, :, None])[:, :, 0]
                wand = wand + step.reshape(-1, 2, 3)
                if not np.abs(step).max() >= 1e-7:
                    break
        return wand

    def _at(self, x: np.ndarray) -> None:
        if self._x is not None and np.array_equal(x, self._x):
            return
        params = self.unpack(x)
        wand = self._solve_points(params)
        if np.isfinite(wand).all():  # start the next solve here, not from a wild trial's NaN
            self.wand = wand
        self._wand_at_x = wand
        self._x = x.copy()
        self._params = params

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """The residuals at ``x``; compressed (see :meth:`_compressed`) when ``compress``."""
        if self.compress:
            return self._compressed(x)[0]
        self._at(x)
        res, _ = self._linearise(self._params, self._wand_at_x)
        return res[self._rows]

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        if self.compress:
            return self._compressed(x)[1]
        return self._full_jacobian(x)

    def _compressed(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(Qᵀf, |f - QQᵀf|)`` and ``[R; 0]`` for the thin factorisation ``J = QR``.

        The same cost ``|f|²``, gradient ``Jᵀf`` and Gauss-Newton model as ``(f, J)``, in
        n + 1 rows instead of ~36 per sample, so trf's exact trust-region step costs an
        (n + 1) x n SVD. ``R`` comes from the Cholesky factor of ``JᵀJ``. Only valid with
        ``loss="linear"`` (a robust loss would act on the transformed rows).
        """
        if self._cache is not None and np.array_equal(x, self._cache[0]):
            return self._cache[1], self._cache[2]
        J = self._full_jacobian(x)
        res, _ = self._linearise(self._params, self._wand_at_x)
        f = res[self._rows]
        M = J.T @ J
        M[np.diag_indices_from(M)] += 1e-12 * np.trace(M) / len(M) + 1e-300
        L = cholesky(M, lower=True)
        q = solve_triangular(L, J.T @ f, lower=True)
        rest = np.sqrt(max(float(f @ f - q @ q), 0.0))
        compressed = np.concatenate([q, [rest]])
        jac = np.vstack([L.T, np.zeros((1, len(q)))])
        if not np.isfinite(compressed).all():
            compressed = np.full(len(q) + 1, np.nan)
        self._cache = (x.copy(), compressed, jac)
        return compressed, jac

    def _full_jacobian(self, x: np.ndarray) -> np.ndarray:
        self._at(x)
        S, C = self.S, self.C
        _, J_p, J_cam = self._linearise(self._params, self._wand_at_x, cameras=True)
        J_c = np.zeros((S, C, 3, 2, self.n_free))
        for c in range(C):
            cols = self.colmap[c][self.free[c]]
            J_c[:, c][..., cols] = J_cam[:, c][..., self.free[c]]
        J_c = np.concatenate([J_c.reshape(S, 6 * C, self.n_free),
                              np.zeros((S, 1, self.n_free))], axis=1)
        M = _regularised(np.einsum("sri,srj->sij", J_p, J_p))
        G = np.einsum("sri,src->sic", J_p, J_c)
        J_red = J_c - J_p @ np.linalg.solve(M, G)
        return J_red[self._rows]


# ---------------------------------------------------------------------------------------------
# Initial poses


def initial_focals(samples: WandSamples, options: WandOptions) -> np.ndarray:
    """(C,) px: the starting focal length of each camera."""
    C = len(samples.cameras)
    if options.initial_focal is None:
        return np.array([DEFAULT_FOCAL_FRACTION * w for w, _ in samples.sizes], dtype=np.float64)
    focal = np.broadcast_to(np.asarray(options.initial_focal, dtype=np.float64), (C,)).copy()
    if not (np.isfinite(focal).all() and (focal > 0).all()):
        raise InputError("initial focal length", f"must be positive, got {focal}")
    return focal


def shared_frames(found: np.ndarray) -> np.ndarray:
    """(C, C) int: frames in which both cameras of each pair saw the wand (0 on the diagonal)."""
    f = found.astype(np.int64)
    shared = f @ f.T
    np.fill_diagonal(shared, 0)
    return shared


def spanning_tree(shared: np.ndarray, names: Sequence[str], min_shared: int = 10
                  ) -> tuple[int, np.ndarray, np.ndarray]:
    """The maximum spanning tree of the camera graph weighted by shared frames.

    Returns the root (the camera sharing most frames), the breadth-first order
    of the cameras from it, and each camera's parent (-9999 for the root).
    Raises :class:`InputError` naming a camera the tree cannot reach.
    """
    weights = np.where(shared >= min_shared, shared, 0).astype(np.float64)
    cost = np.where(weights > 0, weights.max() + 1.0 - weights, 0.0)
    tree = minimum_spanning_tree(cost)
    tree = tree + tree.T
    root = int(np.argmax(weights.sum(axis=1)))
    order, parent = breadth_first_order(tree, root, directed=False)
    if len(order) < len(names):
        lost = [names[c] for c in range(len(names)) if c not in set(order.tolist())]
        raise InputError(
            f"camera {lost[0]}",
            f"shares fewer than {min_shared} wand frames with the other cameras (seen with "
            f"{names[root]} in {int(shared[names.index(lost[0]), root])}): wave the wand where "
            "it and other cameras see it together",
        )
    return root, order, parent


def _normalised(pixels: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(n, 2) px -> ideal normalised coordinates with a pinhole ``K``."""
    return (pixels - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])


def relative_pose(p1: np.ndarray, p2: np.ndarray, n_per_sample: int, length: float,
                  middle: float, threshold: float = 0.005, max_points: int = 3000
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """Pose of camera 2 relative to camera 1 from wand points both saw.

    ``p1``, ``p2`` (3S, 2) normalised coordinates of S samples' three markers.
    Returns ``(R, t)`` with ``x2 = R x1 + t`` and ``|t|`` scaled so that the
    wand triangulated by the pair is ``length`` long (median), or None.
    """
    step = max(1, len(p1) // (n_per_sample * max_points // n_per_sample))
    keep = (np.arange(len(p1)) // n_per_sample) % step == 0
    q1, q2 = p1[keep], p2[keep]
    E, mask = cv2.findEssentialMat(q1, q2, np.eye(3), method=cv2.RANSAC, prob=0.999,
                                   threshold=threshold)
    if E is None or E.shape != (3, 3):
        return None
    _, R, t, _ = cv2.recoverPose(E, q1, q2, np.eye(3), mask=mask)
    t = t.ravel()
    extr = np.stack([np.hstack([np.eye(3), np.zeros((3, 1))]), np.hstack([R, t[:, None]])])
    X = triangulate(np.stack([p1, p2]), extr).reshape(-1, n_per_sample, 3)
    measured = np.linalg.norm(X[:, -1] - X[:, 0], axis=1)
    measured = measured[np.isfinite(measured) & (measured > 0)]
    if len(measured) == 0:
        return None
    return R, t * (length / float(np.median(measured)))


def initial_rig(samples: WandSamples, focal: np.ndarray, options: WandOptions,
                found: np.ndarray) -> tuple[np.ndarray, int]:
    """Camera parameters ``(C, 11)`` from essential matrices chained along the spanning tree,
    and the root camera (the world frame)."""
    C = len(samples.cameras)
    params = np.zeros((C, N_PARAMS))
    K = np.zeros((C, 3, 3))
    for c, (w, h) in enumerate(samples.sizes):
        params[c, 6:9] = focal[c], (w - 1) / 2, (h - 1) / 2
        K[c] = [[focal[c], 0, (w - 1) / 2], [0, focal[c], (h - 1) / 2], [0, 0, 1]]
    root, order, parent = spanning_tree(shared_frames(found), samples.cameras)
    R_world = {root: np.eye(3)}
    t_world = {root: np.zeros(3)}
    for child in order[1:]:
        p = int(parent[child])
        both = found[p] & found[child]
        xp = _normalised(samples.pixels[p, both].reshape(-1, 2), K[p])
        xc = _normalised(samples.pixels[child, both].reshape(-1, 2), K[child])
        pose = relative_pose(xp, xc, 3, options.wand_length, options.middle_fraction)
        if pose is None:
            raise InputError(f"camera {samples.cameras[child]}",
                             f"no relative pose to {samples.cameras[p]} from the shared wand "
                             "frames (the wand moved too little?)")
        R, t = pose
        R_world[child] = R @ R_world[p]
        t_world[child] = R @ t_world[p] + t
    for c in range(C):
        params[c, :3] = cv2.Rodrigues(R_world[c])[0].ravel()
        params[c, 3:6] = t_world[c]
    return params, root


# ---------------------------------------------------------------------------------------------
# The passes


def _models(params: np.ndarray, samples: WandSamples) -> list[CameraModel]:
    cams = []
    for c, p in enumerate(params):
        K = [[p[6], 0, p[7]], [0, p[6], p[8]], [0, 0, 1]]
        cams.append(CameraModel(samples.cameras[c], samples.sizes[c], K,
                                [p[9], p[10], 0, 0, 0], p[:3], p[3:6]))
    return cams


def _triangulate_wand(params: np.ndarray, samples: WandSamples, pixels: np.ndarray
                      ) -> np.ndarray:
    """(S, 3, 3) the three markers of each sample triangulated, NaN where < 2 cameras."""
    rig = CameraArrays.of(_models(params, samples))
    C, S = pixels.shape[:2]
    norm = undistort_points(rig, pixels.reshape(C, S * 3, 2))
    return triangulate(norm, rig.extrinsics).reshape(S, 3, 3)


def _observations(pixels: np.ndarray, use: np.ndarray) -> tuple[np.ndarray, ...]:
    """Flatten ``pixels`` (C, S, 3, 2) where ``use`` (C, S): px, camera, sample, point."""
    cam, sample = np.nonzero(use)
    obs_cam = np.repeat(cam, 3)
    obs_sample = np.repeat(sample, 3)
    obs_point = np.tile(np.arange(3), len(cam))
    return pixels[cam, sample].reshape(-1, 2), obs_cam, obs_sample, obs_point


def _solve(params: np.ndarray, wand: np.ndarray, pixels: np.ndarray, use: np.ndarray,
           free: np.ndarray, options: WandOptions, loss_scale: float, max_nfev: int,
           progress: Progress | None, span: tuple[float, float]
           ) -> tuple[np.ndarray, np.ndarray]:
    """One least-squares pass over the samples of ``pixels`` (C, S, 3, 2) marked in ``use``."""
    calls = [0]

    def callback(intermediate_result) -> None:  # noqa: ANN001 - scipy's OptimizeResult
        calls[0] += 1
        fraction = span[0] + (span[1] - span[0]) * min(calls[0] / max_nfev, 1.0)
        try:
            report_progress(progress, fraction)
        except Cancelled:
            raise StopIteration from None

    if options.solver == "reduced":
        return _solve_reduced(params, wand, pixels, use, free, options, loss_scale, max_nfev,
                              callback)
    obs_px, obs_cam, obs_sample, obs_point = _observations(pixels, use)
    problem = _Problem(obs_px, obs_cam, obs_sample, obs_point, pixels.shape[1], free, params,
                       options.middle_fraction, options.wand_length, options.length_weight)
    if options.jacobian == "analytic":
        jac = {"jac": problem.jacobian}
    elif options.jacobian == "2-point":
        jac = {"jac": "2-point", "jac_sparsity": problem.pattern}
    else:
        raise ValueError(f"jacobian must be 'analytic' or '2-point', got {options.jacobian!r}")
    x0 = problem.x0(params, wand)
    result = least_squares(
        problem.residuals, x0, method="trf", tr_solver="lsmr",
        x_scale=problem.x_scale(options.wand_length), loss="huber" if loss_scale > 0 else "linear",
        f_scale=loss_scale if loss_scale > 0 else 1.0, max_nfev=max_nfev, ftol=1e-9,
        xtol=1e-10, gtol=1e-10, callback=callback, **jac,
        # LSMR's default tolerances leave bundle-adjustment steps far from exact; then trf
        # crawls. Tight ones cost more LSMR iterations per step but far fewer steps.
        tr_options={"atol": 1e-12, "btol": 1e-12},
    )
    if result.status == -2:
        raise Cancelled("calibration cancelled")
    return problem.unpack(result.x)


def _solve_reduced(params: np.ndarray, wand: np.ndarray, pixels: np.ndarray, use: np.ndarray,
                   free: np.ndarray, options: WandOptions, loss_scale: float, max_nfev: int,
                   callback) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    robust = loss_scale > 0
    problem = _Reduced(pixels, use, free, params, wand, options.middle_fraction,
                       options.wand_length, options.length_weight, compress=not robust)
    result = least_squares(
        problem.residuals, problem.x0(), jac=problem.jacobian, method="trf", tr_solver="exact",
        x_scale=problem.x_scale(options.wand_length), loss="huber" if robust else "linear",
        f_scale=loss_scale if robust else 1.0, max_nfev=max_nfev, ftol=1e-9,
        xtol=1e-10, gtol=1e-10, callback=callback,
    )
    if result.status == -2:
        raise Cancelled("calibration cancelled")
    problem._at(result.x)
    return problem.unpack(result.x), problem._wand_at_x


def _errors(params: np.ndarray, wand: np.ndarray, pixels: np.ndarray, middle: float
            ) -> np.ndarray:
    """(C, S, 3) reprojection error of every marker, px (NaN where not observed)."""
    C, S = pixels.shape[:2]
    X = np.stack([wand[:, 0], (1 - middle) * wand[:, 0] + middle * wand[:, 1], wand[:, 1]],
                 axis=1).reshape(-1, 3)
    cam = np.repeat(np.arange(C), S * 3)
    uv = _project(params, cam, np.tile(X, (C, 1))).reshape(C, S, 3, 2)
    return np.linalg.norm(uv - pixels, axis=3)


def _reject(errors: np.ndarray, use: np.ndarray, options: WandOptions) -> np.ndarray:
    """The views kept: ``use`` minus those whose worst marker is an outlier."""
    worst = np.where(use, np.where(np.isfinite(errors), errors, np.inf).max(axis=2), np.inf)
    if not use.any():
        return use
    sigma = float(np.median(worst[use])) / 1.5  # median of the worst of 3 ~ 1.5 sigma
    limit = max(options.outlier_threshold * sigma, options.min_outlier_px)
    keep = use & (worst <= limit)
    return keep & (keep.sum(axis=0) >= 2)[None, :]


def _evenly(index: np.ndarray, n: int) -> np.ndarray:
    if len(index) <= n:
        return index
    return index[np.round(np.linspace(0, len(index) - 1, n)).astype(int)]


def bundle_adjust(samples: WandSamples, options: WandOptions | None = None,
                  progress: Progress | None = None) -> BundleResult:
    """Initial poses and bundle adjustment (module docstring); the world is the root camera's."""
    options = options or WandOptions()
    C = len(samples.cameras)
    known = _known_intrinsics(samples, options)
    pixels_all = _ideal_pixels(samples.pixels, known)
    found_all = np.isfinite(pixels_all).all(axis=(2, 3))
    frames = _evenly(np.flatnonzero(found_all.sum(axis=0) >= 2), options.max_samples)
    pixels, found = pixels_all[:, frames], found_all[:, frames]

    focal = initial_focals(samples, options)
    for c, model in known.items():
        focal[c] = model.K[0, 0]
    subset = WandSamples(samples.cameras, samples.sizes, pixels, frames, samples.ratios)
    params, root = initial_rig(subset, focal, options, found)
    free = np.ones((C, N_PARAMS), bool)
    free[root, POSE] = False
    if not options.distortion:
        free[:, 9:11] = False
    for c, model in known.items():
        params[c, 6:9] = model.K[0, 0], model.K[0, 2], model.K[1, 2]
        free[c, INTRINSICS] = False
    report_progress(progress, 0.05)

    log: list[str] = []
    params = _coarse_pass(params, subset, free, options, progress, log)
    params, wand, use = _fine_passes(params, subset, free, options, progress, log)
    obs_px, obs_cam, obs_sample, obs_point = _observations(pixels, found)
    residual = _errors(params, wand, pixels, options.middle_fraction)
    return BundleResult(params, wand, obs_px, obs_cam, obs_sample, obs_point,
                        use[obs_cam, obs_sample], residual[obs_cam, obs_sample, obs_point],
                        frames, log)


def _ideal_pixels(pixels: np.ndarray, known: dict[int, CameraModel]) -> np.ndarray:
    """``pixels`` (C, S, 3, 2) with the cameras of known intrinsics undistorted (ideal
    pixels of their ``K``), so that their distortion stays as given."""
    pixels = pixels.copy()
    for c, model in known.items():
        flat = pixels[c].reshape(-1, 2)
        seen = np.isfinite(flat).all(axis=1)
        ideal = np.full(flat.shape, np.nan)
        ideal[seen] = model.undistort(flat[seen]) * [model.K[0, 0], model.K[1, 1]] + model.K[:2, 2]
        pixels[c] = ideal.reshape(pixels[c].shape)
    return pixels


def _coarse_pass(params: np.ndarray, samples: WandSamples, free: np.ndarray,
                 options: WandOptions, progress: Progress | None, log: list[str]) -> np.ndarray:
    """From the cold start on ``coarse_samples`` samples with a robust loss: the cameras."""
    coarse = _evenly(np.arange(samples.pixels.shape[1]), options.coarse_samples)
    pixels = samples.pixels[:, coarse]
    tri = _triangulate_wand(params, samples, pixels)
    ok = np.isfinite(tri).all(axis=(1, 2))
    start = time.perf_counter()
    params, _ = _solve(params, tri[ok][:, [0, 2]], pixels[:, ok], samples.found[:, coarse][:, ok],
                       free, options, 4.0, 200, progress, (0.05, 0.3))
    log.append(f"coarse pass: {int(ok.sum())} samples, {time.perf_counter() - start:.1f} s")
    return params


def _fine_passes(params: np.ndarray, samples: WandSamples, free: np.ndarray,
                 options: WandOptions, progress: Progress | None, log: list[str]
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All samples, outliers rejected before each pass: cameras, wand (S, 2, 3), and the
    views (C, S) the last pass used."""
    pixels = samples.pixels
    tri = _triangulate_wand(params, samples, pixels)
    has_wand = np.isfinite(tri).all(axis=(1, 2))
    wand = np.where(has_wand[:, None, None], tri[:, [0, 2]], 0.0)
    candidates = samples.found & has_wand[None, :]
    n_passes = max(options.passes, 1)
    for k in range(n_passes):
        # Every view is judged against the latest model: one dropped early can come back.
        use = _reject(_errors(params, wand, pixels, options.middle_fraction), candidates,
                      options)
        sel = use.sum(axis=0) >= 2
        if sel.sum() < 10:
            raise InputError("wand take",
                             "fewer than 10 wand samples survive the outlier rejection")
        start = time.perf_counter()
        span = (0.3 + 0.7 * k / n_passes, 0.3 + 0.7 * (k + 1) / n_passes)
        params, wand[sel] = _solve(params, wand[sel], pixels[:, sel], use[:, sel], free,
                                   options, 0.0, 100, progress, span)
        use[:, ~sel] = False
        log.append(f"pass {k + 1}: {int(use.sum())} views of {int(sel.sum())} samples, "
                   f"{time.perf_counter() - start:.1f} s")
    return params, wand, use


def _known_intrinsics(samples: WandSamples, options: WandOptions) -> dict[int, CameraModel]:
    if options.intrinsics is None:
        return {}
    known = {}
    for c, name in enumerate(samples.cameras):
        if name in options.intrinsics.names:
            model = options.intrinsics.camera(name)
            if tuple(model.size) != tuple(samples.sizes[c]):
                raise InputError(f"intrinsics {name}", f"are for {model.size[0]}x{model.size[1]} "
                                 f"images, the take's are {samples.sizes[c][0]}x"
                                 f"{samples.sizes[c][1]}")
            known[c] = model
    return known


def calibrate_wand(samples: WandSamples, options: WandOptions | None = None,
                   progress: Progress | None = None) -> tuple[Calibration, CalibrationReport]:
    """Calibrate every camera of ``samples`` from the wand (see the module docstring).

    Returns the calibration (mm when ``wand_length`` is in mm) and its report.
    The world frame is :func:`~openmocap.calibration.floor.level_frame`'s: +Z up
    from the cameras' mean image vertical, the origin at the centre of the wand's
    volume; :func:`~openmocap.calibration.floor.locate_floor` puts it on the floor.
    """
    options = options or WandOptions()
    start = time.perf_counter()
    result = bundle_adjust(samples, options, progress)
    known = _known_intrinsics(samples, options)
    cameras = _models(result.params, samples)
    for c, model in known.items():
        cameras[c].K, cameras[c].dist = model.K.copy(), model.dist.copy()
    calibration = Calibration(cameras, "mm", {"method": "wand",
                                              "wand_length": float(options.wand_length)})
    calibration = transform(calibration, *level_frame(calibration, result.wand.reshape(-1, 3)))
    report = wand_report(calibration, samples, result, time.perf_counter() - start)
    calibration.metadata["error"] = round(report.rms_px, 4)
    report_progress(progress, 1.0)
    return calibration, report


def wand_lengths(calibration: Calibration, pixels: np.ndarray) -> np.ndarray:
    """(S,) distance between the triangulated end markers of each sample, NaN where < 2 cameras.

    ``pixels`` (C, S, 3, 2) distorted observations (NaN where missing).
    """
    rig = CameraArrays.of(calibration)
    C, S = pixels.shape[:2]
    ends = pixels[:, :, [0, 2]].reshape(C, 2 * S, 2)
    X = triangulate(undistort_points(rig, ends), rig.extrinsics).reshape(S, 2, 3)
    return np.linalg.norm(X[:, 1] - X[:, 0], axis=1)


def wand_report(calibration: Calibration, samples: WandSamples, result: BundleResult,
                seconds: float) -> CalibrationReport:
    """Per-camera RMS, samples and coverage, and the wand's length over the used samples."""
    reports = []
    inlier = result.inlier
    for c, name in enumerate(samples.cameras):
        mine = result.obs_cam == c
        used = mine & inlier
        reports.append(camera_report(name, samples.sizes[c], samples.pixels[
            c, result.sample_frames[result.obs_sample[used]], result.obs_point[used]],
            result.residual_px[used], int(used.sum()) // 3, int((mine & ~inlier).sum()) // 3))
    err = result.residual_px[inlier]
    rms = float(np.sqrt(np.mean(err**2))) if len(err) else float("nan")
    use = np.zeros((len(samples.cameras), len(result.sample_frames)), bool)
    use[result.obs_cam[inlier], result.obs_sample[inlier]] = True
    pix = np.where(use[..., None, None], samples.pixels[:, result.sample_frames], np.nan)
    lengths = wand_lengths(calibration, pix)
    lengths = lengths[np.isfinite(lengths)]
    return CalibrationReport("wand", reports, rms, seconds, float(np.mean(lengths)),
                             float(np.std(lengths)), list(result.log))


class WandCalibrator(Calibrator):
    """:func:`calibrate_wand` behind the :class:`Calibrator` interface.

    ``observations`` is ``(C, 3 S, 2)``: S wand samples, each three consecutive
    points (0 mm end, middle, far end), NaN where a camera did not see the
    whole wand. The last report is kept in :attr:`report`.
    """

    def __init__(self, options: WandOptions | None = None, progress: Progress | None = None
                 ) -> None:
        self.options = options or WandOptions()
        self.progress = progress
        self.report: CalibrationReport | None = None

    def calibrate(self, observations: np.ndarray, names: list[str],
                  sizes: list[tuple[int, int]]) -> Calibration:
        observations = np.asarray(observations, dtype=np.float64)
        if observations.ndim != 3 or observations.shape[2] != 2 or observations.shape[1] % 3:
            raise ValueError(f"observations must be (C, 3 S, 2), got {observations.shape}")
        C = len(observations)
        pixels = observations.reshape(C, -1, 3, 2).copy()
        pixels[~np.isfinite(pixels).all(axis=(2, 3))] = np.nan
        samples = WandSamples(list(names), [tuple(s) for s in sizes], pixels,
                              np.arange(pixels.shape[1]), np.full(C, np.nan))
        calibration, self.report = calibrate_wand(samples, self.options, self.progress)
        return calibration
