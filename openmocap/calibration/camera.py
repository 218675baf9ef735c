"""The pinhole camera with OpenCV's distortion model, and a rig of them.

A world point X (calibration units, mm by default) maps to camera coordinates
``R @ X + t``, then through the intrinsic matrix ``K`` and the distortion
coefficients ``(k1, k2, p1, p2, k3)`` exactly as ``cv2.projectPoints`` does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np


@dataclass
class CameraModel:
    """One calibrated camera.

    Attributes
    ----------
    name : str
        The take's camera name (``"cam0"``).
    size : (width, height) in pixels.
    K : (3, 3) float64 intrinsic matrix, pixels.
    dist : (5,) float64 distortion, OpenCV order ``k1 k2 p1 p2 k3``.
    rvec : (3,) float64 Rodrigues rotation, world -> camera.
    tvec : (3,) float64 translation, world -> camera, calibration units.
    extra : dict
        Keys of the calibration file this program does not use, kept on save.
    """

    name: str
    size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    rvec: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tvec: np.ndarray = field(default_factory=lambda: np.zeros(3))
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.size = (int(self.size[0]), int(self.size[1]))
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        dist = np.zeros(5)
        given = np.asarray(self.dist, dtype=np.float64).ravel()[:5]
        dist[: len(given)] = given
        self.dist = dist
        self.rvec = np.asarray(self.rvec, dtype=np.float64).reshape(3)
        self.tvec = np.asarray(self.tvec, dtype=np.float64).reshape(3)

    @property
    def R(self) -> np.ndarray:
        """(3, 3) rotation, world -> camera."""
        return cv2.Rodrigues(self.rvec)[0]

    @property
    def center(self) -> np.ndarray:
        """(3,) the camera centre in world coordinates."""
        return -self.R.T @ self.tvec

    @property
    def extrinsic(self) -> np.ndarray:
        """(3, 4) ``[R | t]``: world -> camera, the projection matrix of normalised coordinates."""
        return np.hstack([self.R, self.tvec[:, None]])

    @property
    def projection_matrix(self) -> np.ndarray:
        """(3, 4) ``K [R | t]`` for undistorted pixel coordinates."""
        return self.K @ self.extrinsic

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points ``(n, 3)`` -> distorted pixel coordinates ``(n, 2)``.

        Points behind the camera come out too (as OpenCV does); use
        :meth:`depth` to tell them apart.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        cam = points @ self.R.T + self.tvec
        xy = cam[:, :2] / cam[:, 2:3]
        return self.distort_normalized(xy)

    def depth(self, points: np.ndarray) -> np.ndarray:
        """(n,) distance of each world point along the optical axis (negative behind)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return points @ self.R[2] + self.tvec[2]

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Ideal normalised coordinates ``(n, 2)`` -> distorted pixels ``(n, 2)``."""
        k1, k2, p1, p2, k3 = self.dist
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        K = self.K
        return np.column_stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]])

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Distorted pixels ``(n, 2)`` -> ideal normalised coordinates ``(n, 2)``.

        Normalised coordinates are ``(X/Z, Y/Z)`` in the camera frame; multiply
        by ``K`` for undistorted pixels.
        """
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if len(pixels) == 0:
            return np.empty((0, 2))
        if not self.dist.any():
            K = self.K
            p = pixels[:, 0]
            y = (p[:, 1] - K[1, 2]) / K[1, 1]
            x = (p[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
            return np.column_stack([x, y])
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4
            out = cv2.undistortPointsIter(pixels, self.K, self.dist, None, None, criteria)
        else:  # OpenCV 5 folds the criteria into undistortPoints
            out = cv2.undistortPoints(pixels, self.K, self.dist, None, None, None, criteria)
        return out.reshape(-1, 2)

    def in_image(self, pixels: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(n,) bool: which pixel positions fall inside the image (minus ``margin``)."""
        w, h = self.size
        x, y = pixels[:, 0], pixels[:, 1]
        return (x >= margin - 0.5) & (x <= w - 0.5 - margin) & (y >= margin - 0.5) & (
            y <= h - 0.5 - margin
        )


@dataclass
class Calibration:
    """A rig: cameras in order, plus the file's metadata (``units`` first)."""

    cameras: list[CameraModel]
    units: str = "mm"
    metadata: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.cameras)

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def camera(self, name: str) -> CameraModel:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(name)

    def subset(self, names: list[str]) -> Calibration:
        """The cameras named, in that order."""
        return Calibration([self.camera(n) for n in names], self.units, dict(self.metadata))
