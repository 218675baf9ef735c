"""Linear (DLT) triangulation of points seen by several calibrated cameras.

Everything here is batched: arrays are ``(C, N, ...)`` over C cameras and N
points (or ``(N, ...)`` for 3D points), a missing observation is ``NaN``, and
there is no Python loop over points or cameras on the numeric path.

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

import numpy as np

from openmocap.calibration.camera import Calibration, CameraModel

METHODS = ("eigh", "svd")
"""``"eigh"``: smallest eigenvector of the 4x4 ``AᵀA`` (the default; the solve
takes about 1.6 µs per point for 6 cameras); ``"svd"``: smallest right singular
vector of the ``2C x 4`` ``A`` (about 4 µs). Forming ``AᵀA`` squares the
condition number, which the conditioning keeps harmless: both give the same
point to well under a micrometre (see the tests)."""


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

    @property
    def extrinsics(self) -> np.ndarray:
        """(C, 3, 4) ``[R | t]`` of every camera."""
        return np.concatenate([self.R, self.t[:, :, None]], axis=2)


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
    n_cams, n_points = points.shape[:2]
    seen = np.isfinite(points).all(axis=2)  # (C, N)
    ok = seen.sum(axis=0) >= max(min_cameras, 2)
    out = np.full((n_points, 3), np.nan)
    if not ok.any():
        return out

    # Conditioning: world' = (world - centre) / scale puts the rig at unit size.
    R, t = extrinsics[:, :, :3], extrinsics[:, :, 3]
    centres = -np.einsum("cji,cj->ci", R, t)
    centre = centres.mean(axis=0)
    scale = float(np.sqrt(((centres - centre) ** 2).sum(axis=1).mean()))
    if not scale > 0:  # one camera, or all at one place
        scale = float(np.linalg.norm(t, axis=1).mean()) or 1.0
    P = np.concatenate([R, ((R @ centre + t) / scale)[:, :, None]], axis=2)

    xy = points[:, ok].transpose(1, 0, 2)  # (k, C, 2)
    mask = seen[:, ok].T  # (k, C)
    xy = np.where(mask[:, :, None], xy, 0.0)
    rows = xy[:, :, :, None] * P[None, :, 2:3, :] - P[None, :, :2, :]  # (k, C, 2, 4)
    rows *= mask[:, :, None, None]

    # First estimate, for the depths only: inhomogeneous (w = 1) normal equations.
    A = rows.reshape(-1, 2 * n_cams, 4)
    M = A.transpose(0, 2, 1) @ A
    damping = 1e-12 * np.trace(M, axis1=1, axis2=2)[:, None, None] * np.eye(3)
    first = np.linalg.solve(M[:, :3, :3] + damping, -M[:, :3, 3:])[:, :, 0]  # (k, 3)

    # Rows over the point's depth in each camera: the residual of a row is then the
    # image error itself (Hartley & Sturm's iterative linear method, one iteration).
    depth = np.abs(first @ P[:, 2, :3].T + P[:, 2, 3])  # (k, C)
    weight = 1.0 / np.maximum(depth, 1e-3)
    A = (rows * weight[:, :, None, None]).reshape(-1, 2 * n_cams, 4)
    if method == "eigh":
        homogeneous = np.linalg.eigh(A.transpose(0, 2, 1) @ A)[1][:, :, 0]
    else:
        homogeneous = np.linalg.svd(A, full_matrices=False)[2][:, -1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        out[ok] = homogeneous[:, :3] / homogeneous[:, 3:] * scale + centre
    return out


def _distort(x: np.ndarray, y: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's radial-tangential model on ``(C, N)`` normalised coordinates, ``dist`` (C, 5)."""
    k1, k2, p1, p2, k3 = (dist[:, i, None] for i in range(5))
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def project_points(cameras: Rig, xyz: np.ndarray) -> np.ndarray:
    """World points ``(N, 3)`` -> distorted pixels ``(C, N, 2)`` in every camera.

    The batched equivalent of :meth:`CameraModel.project` (and of
    ``cv2.projectPoints``); points behind a camera come out too.
    """
    rig = CameraArrays.of(cameras)
    xyz = np.asarray(xyz, dtype=np.float64)
    _check_shape("xyz", xyz, (None, 3))
    cam = xyz @ rig.R.transpose(0, 2, 1) + rig.t[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = cam[..., 0] / cam[..., 2], cam[..., 1] / cam[..., 2]
    with np.errstate(over="ignore", invalid="ignore"):
        xd, yd = _distort(x, y, rig.dist)
    K = rig.K
    u = K[:, 0, 0, None] * xd + K[:, 0, 1, None] * yd + K[:, 0, 2, None]
    v = K[:, 1, 1, None] * yd + K[:, 1, 2, None]
    return np.stack([u, v], axis=-1)


def undistort_points(
    cameras: Rig, pixels: np.ndarray, *, max_iterations: int = 20, tolerance_px: float = 1e-6
) -> np.ndarray:
    """Distorted pixels ``(C, N, 2)`` -> undistorted normalised coordinates ``(C, N, 2)``.

    The exact inverse of :func:`project_points`'s distortion, by Newton's
    method on all cameras at once (what ``cv2.undistortPoints`` with a
    convergence criterion computes, one camera at a time). NaN stays NaN; a
    point whose solution does not map back to within ``tolerance_px`` pixels
    (distortion too strong to invert there) comes out NaN.
    """
    rig = CameraArrays.of(cameras)
    pixels = np.asarray(pixels, dtype=np.float64)
    _check_shape("pixels", pixels, (len(rig), None, 2))
    K = rig.K
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
    yd = (pixels[..., 1] - K[:, 1, 2, None]) / fy
    xd = (pixels[..., 0] - K[:, 0, 2, None] - K[:, 0, 1, None] * yd) / fx
    if not rig.dist.any():
        return np.stack([xd, yd], axis=-1)
    k1, k2, p1, p2, k3 = (rig.dist[:, i, None] for i in range(5))
    x, y = xd.copy(), yd.copy()
    step_tolerance = 1e-3 * tolerance_px / float(K[:, 0, 0].max())
    with np.errstate(all="ignore"):  # diverging points end up NaN below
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
            if not (np.abs(dx) + np.abs(dy) > step_tolerance).any():
                break
        bx, by = _distort(x, y, rig.dist)
        miss = np.hypot((bx - xd) * fx, (by - yd) * fy)
        bad = ~(miss <= tolerance_px)
    x[bad] = np.nan
    y[bad] = np.nan
    return np.stack([x, y], axis=-1)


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
