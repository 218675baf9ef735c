"""Each camera's intrinsics from views of a chessboard (``cv2.calibrateCamera``).

The original program had such a helper for generic cameras. The result is a
calibration file whose cameras carry focal lengths, principal points and
distortion but no poses, to give to the wand calibration as
``--intrinsics`` (held fixed there).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

import cv2
import numpy as np

from openmocap.calibration.camera import Calibration, CameraModel
from openmocap.calibration.report import CalibrationReport, camera_report
from openmocap.errors import InputError

MIN_VIEWS = 5


def parse_board(text: str) -> tuple[int, int]:
    """``"9x6"`` -> (9, 6) inner corners (columns, rows)."""
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError("--board", f"must be COLSxROWS inner corners like 9x6, got {text!r}"
                         ) from None
    if cols < 3 or rows < 3:
        raise InputError("--board", f"needs at least 3x3 inner corners, got {text!r}")
    return cols, rows


def board_points(board: tuple[int, int], square: float) -> np.ndarray:
    """(cols * rows, 3) float32 corner positions on the board plane (z = 0), mm."""
    cols, rows = board
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2).astype(np.float32) * square
    return np.column_stack([grid, np.zeros(len(grid), np.float32)])


def find_corners(image: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
    """(cols * rows, 2) float32 sub-pixel corners of the board in a uint8 image, or None."""
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(image, board, flags=flags)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
    corners = cv2.cornerSubPix(image, corners, (5, 5), (-1, -1), criteria)
    return corners.reshape(-1, 2)


def calibrate_chessboard(
    frames: dict[str, Iterable[np.ndarray]],
    board: tuple[int, int],
    square: float,
    *,
    stride: int = 1,
    max_views: int = 40,
    progress: Callable[[], None] | None = None,
) -> tuple[Calibration, CalibrationReport]:
    """Calibrate each camera's intrinsics from its chessboard images.

    Parameters
    ----------
    frames : camera name -> its uint8 images.
    board : inner corners (columns, rows); ``square`` the square size, mm.
    stride : look at every ``stride``-th image.
    max_views : at most this many board views (spread evenly) per camera.
    progress : called after each camera.

    Raises :class:`InputError` naming a camera with fewer than 5 board views.
    """
    if not square > 0:
        raise InputError("--square", f"must be positive, got {square}")
    start = time.perf_counter()
    cameras, reports = [], []
    obj = board_points(board, square)
    for name, images in frames.items():
        views, size = [], None
        for i, image in enumerate(images):
            size = (image.shape[1], image.shape[0])
            if i % stride == 0 and (corners := find_corners(image, board)) is not None:
                views.append(corners)
        if len(views) < MIN_VIEWS:
            raise InputError(f"camera {name}", f"shows the {board[0]}x{board[1]} chessboard in "
                             f"{len(views)} images, at least {MIN_VIEWS} are needed")
        pick = np.round(np.linspace(0, len(views) - 1, min(max_views, len(views)))).astype(int)
        views = [views[k] for k in pick]
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
            [obj] * len(views), [v.astype(np.float32) for v in views], size, None, None,
            flags=cv2.CALIB_FIX_K3)
        errors = np.concatenate([
            np.linalg.norm(cv2.projectPoints(obj, r, t, K, dist)[0].reshape(-1, 2) - v, axis=1)
            for v, r, t in zip(views, rvecs, tvecs, strict=True)])
        cameras.append(CameraModel(name, size, K, dist.ravel()[:5]))
        reports.append(camera_report(name, size, np.concatenate(views), errors, len(views), 0))
        if progress is not None:
            progress()
    calibration = Calibration(cameras, "mm", {"method": "chessboard", "poses": "none"})
    errors = np.concatenate([r.errors for r in reports])
    report = CalibrationReport("chessboard", reports, float(np.sqrt(np.mean(errors**2))),
                               time.perf_counter() - start,
                               notes=["intrinsics only (no poses): give this file to "
                                      "'calibrate --intrinsics'"])
    return calibration, report
