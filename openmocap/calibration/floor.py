"""The floor and the origin: placing a calibrated rig's world frame on an L-frame (SPEC section 6).

The L-frame has three markers lying on the floor: the corner marker is the
origin, the one ``long_arm`` (400 mm) from it gives +X, the one
``short_arm`` (200 mm) away gives +Y, and +Z points up, away from the floor
(towards the cameras). The markers' centres sit one marker radius above the
floor, so the origin is the point of the floor under the corner marker.

The markers are found without labels: each camera's frames are averaged (the
frame lies still), the blobs of the mean image are located without threshold
bias (:func:`static_blobs`), and they are matched across cameras by
triangulating every pair of blobs of every camera pair and keeping the points
that reproject onto a blob in the most cameras.

Without an L-frame, :func:`level_frame` gives a usable default: +Z opposite
the cameras' mean image "down" direction (cameras are usually mounted with
their horizon about level) and the origin at the centre of a given point
cloud (the wand's volume).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from itertools import combinations, permutations

import numpy as np

from openmocap.calibration.camera import Calibration, CameraModel
from openmocap.calibration.wand import pad_pois
from openmocap.errors import InputError
from openmocap.reconstruction.rigid import rigid_fit
from openmocap.reconstruction.triangulation import (
    CameraArrays,
    project_points,
    triangulate,
    undistort_points,
)
from openmocap.settings import DetectionSettings

LONG_ARM, SHORT_ARM = 400.0, 200.0
"""The L-frame's arms, mm: corner to the +X marker and corner to the +Y marker."""


@dataclass
class Floor:
    """An L-frame found in a calibrated rig's world.

    Attributes
    ----------
    markers : (3, 3) float64
        Corner, +X and +Y marker centres in the calibration's world before
        the change, its units.
    axes : (3, 3) float64
        Rows: the new X, Y, Z axes in the old world coordinates.
    origin : (3,) float64
        The new origin in the old world coordinates (on the floor under the corner).
    arms : (long, short, angle)
        Measured arm lengths (units) and the angle between them (degrees).
    """

    markers: np.ndarray
    axes: np.ndarray
    origin: np.ndarray
    arms: tuple[float, float, float]

    def to_floor(self, points: np.ndarray) -> np.ndarray:
        """Old world points ``(n, 3)`` -> floor coordinates ``(n, 3)``."""
        return (np.asarray(points, dtype=np.float64) - self.origin) @ self.axes.T

    def describe(self) -> str:
        long, short, angle = self.arms
        return (f"floor: L-frame arms {long:.1f} and {short:.1f} mm at {angle:.2f} degrees; "
                "origin under the corner marker, +X to the 400 mm marker, +Z up")


