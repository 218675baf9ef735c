"""Linear (DLT) triangulation of points seen by several calibrated cameras.

Everything here is batched: arrays are ``(C, N, ...)`` over C cameras and N
points (or ``(N, ...)`` for 3D points), a missing observation is ``NaN``, and
each function is one call of a compiled kernel (numba, releasing the GIL) over
all its points: per frame, a capture calls these a few times with a few dozen
points, where the cost of many small numpy calls would dominate.

The linear method is Hartley & Zisserman, *Multiple View Geometry*, 2nd ed.,
section 12.2: each camera that sees a point contributes two rows
``x P3 - P1`` and ``y P3 - P2`` to a system ``A X = 0`` in the homogeneous
world point ``X``, solved in the least-squares sense: ``X`` is the right
singular vector of ``A`` with the smallest singular value, which is the
eigenvector of ``AᵀA`` with the smallest eigenvalue.

Conditioning: the world is first moved and scaled so that the camera centres
have their mean at the origin and an RMS distance of 1 from it. The rows of
a camera are then divided by the point's depth in that camera, taken from a
first estimate (the same rows solved with ``w = 1``), so that each row's
residual is the image error in normalised coordinates rather than that
error times the depth (Hartley & Sturm 1997, "Triangulation", the iterative
linear method, one iteration). This weighting replaces plain unit-length
row normalisation: it lowers the 3D error by about 6 % on a 6-camera rig.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit

from openmocap.calibration.camera import Calibration, CameraModel

_kernel = njit(cache=True, nogil=True, error_model="numpy")

METHODS = ("eigh", "svd")
"""``"eigh"``: smallest eigenvector of the 4x4 ``AᵀA``, by inverse iteration (the
default; about 1-2 µs per point for 6 cameras, undistortion and residual included);
``"svd"``: smallest right singular vector of the ``2C x 4`` ``A`` by LAPACK, batched in
numpy (about 3 times slower; a reference). Forming ``AᵀA`` squares the condition number, which the
conditioning keeps harmless: both give the same point to well under a micrometre
(see the tests)."""


@dataclass(frozen=True)
class CameraArrays:
    """A rig's parameters stacked over its C cameras, for batched maths.

    Attributes
    ----------
    R : (C, 3, 3) float64
        Rotations, world -> camera.
    t : (C, 3) float64
        Translations, world -> camera, calibration units.
    K : (C, 3, 3) float64
        Intrinsic matrices, pixels.
    dist : (C, 5) float64
        Distortion ``k1 k2 p1 p2 k3`` (OpenCV order).
    """

    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    dist: np.ndarray

    @classmethod
    def of(cls, cameras: Rig) -> CameraArrays:
        """Stack a :class:`Calibration` or a sequence of :class:`CameraModel` (or pass through)."""
        if isinstance(cameras, CameraArrays):
            return cameras
        models = cameras.cameras if isinstance(cameras, Calibration) else list(cameras)
        if not models:
            raise ValueError("expected at least one camera, got none")
        return cls(
            R=np.stack([c.R for c in models]),
            t=np.stack([c.tvec for c in models]),
            K=np.stack([c.K for c in models]),
            dist=np.stack([c.dist for c in models]),
        )

    def __len__(self) -> int:
        return len(self.R)

    @cached_property
    def extrinsics(self) -> np.ndarray:
        """(C, 3, 4) ``[R | t]`` of every camera."""
        return np.concatenate([self.R, self.t[:, :, None]], axis=2)

    @cached_property
    def conditioned(self) -> tuple[np.ndarray, float, np.ndarray]:
        """(P (C, 3, 4), scale, centre (3,)): see :func:`_conditioned`."""
        return _conditioned(self.extrinsics)


Rig = Calibration | Sequence[CameraModel] | CameraArrays


def _check_shape(name: str, array: np.ndarray, expected: tuple[int | None, ...]) -> None:
    ok = array.ndim == len(expected) and all(
        e is None or e == s for e, s in zip(expected, array.shape, strict=True)
    )
    if not ok:
        want = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ValueError(f"{name} must have shape {want}, got {array.shape}")


def triangulate(
    points: np.ndarray,
    extrinsics: np.ndarray,
    *,
    min_cameras: int = 2,
    method: str = "eigh",
) -> np.ndarray:
    """Linear least-squares (DLT) triangulation over every camera that sees each point.

    Conditioned and depth-weighted as the module docstring says.

    Parameters
    ----------
    points : (C, N, 2) float64
        Undistorted normalised image coordinates ``(X/Z, Y/Z)`` of N points in
        C cameras; NaN where camera c did not see point n.
    extrinsics : (C, 3, 4) float64
        ``[R | t]`` of each camera, world -> camera.
    min_cameras : int
        Points seen by fewer cameras (never fewer than 2) come out NaN.
    method : {"eigh", "svd"}
        How the homogeneous system is solved, see :data:`METHODS`.

    Returns
    -------
    (N, 3) float64
        World points, in the units of the translations; NaN where too few
        cameras saw the point.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r} (known: {', '.join(METHODS)})")
    points = np.asarray(points, dtype=np.float64)
    extrinsics = np.asarray(extrinsics, dtype=np.float64)
    _check_shape("extrinsics", extrinsics, (None, 3, 4))
    _check_shape("points", points, (len(extrinsics), None, 2))
    out = np.full((points.shape[1], 3), np.nan)
    if points.shape[1] == 0:
        return out

    P, scale, centre = _conditioned(extrinsics)
    if method == "svd":
        return _triangulate_svd(points, P, max(min_cameras, 2), scale, centre, out)
    _triangulate_points(np.ascontiguousarray(points), P, max(min_cameras, 2), scale, centre, out)
    return out


