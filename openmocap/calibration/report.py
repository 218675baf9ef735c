"""Feedback while and after calibrating: progress, cancelling, and the quality report.

Long calibration steps take ``progress(fraction: float) -> bool``: it is
called with the fraction done (0 to 1) now and then, and returning True
cancels the work, which then raises :class:`Cancelled`. A command line shows
a bar from it, a GUI a dialog with a Cancel button.

:class:`CalibrationReport` says how good a calibration is and where more
observations are needed: per camera the RMS reprojection error, the samples
used and how much of the image they cover (the advice fits the method: wave
the wand, label markers, show the board). :meth:`CalibrationReport.text` is
what the command line prints; :meth:`CalibrationReport.figure` draws it (with
OpenCV, one panel per camera: the image area, the samples, the empty grid cells).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from openmocap.output.atomic import write_atomic
from openmocap.reconstruction.rigid import rigid_fit

Progress = Callable[[float], bool]
"""``progress(fraction_done) -> cancel``."""

COVERAGE_GRID = (8, 6)
"""Cells across and down the image counted for coverage."""


COVERAGE_ADVICE = {
    "wand": "wave more",
    "differential evolution": "label markers",
    "chessboard": "show the board",
}
"""What to do about thin coverage, by method (no wand without a wand)."""


class Cancelled(Exception):
    """The progress callback asked to stop."""


def report_progress(progress: Progress | None, fraction: float) -> None:
    """Call ``progress`` (if any) and raise :class:`Cancelled` when it returns True."""
    if progress is not None and progress(float(min(max(fraction, 0.0), 1.0))):
        raise Cancelled("calibration cancelled")


@dataclass
class CameraReport:
    """How well one camera is calibrated.

    Attributes
    ----------
    name : camera name.
    size : (width, height) px.
    samples : observations used (wand frames, or labelled points).
    rejected : observations dropped as outliers.
    rms_px : RMS reprojection error over the used observations, px.
    coverage : fraction of the :data:`COVERAGE_GRID` cells that hold a used observation.
    points : (n, 2) float64 the used observations, px (for the figure).
    errors : (n,) float64 their reprojection errors, px.
    """

    name: str
    size: tuple[int, int]
    samples: int
    rejected: int
    rms_px: float
    coverage: float
    points: np.ndarray = field(repr=False, default_factory=lambda: np.empty((0, 2)))
    errors: np.ndarray = field(repr=False, default_factory=lambda: np.empty(0))


@dataclass
class CalibrationReport:
    """A calibration's quality, per camera and overall.

    ``wand_mean_mm`` and ``wand_std_mm`` are the lengths of the wand samples
    triangulated with the result (None for a method without a wand);
    ``notes`` are lines worth telling the user (the floor, warnings);
    ``focal_std_px`` the standard deviation of an estimated shared focal length, px
    (differential evolution), None when not estimated.
    """

    method: str
    cameras: list[CameraReport]
    rms_px: float
    seconds: float
    wand_mean_mm: float | None = None
    wand_std_mm: float | None = None
    notes: list[str] = field(default_factory=list)
    focal_std_px: float | None = None

    def text(self) -> str:
        """A table for the terminal."""
        lines = [f"calibration ({self.method}): RMS reprojection error {self.rms_px:.3f} px, "
                 f"{self.seconds:.1f} s"]
        lines.append(f"  {'camera':<12}{'samples':>9}{'rejected':>10}{'RMS px':>9}"
                     f"{'coverage':>10}")
        for cam in self.cameras:
            lines.append(f"  {cam.name:<12}{cam.samples:>9}{cam.rejected:>10}"
                         f"{cam.rms_px:>9.3f}{100 * cam.coverage:>9.0f}%")
        if self.wand_mean_mm is not None:
            lines.append(f"  wand length {self.wand_mean_mm:.2f} mm, std {self.wand_std_mm:.3f} mm")
        thin = [c.name for c in self.cameras if c.coverage < 0.5]
        if thin:
            lines.append(f"  {COVERAGE_ADVICE.get(self.method, 'cover more of the image')} "
                         f"where the figure's cells are empty: {', '.join(thin)} cover less "
                         "than half the image")
        lines.extend(f"  {note}" for note in self.notes)
        return "\n".join(lines)

    def figure(self, panel_width: int = 320, columns: int = 3) -> np.ndarray:
        """(h, w, 3) uint8 BGR: one panel per camera, samples coloured by error."""
        panels = [_panel(cam, panel_width) for cam in self.cameras]
        if not panels:
            return np.zeros((40, panel_width, 3), np.uint8)
        columns = max(1, min(columns, len(panels)))
        ph = max(p.shape[0] for p in panels)
        rows = -(-len(panels) // columns)
        header = 34
        out = np.full((header + rows * ph, columns * panel_width, 3), 32, np.uint8)
        title = f"{self.method}: RMS {self.rms_px:.3f} px"
        if self.wand_std_mm is not None:
            title += f", wand {self.wand_mean_mm:.2f} +/- {self.wand_std_mm:.3f} mm"
        cv2.putText(out, title, (8, 23), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1,
                    cv2.LINE_AA)
        for i, panel in enumerate(panels):
            r, c = divmod(i, columns)
            y, x = header + r * ph, c * panel_width
            out[y : y + panel.shape[0], x : x + panel.shape[1]] = panel
        return out

    def save_figure(self, path: str | Path) -> None:
        """Write :meth:`figure` as a PNG, atomically."""
        ok, data = cv2.imencode(".png", self.figure())
        if not ok:
            raise OSError(f"{path}: could not encode the report figure")
        write_atomic(Path(path), data.tobytes())


def coverage(points: np.ndarray, size: tuple[int, int], grid: tuple[int, int] = COVERAGE_GRID
             ) -> tuple[float, np.ndarray]:
    """Fraction of grid cells holding at least one of ``points`` (n, 2) px, and the
    ``(rows, cols)`` bool occupancy."""
    w, h = size
    cols, rows = grid
    occupied = np.zeros((rows, cols), bool)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points):
        c = np.clip(((points[:, 0] + 0.5) / w * cols).astype(int), 0, cols - 1)
        r = np.clip(((points[:, 1] + 0.5) / h * rows).astype(int), 0, rows - 1)
        occupied[r, c] = True
    return float(occupied.mean()), occupied


def camera_report(name: str, size: tuple[int, int], points: np.ndarray, errors: np.ndarray,
                  samples: int, rejected: int) -> CameraReport:
    """A :class:`CameraReport` from the used observations ``points`` (n, 2) px and their
    reprojection errors ``errors`` (n,) px."""
    errors = np.asarray(errors, dtype=np.float64).reshape(-1)
    rms = float(np.sqrt(np.mean(errors**2))) if len(errors) else float("nan")
    return CameraReport(name, size, int(samples), int(rejected), rms,
                        coverage(points, size)[0], np.asarray(points).reshape(-1, 2), errors)


def _panel(cam: CameraReport, width: int) -> np.ndarray:
    w, h = cam.size
    scale = width / w
    ih = int(round(h * scale))
    top = 22
    panel = np.full((top + ih + 4, width, 3), 32, np.uint8)
    image = panel[top : top + ih]
    _, occupied = coverage(cam.points, cam.size)
    rows, cols = occupied.shape
    for r in range(rows):
        for c in range(cols):
            x0, x1 = int(c * width / cols), int((c + 1) * width / cols) - 1
            y0, y1 = int(r * ih / rows), int((r + 1) * ih / rows) - 1
            colour = (40, 70, 40) if occupied[r, c] else (20, 20, 90)
            cv2.rectangle(image, (x0, y0), (x1, y1), colour, -1)
            cv2.rectangle(image, (x0, y0), (x1, y1), (60, 60, 60), 1)
    if len(cam.points):
        step = max(1, len(cam.points) // 4000)
        pts = np.round(cam.points[::step] * scale).astype(np.int32)
        err = cam.errors[::step] if len(cam.errors) == len(cam.points) else np.zeros(len(pts))
        # Green below the camera's RMS, through yellow, red at three times it.
        level = np.clip(err / max(3 * cam.rms_px, 1e-9), 0, 1)
        colours = np.stack([np.zeros_like(level), 255 * np.minimum(1, 2 - 2 * level),
                            255 * np.minimum(1, 2 * level)], axis=1).astype(np.uint8)
        for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):  # 2 x 2 px dots
            x = np.clip(pts[:, 0] + dx, 0, width - 1)
            y = np.clip(pts[:, 1] + dy, 0, ih - 1)
            image[y, x] = colours
    label = (f"{cam.name}: {cam.rms_px:.3f} px, {cam.samples} samples, "
             f"{100 * cam.coverage:.0f}% covered")
    cv2.putText(panel, label, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (230, 230, 230), 1,
                cv2.LINE_AA)
    return panel


@dataclass
class TruthComparison:
    """How far a calibration is from the true one (for synthetic rigs and benchmarks).

    ``centre_mm`` (C,) camera centre distances, ``orientation_deg`` (C,) rotation
    angles between the camera orientations, ``focal_px`` (C,) focal length
    differences, after mapping the estimate by ``scale``, ``rotation`` (3, 3)
    and ``translation`` (3,) (the identity when not aligned).
    """

    centre_mm: np.ndarray
    orientation_deg: np.ndarray
    focal_px: np.ndarray
    scale: float
    rotation: np.ndarray
    translation: np.ndarray


def similarity_transform(source: np.ndarray, target: np.ndarray
                         ) -> tuple[float, np.ndarray, np.ndarray]:
    """The least-squares similarity ``target ~ s R source + t`` of point sets (n, 3)
    (Umeyama 1991); returns ``(s, R, t)``."""
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    R, _, _ = rigid_fit(source, target)  # the rotation does not depend on the scale
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    a, b = source - mu_s, target - mu_t
    s = float(np.einsum("ij,ni,nj->", R, b, a) / (a**2).sum())  # trace(R^T b^T a) / |a|^2
    return s, R, mu_t - s * R @ mu_s


def compare_to_truth(estimate, truth, *, align: bool = True) -> TruthComparison:  # noqa: ANN001
    """Compare two :class:`~openmocap.calibration.camera.Calibration` camera by camera
    (matched by name); with ``align`` after the best similarity of the camera centres."""
    est = [estimate.camera(name) for name in truth.names]
    centres = np.array([c.center for c in est])
    true_centres = np.array([c.center for c in truth.cameras])
    s, R, t = similarity_transform(centres, true_centres) if align else (1.0, np.eye(3),
                                                                           np.zeros(3))
    moved = s * centres @ R.T + t
    angles = []
    for e, c in zip(est, truth.cameras, strict=True):
        relative = (e.R @ R.T) @ c.R.T
        angles.append(np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1, 1))))
    return TruthComparison(np.linalg.norm(moved - true_centres, axis=1), np.array(angles),
                           np.array([e.K[0, 0] - c.K[0, 0] for e, c in
                                     zip(est, truth.cameras, strict=True)]), s, R, t)
