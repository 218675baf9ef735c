"""A synthetic rig of V100-like cameras placed around a motion."""

from __future__ import annotations

import cv2
import numpy as np

from openmocap.calibration.camera import Calibration, CameraModel

V100_SIZE = (640, 480)
V100_FOCAL_PX = 769.0
"""4.615 mm lens on a 3.84 mm wide, 640 px imager."""


def look_at(center: np.ndarray, target: np.ndarray, roll_deg: float = 0.0) -> tuple[
    np.ndarray, np.ndarray
]:
    """(rvec, tvec), world -> camera, of a camera at ``center`` (mm) looking at ``target``.

    Image x points right and y down with world Z up (the horizon is level for
    ``roll_deg = 0``).
    """
    center = np.asarray(center, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - center
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-9:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.vstack([right, down, forward])
    roll = np.radians(roll_deg)
    c, s = np.cos(roll), np.sin(roll)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
    rvec = cv2.Rodrigues(R)[0].ravel()
    return rvec, -R @ center


def make_rig(
    n_cameras: int,
    markers_xyz: np.ndarray,
    seed: int = 0,
    *,
    height: float = 2300.0,
    margin_px: float = 16.0,
    marker_diameter: float = 14.0,
    size: tuple[int, int] = V100_SIZE,
    focal: float = V100_FOCAL_PX,
) -> Calibration:
    """Cameras in a ring around a motion, each seeing every marker of every frame.

    Parameters
    ----------
    n_cameras : int, at least 1
    markers_xyz : (F, M, 3) float64, mm, Z up; NaN samples are ignored.
    seed : int
        Seeds the small per-camera variations (focal length within 1 %,
        principal point within 4 px of the centre, k1 in [-0.1, -0.05], k2 in
        [0, 0.02], azimuth within 10 degrees of even spacing, height within
        100 mm of ``height``, roll within 1.5 degrees, aim within 50 mm of the
        motion's centre).
    height : camera height, mm.
    margin_px : every marker's image stays this far (plus its own radius)
        inside the image.

    Returns
    -------
    Calibration
        Cameras ``cam0`` ... ``cam{n-1}`` in mm. Each camera sits as close to
        the motion as its field of view allows.
    """
    if n_cameras < 1:
        raise ValueError(f"n_cameras must be at least 1, got {n_cameras}")
    points = np.asarray(markers_xyz, dtype=np.float64)
    if points.shape[-1:] != (3,):
        raise ValueError(f"markers_xyz must be (F, M, 3), got {points.shape}")
    points = points.reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) == 0:
        raise ValueError("markers_xyz has no finite sample to place the cameras around")
    rng = np.random.default_rng(seed)
    low, high = points.min(axis=0), points.max(axis=0)
    centre = (low + high) / 2.0
    start = rng.uniform(0.0, 2.0 * np.pi)
    w, h = size
    cameras = []
    for i in range(n_cameras):
        f = focal * (1.0 + rng.uniform(-0.01, 0.01))
        K = np.array([[f, 0.0, (w - 1) / 2 + rng.uniform(-4, 4)],
                      [0.0, f, (h - 1) / 2 + rng.uniform(-4, 4)],
                      [0.0, 0.0, 1.0]])
        dist = np.array([rng.uniform(-0.1, -0.05), rng.uniform(0.0, 0.02), 0.0, 0.0, 0.0])
        azimuth = start + 2.0 * np.pi * i / n_cameras + np.radians(rng.uniform(-10, 10))
        cam_height = height + rng.uniform(-100, 100)
        target = centre + rng.uniform(-50, 50, size=3)
        roll = rng.uniform(-1.5, 1.5)
        direction = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
        camera = CameraModel(f"cam{i}", size, K, dist)
        pose = (direction, cam_height, target, roll)

        near, far = 0.0, 1000.0
        while not _sees_all(_place(camera, far, *pose), points, margin_px, marker_diameter):
            near, far = far, far * 1.5
            if far > 1e6:
                raise ValueError("the motion is too large for the cameras to see it whole")
        for _ in range(30):
            mid = (near + far) / 2
            if _sees_all(_place(camera, mid, *pose), points, margin_px, marker_diameter):
                far = mid
            else:
                near = mid
        _place(camera, far, *pose)
        cameras.append(camera)
    return Calibration(cameras, "mm", {})


def _place(camera: CameraModel, distance: float, direction: np.ndarray, height: float,
           target: np.ndarray, roll: float) -> CameraModel:
    """Put ``camera`` ``distance`` mm from ``target`` horizontally along ``direction``."""
    center = target + distance * direction
    center[2] = height
    camera.rvec, camera.tvec = look_at(center, target, roll)
    return camera


def _sees_all(camera: CameraModel, points: np.ndarray, margin_px: float, diameter: float) -> bool:
    depth = camera.depth(points)
    if np.any(depth < 300.0):
        return False
    cam = points @ camera.R.T + camera.tvec
    normalised = cam[:, :2] / cam[:, 2:3]
    # Beyond about the image corner the distortion polynomial folds back; refuse those points.
    w, h = camera.size
    corner = np.hypot(w / 2, h / 2) / camera.K[0, 0]
    if np.any(np.hypot(normalised[:, 0], normalised[:, 1]) > 1.2 * corner):
        return False
    pixels = camera.distort_normalized(normalised)
    radius = camera.K[0, 0] * diameter / 2.0 / depth
    x, y = pixels[:, 0], pixels[:, 1]
    inset = margin_px + radius
    return bool(np.all((x >= inset - 0.5) & (x <= w - 0.5 - inset)
                       & (y >= inset - 0.5) & (y <= h - 0.5 - inset)))