def _triangulate_svd(
    points: np.ndarray, P: np.ndarray, min_cameras: int, scale: float, centre: np.ndarray,
    out: np.ndarray,
) -> np.ndarray:
    """:func:`triangulate`'s ``"svd"`` method, batched in numpy (a reference, not the fast path)."""
    n_cams = len(P)
    seen = np.isfinite(points).all(axis=2)  # (C, N)
    ok = seen.sum(axis=0) >= min_cameras
    if not ok.any():
        return out
    mask = seen[:, ok].T  # (k, C)
    xy = np.where(mask[:, :, None], points[:, ok].transpose(1, 0, 2), 0.0)  # (k, C, 2)
    rows = xy[:, :, :, None] * P[None, :, 2:3, :] - P[None, :, :2, :]  # (k, C, 2, 4)
    rows *= mask[:, :, None, None]
    A = rows.reshape(-1, 2 * n_cams, 4)
    M = A.transpose(0, 2, 1) @ A
    damping = 1e-12 * np.trace(M, axis1=1, axis2=2)[:, None, None] * np.eye(3)
    first = np.linalg.solve(M[:, :3, :3] + damping, -M[:, :3, 3:])[:, :, 0]  # (k, 3)
    depth = np.abs(first @ P[:, 2, :3].T + P[:, 2, 3])  # (k, C)
    weight = 1.0 / np.maximum(depth, 1e-3)
    A = (rows * weight[:, :, None, None]).reshape(-1, 2 * n_cams, 4)
    homogeneous = np.linalg.svd(A, full_matrices=False)[2][:, -1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        out[ok] = homogeneous[:, :3] / homogeneous[:, 3:] * scale + centre
    return out


def _conditioned(extrinsics: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Projection matrices (C, 3, 4) of the rig moved and scaled so that its camera
    centres have their mean at the origin and an RMS distance of 1 from it:
    world' = (world - centre) / scale. Returns (P, scale, centre)."""
    R, t = extrinsics[:, :, :3], extrinsics[:, :, 3]
    centres = -np.einsum("cji,cj->ci", R, t)
    centre = centres.mean(axis=0)
    scale = float(np.sqrt(((centres - centre) ** 2).sum(axis=1).mean()))
    if not scale > 0:  # one camera, or all at one place
        scale = float(np.linalg.norm(t, axis=1).mean()) or 1.0
    P = np.concatenate([R, ((R @ centre + t) / scale)[:, :, None]], axis=2)
    return np.ascontiguousarray(P), scale, centre


def project_points(cameras: Rig, xyz: np.ndarray) -> np.ndarray:
    """World points ``(N, 3)`` -> distorted pixels ``(C, N, 2)`` in every camera.

    The batched equivalent of :meth:`CameraModel.project` (and of
    ``cv2.projectPoints``); points behind a camera come out too.
    """
    rig = CameraArrays.of(cameras)
    xyz = np.asarray(xyz, dtype=np.float64)
    _check_shape("xyz", xyz, (None, 3))
    out = np.empty((len(rig), len(xyz), 2))
    _project(rig.R, rig.t, rig.K, rig.dist, np.ascontiguousarray(xyz), out)
    return out


UNDISTORT_ITERATIONS = 20
UNDISTORT_TOLERANCE_PX = 1e-6
"""Newton's method for undistortion: at most this many steps, and a solution must map back
within this many pixels."""


def undistort_points(
    cameras: Rig, pixels: np.ndarray, *, max_iterations: int = UNDISTORT_ITERATIONS,
    tolerance_px: float = UNDISTORT_TOLERANCE_PX,
) -> np.ndarray:
    """Distorted pixels ``(C, N, 2)`` -> undistorted normalised coordinates ``(C, N, 2)``.

    The exact inverse of :func:`project_points`'s distortion, by Newton's
    method on each point (what ``cv2.undistortPoints`` with a
    convergence criterion computes, one camera at a time). NaN stays NaN; a
    point whose solution does not map back to within ``tolerance_px`` pixels
    (distortion too strong to invert there) comes out NaN.
    """
    rig = CameraArrays.of(cameras)
    pixels = np.asarray(pixels, dtype=np.float64)
    _check_shape("pixels", pixels, (len(rig), None, 2))
    out = np.empty(pixels.shape)
    _undistort(rig.K, rig.dist, np.ascontiguousarray(pixels), int(max_iterations),
               float(tolerance_px), out)
    return out


def reprojection_errors(cameras: Rig, xyz: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """(C, N) distance in pixels between each observation and its point's projection.

    ``xyz`` is ``(N, 3)`` world points, ``pixels`` ``(C, N, 2)`` distorted
    observations; NaN where either is missing.
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    diff = project_points(cameras, xyz) - pixels
    return np.hypot(diff[..., 0], diff[..., 1])


def reprojection_residual(
    cameras: Rig, xyz: np.ndarray, pixels: np.ndarray, used: np.ndarray | None = None
) -> np.ndarray:
    """(N,) RMS reprojection error in pixels of each point over the cameras used.

    ``sqrt(mean over used cameras of |projection - observation|²)``, with the
    projection through each camera's full model (distortion included).
    ``used`` is ``(N, C)`` bool, by default every camera with an observation;
    NaN for a point with no camera used or no position.
    """
    errors = reprojection_errors(cameras, xyz, pixels)  # (C, N)
    if used is None:
        used = np.isfinite(errors).T
    used = np.asarray(used, dtype=bool)
    _check_shape("used", used, (errors.shape[1], errors.shape[0]))
    squared = np.where(used.T, errors, 0.0) ** 2
    count = used.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        residual = np.sqrt(squared.sum(axis=0) / count)
    residual[count == 0] = np.nan
    return residual


def triangulate_pixels(
    calibration: Rig, pixels: np.ndarray, *, min_cameras: int = 2, method: str = "eigh"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate distorted pixel observations with a calibrated rig.

    Parameters
    ----------
    calibration : Calibration, sequence of CameraModel or CameraArrays
        The C cameras, in the order of ``pixels``.
    pixels : (C, N, 2) float64
        Distorted pixel coordinates; NaN where camera c did not see point n.
    min_cameras, method
        As for :func:`triangulate`.

    Returns
    -------
    xyz : (N, 3) float64
        World points in calibration units; NaN where too few cameras saw them.
    residual : (N,) float64
        RMS reprojection error in pixels over the cameras used (NaN if none).
    used : (N, C) bool
        The cameras each point was triangulated from (all False when NaN).
    """
    rig = CameraArrays.of(calibration)
    normalised = undistort_points(rig, pixels)
    xyz = triangulate(normalised, rig.extrinsics, min_cameras=min_cameras, method=method)
    used = np.isfinite(normalised).all(axis=2).T & np.isfinite(xyz).all(axis=1)[:, None]
    return xyz, reprojection_residual(rig, xyz, pixels, used), used


def triangulate_checked(
    calibration: Rig,
    pixels: np.ndarray,
    *,
    min_cameras: int = 2,
    max_residual_px: float = np.inf,
    retry: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`triangulate_pixels` (``"eigh"``), keeping points that reproject within a limit.

    A point whose RMS reprojection error exceeds ``max_residual_px``, and that more
    than ``min_cameras`` cameras saw, is solved again leaving out each of its
    cameras in turn (with ``retry``); the best of those replaces it if it has
    a lower error. A point still over the limit comes out NaN with no camera
    used. Arguments and results are those of :func:`triangulate_pixels`.
    """
    rig = CameraArrays.of(calibration)
    pixels = np.ascontiguousarray(pixels, dtype=np.float64)
    _check_shape("pixels", pixels, (len(rig), None, 2))
    n_points = pixels.shape[1]
    xyz = np.full((n_points, 3), np.nan)
    residual = np.full(n_points, np.nan)
    used = np.zeros((n_points, len(rig)), dtype=bool)
    normalised = undistort_points(rig, pixels)
    P, scale, centre = rig.conditioned
    _triangulate_checked(
        rig.R, rig.t, rig.K, rig.dist, P, scale, centre, pixels, normalised,
        max(int(min_cameras), 2), float(max_residual_px), bool(retry), xyz, residual, used,
    )
    return xyz, residual, used


@_kernel
def _solve_spd(A, b, n, damping, x):
    """Solve ``(A[:n, :n] + damping I) x = b[:n]`` (A symmetric positive semi-definite) by
    Gaussian elimination with partial pivoting, in scratch copies; writes ``x[:n]``."""
    M = np.empty((4, 5))
    for i in range(n):
        for j in range(n):
            M[i, j] = A[i, j]
        M[i, i] += damping
        M[i, n] = b[i]
    for k in range(n):
        pivot = k
        for i in range(k + 1, n):
            if abs(M[i, k]) > abs(M[pivot, k]):
                pivot = i
        if pivot != k:
            for j in range(k, n + 1):
                M[k, j], M[pivot, j] = M[pivot, j], M[k, j]
        for i in range(k + 1, n):
            f = M[i, k] / M[k, k]
            for j in range(k, n + 1):
                M[i, j] -= f * M[k, j]
    for i in range(n - 1, -1, -1):
        total = M[i, n]
        for j in range(i + 1, n):
            total -= M[i, j] * x[j]
        x[i] = total / M[i, i]


@_kernel
def _normal_matrix(points, n, use, P, weight, M):
    """``M = AᵀA`` (4, 4) of the DLT rows of point ``n`` over the cameras ``use``, each
    camera's two rows scaled by ``weight[c]``."""
    M[:] = 0.0
    row = np.empty(4)
    for c in range(points.shape[0]):
        if not use[c]:
            continue
        for k in range(2):
            coordinate = points[c, n, k]
            for j in range(4):
                row[j] = weight[c] * (coordinate * P[c, 2, j] - P[c, k, j])
            for i in range(4):
                for j in range(4):
                    M[i, j] += row[i] * row[j]


@_kernel
def solve_point(points, n, use, P, scale, centre, out):
    """Triangulate point ``n`` of ``points`` (C, N, 2) from the cameras ``use`` (C,) bool
    (each with a finite observation) into ``out`` (3,), with conditioned ``P`` (C, 3, 4);
    for kernels, see :func:`triangulate`."""
    n_cams = points.shape[0]
    weight = np.ones(n_cams)
    M = np.empty((4, 4))
    _normal_matrix(points, n, use, P, weight, M)
    # First estimate, for the depths only: inhomogeneous (w = 1) normal equations.
    trace = M[0, 0] + M[1, 1] + M[2, 2] + M[3, 3]
    first = np.empty(4)
    for j in range(3):
        first[j] = -M[j, 3]
    _solve_spd(M, first, 3, 1e-12 * trace, first)
    # Rows over the point's depth in each camera (Hartley & Sturm, one iteration).
    for c in range(n_cams):
        depth = abs(first[0] * P[c, 2, 0] + first[1] * P[c, 2, 1]
                    + first[2] * P[c, 2, 2] + P[c, 2, 3])
        weight[c] = 1.0 / max(depth, 1e-3)
    _normal_matrix(points, n, use, P, weight, M)
    # The eigenvector of the smallest eigenvalue, by inverse iteration from the first
    # estimate: the eigenvalue is far below the others (it is the squared image error),
    # so each step multiplies the error by their ratio and two or three steps suffice.
    v = np.empty(4)
    y = np.empty(4)
    v[:3] = first[:3]
    v[3] = 1.0
    trace = M[0, 0] + M[1, 1] + M[2, 2] + M[3, 3]
    for _ in range(8):
        _solve_spd(M, v, 4, 1e-12 * trace, y)
        norm = np.sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2] + y[3] * y[3])
        if y[3] < 0:
            norm = -norm
        change = 0.0
        for j in range(4):
            y[j] /= norm
            change = max(change, abs(y[j] - v[j]))
            v[j] = y[j]
        if change < 1e-15:
            break
    for j in range(3):
        out[j] = v[j] / v[3] * scale + centre[j]


@_kernel
def _triangulate_points(points, P, min_cameras, scale, centre, out):
    """:func:`triangulate` for each point of ``points`` (C, N, 2) with conditioned
    ``P`` (C, 3, 4); writes ``out`` (N, 3), leaving NaN where too few cameras."""
    n_cams, n_points = points.shape[0], points.shape[1]
    use = np.zeros(n_cams, dtype=np.bool_)
    for n in range(n_points):
        seen = 0
        for c in range(n_cams):
            use[c] = np.isfinite(points[c, n, 0]) and np.isfinite(points[c, n, 1])
            seen += use[c]
        if seen >= min_cameras:
            solve_point(points, n, use, P, scale, centre, out[n])


@_kernel
def project_pixel(R, t, K, dist, c, X):
    """World point ``X`` (3,) -> distorted pixel (u, v) in camera ``c`` (also behind it);
    for kernels, see :func:`project_points`."""
    cx = R[c, 0, 0] * X[0] + R[c, 0, 1] * X[1] + R[c, 0, 2] * X[2] + t[c, 0]
    cy = R[c, 1, 0] * X[0] + R[c, 1, 1] * X[1] + R[c, 1, 2] * X[2] + t[c, 1]
    cz = R[c, 2, 0] * X[0] + R[c, 2, 1] * X[1] + R[c, 2, 2] * X[2] + t[c, 2]
    x, y = cx / cz, cy / cz
    k1, k2, p1, p2, k3 = dist[c, 0], dist[c, 1], dist[c, 2], dist[c, 3], dist[c, 4]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return K[c, 0, 0] * xd + K[c, 0, 1] * yd + K[c, 0, 2], K[c, 1, 1] * yd + K[c, 1, 2]


@_kernel
def _project(R, t, K, dist, xyz, out):
    """:func:`project_points` into ``out`` (C, N, 2)."""
    for c in range(R.shape[0]):
        for n in range(xyz.shape[0]):
            out[c, n, 0], out[c, n, 1] = project_pixel(R, t, K, dist, c, xyz[n])


@_kernel
def _rms(R, t, K, dist, pixels, n, use, xyz):
    """RMS reprojection error (px) of ``xyz`` (3,) over the cameras ``use`` of point ``n``."""
    total = 0.0
    count = 0
    for c in range(pixels.shape[0]):
        if use[c]:
            u, v = project_pixel(R, t, K, dist, c, xyz)
            total += (u - pixels[c, n, 0]) ** 2 + (v - pixels[c, n, 1]) ** 2
            count += 1
    return np.sqrt(total / count) if count else np.nan


@_kernel
def _triangulate_checked(R, t, K, dist, P, scale, centre, pixels, normalised, min_cameras,
                         max_residual, retry, xyz, residual, used):
    """:func:`triangulate_checked` into ``xyz`` (N, 3), ``residual`` (N,), ``used`` (N, C)."""
    n_cams, n_points = pixels.shape[0], pixels.shape[1]
    use = np.zeros(n_cams, dtype=np.bool_)
    trial = np.zeros(n_cams, dtype=np.bool_)
    point = np.empty(3)
    for n in range(n_points):
        seen = 0
        for c in range(n_cams):
            use[c] = np.isfinite(normalised[c, n, 0]) and np.isfinite(normalised[c, n, 1])
            seen += use[c]
        if seen < min_cameras:
            continue
        solve_point(normalised, n, use, P, scale, centre, point)
        best = _rms(R, t, K, dist, pixels, n, use, point)
        xyz[n] = point
        used[n] = use
        if retry and not best <= max_residual and seen > min_cameras:
            # Leave each camera out in turn; keep the best if it beats the full solution.
            for left_out in range(n_cams):
                if not use[left_out]:
                    continue
                trial[:] = use
                trial[left_out] = False
                solve_point(normalised, n, trial, P, scale, centre, point)
                error = _rms(R, t, K, dist, pixels, n, trial, point)
                if error < best:
                    best = error
                    xyz[n] = point
                    used[n] = trial
        if best <= max_residual:
            residual[n] = best
        else:
            xyz[n] = np.nan
            used[n] = False


@_kernel
def undistort_pixel(K, dist, c, u, v, max_iterations, tolerance_px, step_tolerance):
    """Distorted pixel (u, v) of camera ``c`` -> undistorted normalised (x, y), by Newton's
    method: NaN where the solution does not map back within ``tolerance_px`` pixels (the
    distortion is too strong to invert there, or it diverged). For kernels; see
    :func:`undistort_points`."""
    fx, fy = K[c, 0, 0], K[c, 1, 1]
    k1, k2, p1, p2, k3 = dist[c, 0], dist[c, 1], dist[c, 2], dist[c, 3], dist[c, 4]
    yd = (v - K[c, 1, 2]) / fy
    xd = (u - K[c, 0, 2] - K[c, 0, 1] * yd) / fx
    if not (np.isfinite(xd) and np.isfinite(yd)):
        return np.nan, np.nan
    x, y = xd, yd
    for _ in range(max_iterations):
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = 2 * (k1 + r2 * (2 * k2 + 3 * k3 * r2))  # d radial / d r, over r
        ex = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
        ey = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
        jxx = radial + x * x * dradial + 2 * p1 * y + 6 * p2 * x
        jxy = x * y * dradial + 2 * p1 * x + 2 * p2 * y
        jyy = radial + y * y * dradial + 6 * p1 * y + 2 * p2 * x
        det = jxx * jyy - jxy * jxy
        dx = (jyy * ex - jxy * ey) / det
        dy = (jxx * ey - jxy * ex) / det
        x -= dx
        y -= dy
        if not abs(dx) + abs(dy) > step_tolerance:
            break
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    bx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    by = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    if np.hypot((bx - xd) * fx, (by - yd) * fy) <= tolerance_px:
        return x, y
    return np.nan, np.nan


@_kernel
def _undistort(K, dist, pixels, max_iterations, tolerance_px, out):
    """:func:`undistort_points` into ``out`` (C, N, 2), by Newton's method per point."""
    step_tolerance = 1e-3 * tolerance_px / K[:, 0, 0].max()
    for c in range(pixels.shape[0]):
        for n in range(pixels.shape[1]):
            out[c, n, 0], out[c, n, 1] = undistort_pixel(
                K, dist, c, pixels[c, n, 0], pixels[c, n, 1], max_iterations, tolerance_px,
                step_tolerance,
            )