def transform(calibration: Calibration, axes: np.ndarray, origin: np.ndarray) -> Calibration:
    """The same rig in new world coordinates ``X' = axes @ (X - origin)``.

    ``axes`` (3, 3) is a rotation whose rows are the new axes in old
    coordinates, ``origin`` (3,) the new origin in old coordinates.
    """
    import cv2

    axes = np.asarray(axes, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    cameras = []
    for cam in calibration.cameras:
        R = cam.R @ axes.T
        t = cam.R @ origin + cam.tvec
        cameras.append(CameraModel(cam.name, cam.size, cam.K.copy(), cam.dist.copy(),
                                   cv2.Rodrigues(R)[0].ravel(), t, dict(cam.extra)))
    return Calibration(cameras, calibration.units, dict(calibration.metadata))


def mean_image(frames: Iterable[np.ndarray]) -> np.ndarray:
    """(h, w) float64 mean of a still camera's uint8 frames (the sensor noise averages out)."""
    total, n = None, 0
    for image in frames:
        total = image.astype(np.float64) if total is None else total + image
        n += 1
    if total is None:
        raise ValueError("no frames to average")
    return total / n


def static_blobs(mean: np.ndarray, settings: DetectionSettings | None = None,
                 halo_px: float = 3.0) -> np.ndarray:
    """Centres ``(k, 2)`` px of the blobs of a mean image, without threshold bias.

    Blobs are found with the detector's threshold and area limits on the
    rounded mean image; each centre is then the centroid of ``mean`` minus
    the local background (the median of a window's border) over a square
    window reaching ``halo_px`` past the blob's radius. With no threshold
    cutting the blob's rim, the centroid of a still marker does not lock to
    the pixel grid (a thresholded centroid errs by up to ~0.1 px for a 3 px
    marker, the same way in every frame, so averaging frames cannot remove it).
    """
    from openmocap.tracking.threshold import detect_blobs

    settings = settings or DetectionSettings()
    h, w = mean.shape
    low, high = settings.area_limits(w, h)
    image = np.clip(np.rint(mean), 0, 255).astype(np.uint8)
    pois = detect_blobs(image, settings.threshold, low, high, "weighted")
    if len(pois) == 0:
        return np.empty((0, 2))
    half = np.ceil(np.sqrt(pois.area / np.pi) + halo_px).astype(int)  # (k,)
    size = int(half.max())
    off = np.arange(-size, size + 1)
    cx, cy = np.round(pois.xy[:, 0]).astype(int), np.round(pois.xy[:, 1]).astype(int)
    X = np.clip(cx[:, None] + off[None, :], 0, w - 1)  # (k, W)
    Y = np.clip(cy[:, None] + off[None, :], 0, h - 1)
    window = mean[Y[:, :, None], X[:, None, :]]  # (k, W, W) rows y, columns x
    reach = np.maximum(np.abs(off)[:, None], np.abs(off)[None, :])  # (W, W) square rings
    mask = reach[None] <= half[:, None, None]
    if len(pois) > 1:  # a pixel nearer another blob's edge belongs to that blob's window
        radius = np.sqrt(pois.area / np.pi)
        dx = X[:, None, :, None] - pois.xy[None, None, None, :, 0]  # (k, 1, W, k)
        dy = Y[:, :, None, None] - pois.xy[None, None, None, :, 1]  # (k, W, 1, k)
        edge = np.sqrt(dx**2 + dy**2) - radius  # (k, W, W, k)
        mask &= np.argmin(edge, axis=3) == np.arange(len(pois))[:, None, None]
    ring = mask & (reach[None] == half[:, None, None])  # the window's border: background
    has_ring = ring.any(axis=(1, 2))
    background = np.full(len(pois), float(np.median(mean)))
    background[has_ring] = np.nanmedian(np.where(ring, window, np.nan)[has_ring], axis=(1, 2))
    weight = np.where(mask, window - background[:, None, None], 0.0)
    total = weight.sum(axis=(1, 2))
    x = (weight * X[:, None, :]).sum(axis=(1, 2)) / total
    y = (weight * Y[:, :, None]).sum(axis=(1, 2)) / total
    centres = np.column_stack([x, y])
    return centres[np.isfinite(centres).all(axis=1) & (total > 0)]


def match_static_points(calibration: Calibration, pois: Sequence[np.ndarray],
                        tolerance_px: float = 2.0, min_cameras: int | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """3D points behind the POIs of several cameras, without labels.

    Parameters
    ----------
    calibration : the rig, C cameras.
    pois : C arrays ``(n_c, 2)`` px, each camera's POIs (of one instant or averaged).
    tolerance_px : a point explains a POI that lies this close to its projection.
    min_cameras : a point must explain a POI in this many cameras (default:
        3, or 2 for a 2-camera rig).

    Returns
    -------
    points : (k, 3) float64, world, calibration units.
    cameras : (k, C) bool, the cameras whose POI each point explains.
    """
    rig = CameraArrays.of(calibration)
    C = len(calibration)
    need = min_cameras or (2 if C == 2 else 3)
    padded = pad_pois(list(pois))  # (C, P, 2)
    if padded.shape[1] == 0:
        return np.empty((0, 3)), np.zeros((0, C), bool)
    normal = undistort_points(rig, padded)
    candidates = []
    for i, j in combinations(range(C), 2):
        a, b = np.meshgrid(np.arange(padded.shape[1]), np.arange(padded.shape[1]), indexing="ij")
        a, b = a.ravel(), b.ravel()
        obs = np.full((C, len(a), 2), np.nan)
        obs[i], obs[j] = normal[i, a], normal[j, b]
        candidates.append(triangulate(obs, rig.extrinsics))
    points = np.concatenate(candidates)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) == 0:
        return np.empty((0, 3)), np.zeros((0, C), bool)
    explained, error = _explained(rig, points, padded, tolerance_px)
    support = explained.sum(axis=1)
    order = np.lexsort((error, -support))
    chosen: list[int] = []
    for k in order:
        if support[k] < need:
            break
        # Each POI belongs to one point: skip candidates that reuse a chosen point's POIs.
        if any((_nearest_poi(rig, points[k], padded) == _nearest_poi(rig, points[c], padded))
               [explained[k] & explained[c]].any() for c in chosen):
            continue
        chosen.append(int(k))
    if not chosen:
        return np.empty((0, 3)), np.zeros((0, C), bool)
    refined, used = [], []
    for k in chosen:  # triangulate again from every POI the point explains
        idx = _nearest_poi(rig, points[k], padded)
        obs = np.full((C, 1, 2), np.nan)
        cams = np.flatnonzero(explained[k])
        obs[cams, 0] = normal[cams, idx[cams]]
        refined.append(triangulate(obs, rig.extrinsics)[0])
        used.append(explained[k])
    return np.array(refined), np.array(used)


def _explained(rig: CameraArrays, points: np.ndarray, padded: np.ndarray, tolerance: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """(k, C) bool: POI within ``tolerance`` of each point's projection; (k,) RMS distance."""
    proj = project_points(rig, points)  # (C, k, 2)
    d = np.linalg.norm(proj[:, :, None, :] - padded[:, None, :, :], axis=3)  # (C, k, P)
    d = np.where(np.isfinite(d), d, np.inf).min(axis=2).T  # (k, C)
    depth = np.einsum("cj,kj->kc", rig.R[:, 2], points) + rig.t[:, 2]
    explained = (d <= tolerance) & (depth > 0)
    error = np.sqrt(np.where(explained, d**2, 0).sum(axis=1) / np.maximum(explained.sum(1), 1))
    return explained, error


def _nearest_poi(rig: CameraArrays, point: np.ndarray, padded: np.ndarray) -> np.ndarray:
    proj = project_points(rig, point[None])[:, 0]  # (C, 2)
    d = np.linalg.norm(padded - proj[:, None, :], axis=2)
    return np.argmin(np.where(np.isfinite(d), d, np.inf), axis=1)


def find_lframe(points: np.ndarray, where: str, *, long_arm: float = LONG_ARM,
                short_arm: float = SHORT_ARM, tolerance: float = 0.025,
                angle_tolerance: float = 2.0) -> tuple[np.ndarray, tuple[float, float, float]]:
    """The corner, +X and +Y markers among ``points`` (k, 3).

    Every ordered choice of three points is scored by how far its arms are
    from ``long_arm`` and ``short_arm`` (relative) and its angle from 90
    degrees. Raises :class:`InputError` when fewer than three points were
    found or no three form the L within ``tolerance`` (relative) and
    ``angle_tolerance`` (degrees).

    Returns the (3, 3) markers (corner, +X, +Y) and the measured arms
    ``(long, short, angle in degrees)``.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) < 3:
        raise InputError(where, f"found {len(points)} floor marker(s) seen by enough cameras; "
                         "the L-frame has 3")
    best, best_score, best_arms = None, np.inf, (0.0, 0.0, 0.0)
    for c, x, y in permutations(range(len(points)), 3):
        ax, ay = points[x] - points[c], points[y] - points[c]
        long, short = float(np.linalg.norm(ax)), float(np.linalg.norm(ay))
        angle = float(np.degrees(np.arccos(np.clip(ax @ ay / (long * short), -1, 1))))
        score = (abs(long / long_arm - 1) / tolerance + abs(short / short_arm - 1) / tolerance
                 + abs(angle - 90) / angle_tolerance)
        if score < best_score:
            best, best_score, best_arms = (c, x, y), score, (long, short, angle)
    long, short, angle = best_arms
    ok = (abs(long / long_arm - 1) <= tolerance and abs(short / short_arm - 1) <= tolerance
          and abs(angle - 90) <= angle_tolerance)
    if not ok:
        raise InputError(
            where,
            f"the floor markers are not the L-frame: the closest three have arms of "
            f"{long:.1f} and {short:.1f} mm at {angle:.1f} degrees, expected {long_arm:g} and "
            f"{short_arm:g} mm at 90 (a wrong --wand-length scales every length)",
        )
    return points[list(best)], best_arms


def floor_from_markers(markers: np.ndarray, arms: tuple[float, float, float],
                       calibration: Calibration, where: str, marker_radius: float = 7.0, *,
                       long_arm: float = LONG_ARM, short_arm: float = SHORT_ARM) -> Floor:
    """The floor frame of the L-frame ``markers`` (corner, +X, +Y), checked against the rig:
    the cameras must be on the +Z side.

    The frame is the rigid fit (Kabsch) of the ideal L, whose marker centres are
    ``(0, 0, r)``, ``(long_arm, 0, r)`` and ``(0, short_arm, r)`` in floor
    coordinates, to the measured centres: each marker's error counts alike,
    rather than the short arm alone setting the tilt about +X.
    """
    corner, mx, my = markers
    up = np.cross(mx - corner, my - corner)
    centres = np.array([c.center for c in calibration.cameras])
    if np.median((centres - corner) @ up) < 0:
        raise InputError(where, "the L-frame is mirrored: with +X towards the 400 mm marker and "
                         "+Z up towards the cameras, the 200 mm marker lies on -Y (is the frame "
                         "upside down?)")
    model = np.array([[0.0, 0.0, marker_radius], [long_arm, 0.0, marker_radius],
                      [0.0, short_arm, marker_radius]])
    R, origin, _ = rigid_fit(model, markers)  # floor -> world
    return Floor(markers, R.T, origin, arms)


def locate_floor(calibration: Calibration, blobs: Sequence[np.ndarray], where: str, *,
                 long_arm: float = LONG_ARM, short_arm: float = SHORT_ARM,
                 marker_diameter: float = 14.0) -> Floor:
    """Find the L-frame among a floor take's still blobs (``blobs[c]`` (n, 2) px, cameras in
    the calibration's order, see :func:`static_blobs`) and return its floor frame."""
    if len(blobs) != len(calibration):
        raise ValueError(f"blobs has {len(blobs)} cameras, the calibration {len(calibration)}")
    points, _ = match_static_points(calibration, blobs)
    markers, arms = find_lframe(points, where, long_arm=long_arm, short_arm=short_arm)
    return floor_from_markers(markers, arms, calibration, where, marker_diameter / 2.0,
                              long_arm=long_arm, short_arm=short_arm)


def level_frame(calibration: Calibration, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A default world frame: (axes, origin) for :func:`transform`.

    +Z is opposite the cameras' mean image-down direction, +X the first
    camera's image-right direction levelled, and the origin the mean of
    ``points`` (n, 3) (NaN rows ignored).
    """
    down = np.mean([c.R[1] for c in calibration.cameras], axis=0)
    z = -down / np.linalg.norm(down)
    x = calibration.cameras[0].R[0]
    x = x - (x @ z) * z
    x /= np.linalg.norm(x)
    axes = np.stack([x, np.cross(z, x), z])
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    origin = points.mean(axis=0) if len(points) else np.zeros(3)
    return axes, origin
