"""The original program's calibration: two cameras by differential evolution (thesis section 4.4).

After de la Fraga & Vite Silva (2008), as the thesis does it: two identical
cameras with a perfect lens (no distortion, principal point at the image
centre) share one focal length ``f``; camera 1 is the world origin, and camera
2's pose is its Rodrigues rotation vector ``r`` and translation ``t``
(world -> camera 2). The seven unknowns ``(f, r, t)`` lie in a box set by the
user: ``min_focal_px <= f <= max_focal_px``, every component of ``r`` within
``max_rotation_deg`` (and ``|r|`` too), every component of ``t`` within
``translation_range``.

The cost of a candidate is the thesis's: for every pair of POIs labelled
alike in both images, triangulate the point by SVD (the linear method, with
the candidate's two projection matrices), project it back into both images
and add the two pixel distances to the observations. A candidate outside the
bounds, or that puts a point behind a camera, gets a penalty on top.

``scipy.optimize.differential_evolution`` (strategy best1bin: the thesis's
mutation ``a1 + F (a2 - a3)`` and binomial recombination with probability
``Cr``, then greedy selection) searches the box for a fixed number of
generations, the thesis's stopping rule; the whole population is costed in
one batched call per generation. The best individual is then refined by a
two-view bundle adjustment (``scipy.optimize.least_squares``, the points
free, ``|t|`` held). The cost does not change with ``|t|``, so the result has
no metric scale: distances are right up to one common factor.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from openmocap.calibration.base import Calibrator
from openmocap.calibration.camera import Calibration, CameraModel
from openmocap.calibration.report import (
    CalibrationReport,
    Cancelled,
    Progress,
    camera_report,
    report_progress,
)
from openmocap.errors import InputError

STRATEGY = "rand1bin"
PENALTY = 1e7
CENTROID_NOISE_PX = 0.1
"""A marker centroid's typical precision, px: the least noise the focal length's uncertainty
is estimated with (a fit through few markers can leave smaller residuals than that)."""
"""Added to the cost of a candidate outside the bounds or with a point behind a camera (px)."""


@dataclass
class DEParameters:
    """The original's calibration dialog (thesis figure 4.7).

    Attributes
    ----------
    individuals : population size (the whole population, not scipy's multiplier).
    generations : generations to run (the stopping rule).
    mutation : the differential weight F (0.3-0.9 is the useful range).
    recombination : the crossover probability Cr (0-1).
    translation_range : every component of camera 2's translation lies within
        +/- this (units of the result, which has no metric scale).
    max_rotation_deg : the largest rotation of camera 2 relative to camera 1, degrees.
    min_focal_px, max_focal_px : bounds of the shared focal length, px.
    seed : seeds the population (None: a fresh one every run).
    refine : polish the best individual with least squares.
    """

    individuals: int = 60
    generations: int = 300
    mutation: float = 0.5
    recombination: float = 0.9
    translation_range: float = 1000.0
    max_rotation_deg: float = 45.0
    min_focal_px: float = 300.0
    max_focal_px: float = 2000.0
    seed: int | None = 0
    refine: bool = True

    def check(self) -> None:
        """Raise :class:`InputError` naming the first unusable field."""
        if self.individuals < 5:
            raise InputError("individuals", f"must be at least 5, got {self.individuals}")
        if self.generations < 1:
            raise InputError("generations", f"must be at least 1, got {self.generations}")
        if not 0 < self.mutation <= 2:
            raise InputError("mutation", f"F must be in (0, 2], got {self.mutation}")
        if not 0 <= self.recombination <= 1:
            raise InputError("recombination", f"Cr must be in [0, 1], got {self.recombination}")
        if not self.translation_range > 0:
            raise InputError("translation range", f"must be positive, got "
                             f"{self.translation_range}")
        if not 0 < self.max_rotation_deg <= 180:
            raise InputError("maximum rotation", f"must be in (0, 180] degrees, got "
                             f"{self.max_rotation_deg}")
        if not 0 < self.min_focal_px < self.max_focal_px:
            raise InputError("focal length", "needs 0 < minimum < maximum, got "
                             f"{self.min_focal_px} and {self.max_focal_px}")

    @property
    def bounds(self) -> np.ndarray:
        """(7, 2) lower and upper bounds of ``(f, rx, ry, rz, tx, ty, tz)``."""
        r = np.radians(self.max_rotation_deg)
        t = self.translation_range
        return np.array([[self.min_focal_px, self.max_focal_px]] + [[-r, r]] * 3 + [[-t, t]] * 3)


def rodrigues(r: np.ndarray) -> np.ndarray:
    """Rotation vectors ``(n, 3)`` -> matrices ``(n, 3, 3)``."""
    from openmocap.calibration.bundle import rodrigues as batched

    return batched(r)


def triangulate_two(x1: np.ndarray, x2: np.ndarray, R: np.ndarray, t: np.ndarray
                    ) -> np.ndarray:
    """SVD triangulation of N points in two cameras, for S candidate poses at once.

    Parameters
    ----------
    x1, x2 : (S, N, 2) normalised image coordinates in cameras 1 and 2.
    R : (S, 3, 3), t : (S, 3) camera 2's pose; camera 1 is ``[I | 0]``.

    Returns
    -------
    (S, N, 3) world points (camera 1's frame).
    """
    S, N = x1.shape[:2]
    # Conditioning (Hartley): solve in a world moved to the cameras' midpoint and scaled
    # to half their distance, so the homogeneous unknown is not dominated by large
    # coordinates; without it the algebraic solution errs by ~20 x the geometric noise.
    c2 = -np.einsum("sji,sj->si", R, t)
    mid = c2 / 2
    scale = np.linalg.norm(mid, axis=1)
    scale = np.where(scale > 0, scale, 1.0)
    P1 = np.concatenate([np.broadcast_to(np.eye(3), (S, 3, 3)), (mid / scale[:, None])[:, :, None]],
                        axis=2)
    P2 = np.concatenate([R, ((np.einsum("sij,sj->si", R, mid) + t) / scale[:, None])[:, :, None]],
                        axis=2)
    A = np.empty((S, N, 4, 4))
    for row, (P, x, k) in enumerate([(P1, x1, 0), (P1, x1, 1), (P2, x2, 0), (P2, x2, 1)]):
        A[:, :, row] = x[:, :, k, None] * P[:, None, 2] - P[:, None, k]
    A /= np.linalg.norm(A, axis=3, keepdims=True)
    # The right singular vector of A with the smallest singular value, as the eigenvector
    # of AᵀA with the smallest eigenvalue (the same vector, half the cost when batched).
    X = np.linalg.eigh(A.transpose(0, 1, 3, 2) @ A)[1][..., 0]  # (S, N, 4)
    with np.errstate(divide="ignore", invalid="ignore"):
        return X[..., :3] / X[..., 3:] * scale[:, None, None] + mid[:, None, :]


def de_cost(v: np.ndarray, p1: np.ndarray, p2: np.ndarray, centre: np.ndarray,
            max_rotation: float) -> np.ndarray:
    """The thesis's cost of candidates ``v`` (7, S) = (f, r, t): summed reprojection
    distances (px) of the labelled pairs ``p1``, ``p2`` (N, 2) px, plus penalties.

    ``centre`` (2,) is the principal point; ``max_rotation`` bounds ``|r|`` (radians).
    """
    v = np.asarray(v, dtype=np.float64).reshape(7, -1)
    f, r, t = v[0], v[1:4].T, v[4:7].T
    R = rodrigues(r)
    x1 = (p1[None] - centre) / f[:, None, None]
    x2 = (p2[None] - centre) / f[:, None, None]
    X = triangulate_two(x1, x2, R, t)  # (S, N, 3)
    X2 = np.einsum("sij,snj->sni", R, X) + t[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        u1 = X[..., :2] / X[..., 2:3] * f[:, None, None] + centre
        u2 = X2[..., :2] / X2[..., 2:3] * f[:, None, None] + centre
        cost = (np.linalg.norm(u1 - p1, axis=2) + np.linalg.norm(u2 - p2, axis=2)).sum(axis=1)
    behind = ((X[..., 2] <= 0) | (X2[..., 2] <= 0)).sum(axis=1)
    cost = np.where(np.isfinite(cost), cost, PENALTY)
    cost += PENALTY * behind
    cost += PENALTY * (np.linalg.norm(r, axis=1) > max_rotation)
    return cost


def calibrate_two_cameras(
    points1: np.ndarray,
    points2: np.ndarray,
    sizes: tuple[tuple[int, int], tuple[int, int]],
    names: tuple[str, str] = ("cam0", "cam1"),
    parameters: DEParameters | None = None,
    callback: Progress | None = None,
) -> tuple[Calibration, CalibrationReport]:
    """The thesis's two-camera calibration (module docstring) from labelled POI pairs.

    Parameters
    ----------
    points1, points2 : (N, 2) float64 px, the same N >= 6 markers seen by cameras 1 and 2.
    sizes : each camera's (width, height) px; they must be equal (identical cameras).
    names : the two cameras' names.
    parameters : the dialog's fields.
    callback : ``callback(progress) -> bool``, called once per generation with the
        fraction done; returning True cancels (raises :class:`Cancelled`).

    Returns
    -------
    calibration : camera 1 at the origin, camera 2 at the estimated pose, both with
        the shared focal length; units are arbitrary (labelled ``mm``; metadata
        ``scale = "arbitrary"``).
    report : per-camera RMS reprojection error of the labelled points.
    """
    from scipy.optimize import differential_evolution
    from scipy.stats import qmc

    parameters = parameters or DEParameters()
    parameters.check()
    p1 = np.asarray(points1, dtype=np.float64).reshape(-1, 2)
    p2 = np.asarray(points2, dtype=np.float64).reshape(-1, 2)
    if len(p1) != len(p2):
        raise ValueError(f"points1 and points2 differ in length: {len(p1)} and {len(p2)}")
    if len(p1) < 6:
        raise InputError("labels", f"differential evolution needs at least 6 markers labelled "
                         f"in both cameras, got {len(p1)}")
    if tuple(sizes[0]) != tuple(sizes[1]):
        raise InputError("cameras", f"the method assumes identical cameras; image sizes "
                         f"{sizes[0]} and {sizes[1]} differ")
    w, h = sizes[0]
    centre = np.array([(w - 1) / 2, (h - 1) / 2])
    bounds = parameters.bounds
    max_rotation = np.radians(parameters.max_rotation_deg)
    start = time.perf_counter()

    generation, cancelled = [0], [False]

    def on_generation(intermediate_result) -> bool:  # noqa: ANN001 - scipy's OptimizeResult
        generation[0] += 1
        if callback is not None and callback(0.9 * generation[0] / parameters.generations):
            cancelled[0] = True
        return cancelled[0]

    sampler = qmc.LatinHypercube(d=7, rng=np.random.default_rng(parameters.seed))
    init = qmc.scale(sampler.random(parameters.individuals), bounds[:, 0], bounds[:, 1])
    result = differential_evolution(
        de_cost, bounds, args=(p1, p2, centre, max_rotation),
        maxiter=parameters.generations, init=init, strategy=STRATEGY, mutation=parameters.mutation,
        recombination=parameters.recombination, tol=0.0, atol=0.0, polish=False,
        updating="deferred", vectorized=True, rng=np.random.default_rng(parameters.seed),
        callback=on_generation,
    )
    if cancelled[0]:
        raise Cancelled("calibration cancelled")
    best = result.x
    if result.fun >= PENALTY:
        raise InputError("differential evolution", "no candidate put every labelled marker "
                         "in front of both cameras: widen the bounds or add generations")
    notes = [f"differential evolution: {generation[0]} generations of "
             f"{parameters.individuals}, cost {result.fun:.3f} px"]
    focal_std = None
    if parameters.refine:
        best, focal_std = _refine(best, p1, p2, centre,
                                  (parameters.min_focal_px, parameters.max_focal_px))
        notes.append(f"refined by least squares: cost {de_cost(best, p1, p2, centre, np.pi)[0]:.3f}"
                     " px")
    report_progress(callback, 1.0)
    f, r, t = best[0], best[1:4], best[4:7]
    K = [[f, 0, centre[0]], [0, f, centre[1]], [0, 0, 1]]
    cameras = [CameraModel(names[0], sizes[0], K),
               CameraModel(names[1], sizes[1], K, np.zeros(5), r, t)]
    spread = f" +/- {focal_std:.1f}" if focal_std is not None else ""
    notes.append(f"focal length {f:.1f}{spread} px; the reconstruction has no metric scale")
    calibration = Calibration(cameras, "mm", {"method": "differential-evolution",
                                              "scale": "arbitrary"})
    report = _report(calibration, p1, p2, time.perf_counter() - start, notes)
    report.focal_std_px = focal_std
    calibration.metadata["error"] = round(report.rms_px, 4)
    return calibration, report


def _refine(v: np.ndarray, p1: np.ndarray, p2: np.ndarray, centre: np.ndarray,
            focal_bounds: tuple[float, float]) -> tuple[np.ndarray, float | None]:
    """Two-view bundle adjustment from candidate ``v`` (7,): f (within ``focal_bounds``), r,
    the direction of t (|t| held) and the points free.

    Returns the refined (7,), its rotation vector the shortest (``|r| <= pi``), and the
    standard deviation of f (px) from the fit's covariance with the residuals' noise (at
    least :data:`CENTROID_NOISE_PX`), None when it cannot be estimated.
    """
    from scipy.optimize import least_squares

    f0, r0, t0 = v[0], v[1:4], v[4:7]
    scale = np.linalg.norm(t0)
    t_hat = t0 / scale
    e1 = np.cross(t_hat, [1.0, 0, 0] if abs(t_hat[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(t_hat, e1)
    R0 = rodrigues(r0[None])
    X0 = triangulate_two(((p1 - centre) / f0)[None], ((p2 - centre) / f0)[None], R0,
                         t0[None])[0]

    def unpack(x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        direction = t_hat + x[4] * e1 + x[5] * e2
        return x[0], x[1:4], scale * direction / np.linalg.norm(direction), x[6:].reshape(-1, 3)

    def residuals(x: np.ndarray) -> np.ndarray:
        f, r, t, X = unpack(x)
        X2 = X @ rodrigues(r[None])[0].T + t
        u1 = X[:, :2] / X[:, 2:] * f + centre
        u2 = X2[:, :2] / X2[:, 2:] * f + centre
        return np.concatenate([(u1 - p1).ravel(), (u2 - p2).ravel()])

    x0 = np.concatenate([[f0], r0, [0.0, 0.0], X0.ravel()])
    if not np.isfinite(x0).all():
        return v, None
    low = np.full(len(x0), -np.inf)
    high = np.full(len(x0), np.inf)
    low[0], high[0] = focal_bounds
    x0[0] = np.clip(x0[0], *focal_bounds)
    fit = least_squares(residuals, x0, bounds=(low, high), method="trf", x_scale="jac")
    f, r, t, _ = unpack(fit.x)
    angle = np.linalg.norm(r)
    if angle > np.pi:  # the same rotation the short way round
        r = r * (1 - 2 * np.pi / angle)
    refined = np.concatenate([[f], r, t])
    if not np.isfinite(refined).all():
        return v, None
    return refined, _focal_std(fit.jac, fit.fun)


def _focal_std(jac: np.ndarray, residuals: np.ndarray) -> float | None:
    """Standard deviation of the first unknown (f, px) of a least-squares fit: its variance
    ``sigma^2 (J^T J)^-1``, sigma from the residuals over the spare degrees of freedom (at
    least :data:`CENTROID_NOISE_PX`); None without spare degrees of freedom."""
    jac = np.asarray(jac, dtype=np.float64)
    dof = jac.shape[0] - jac.shape[1]
    if dof <= 0:
        return None
    sigma = max(float(np.sqrt(np.sum(residuals**2) / dof)), CENTROID_NOISE_PX)
    # Columns scaled to unit length so the inverse is well conditioned.
    norms = np.linalg.norm(jac, axis=0)
    norms = np.where(norms > 0, norms, 1.0)
    inverse = np.linalg.pinv((jac / norms).T @ (jac / norms))
    return float(sigma * np.sqrt(max(inverse[0, 0], 0.0)) / norms[0])


def _report(calibration: Calibration, p1: np.ndarray, p2: np.ndarray, seconds: float,
            notes: list[str]) -> CalibrationReport:
    c1, c2 = calibration.cameras
    K = c1.K
    x1 = ((p1 - K[:2, 2]) / K[0, 0])[None]
    x2 = ((p2 - K[:2, 2]) / K[0, 0])[None]
    X = triangulate_two(x1, x2, c2.R[None], c2.tvec[None])[0]
    reports = []
    for cam, p in ((c1, p1), (c2, p2)):
        errors = np.linalg.norm(cam.project(X) - p, axis=1)
        reports.append(camera_report(cam.name, cam.size, p, errors, len(p), 0))
    errors = np.concatenate([r.errors for r in reports])
    return CalibrationReport("differential evolution", reports,
                             float(np.sqrt(np.mean(errors**2))), seconds, notes=notes)


class DECalibrator(Calibrator):
    """:func:`calibrate_two_cameras` behind the :class:`Calibrator` interface.

    ``observations`` must be ``(2, N, 2)``; the points seen by both cameras are used.
    The last report is kept in :attr:`report`.
    """

    def __init__(self, parameters: DEParameters | None = None,
                 callback: Progress | None = None) -> None:
        self.parameters = parameters or DEParameters()
        self.callback = callback
        self.report: CalibrationReport | None = None

    def calibrate(self, observations: np.ndarray, names: list[str],
                  sizes: list[tuple[int, int]]) -> Calibration:
        observations = np.asarray(observations, dtype=np.float64)
        if observations.ndim != 3 or observations.shape[0] != 2 or observations.shape[2] != 2:
            raise ValueError(f"observations must be (2, N, 2), got {observations.shape}")
        both = np.isfinite(observations).all(axis=(0, 2))
        calibration, self.report = calibrate_two_cameras(
            observations[0, both], observations[1, both], (sizes[0], sizes[1]),
            (names[0], names[1]), self.parameters, self.callback)
        return calibration


def rotation_between_deg(calibration: Calibration) -> float:
    """The angle (degrees) between the two cameras' orientations."""
    R = calibration.cameras[1].R @ calibration.cameras[0].R.T
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(R)[0])))
