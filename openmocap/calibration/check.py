"""Is a calibration usable? The honesty check ``openmocap calibrate`` runs before writing.

A calibration the data cannot determine still comes out of the optimiser as
numbers; these functions say what is wrong with it, in one line each (the
likely cause and what to do), or nothing when it is usable:

* the file it would write must load (:func:`~openmocap.calibration.io.load_calibration`,
  the loader ``process`` uses);
* its own observations must reproject within half the reconstruction's
  residual limit (``reconstruction.max_residual_px``, 2 px by default):
  ``process`` matches the take's POIs across cameras within that limit, so a
  calibration that misses its own points by more leaves them unmatched. For
  the differential evolution the RMS is corrected for the degrees of freedom
  the fit used (with few markers it fits its own points better than new ones);
* a parameter the search holds in a box must not end at (or within
  :data:`BOUND_MARGIN` of the range of) its bound: the optimum lies beyond,
  or the data does not fix it at all; nor may the focal length's standard
  deviation from the fit exceed :data:`MAX_FOCAL_SPREAD` of it;
* the points must lie in front of every camera that saw them.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from openmocap.calibration.camera import Calibration
from openmocap.calibration.report import CalibrationReport
from openmocap.errors import InputError

BOUND_MARGIN = 0.005
"""A parameter within this fraction of its search range of a bound has ended at it."""
MAX_FOCAL_SPREAD = 0.2
"""The largest usable standard deviation of an estimated focal length, as a fraction of it
(well-placed markers give a few %)."""
DE_UNKNOWNS = 6
"""The two-view fit's unknowns: 3 per marker, and f, the rotation and t's direction (|t| is
the free scale)."""


def rms_limit_px(max_residual_px: float) -> float:
    """The largest usable RMS reprojection error, px: half the reconstruction's limit."""
    return 0.5 * float(max_residual_px)


def loader_problem(calibration: Calibration) -> str | None:
    """What the loader ``process`` uses says of the file this calibration makes, or None."""
    from openmocap.calibration.io import load_calibration, save_calibration

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "calibration.toml"
        save_calibration(calibration, path)
        try:
            load_calibration(path)
        except InputError as err:
            return f"the calibration would not load: {err.problem}"
    for cam in calibration.cameras:
        values = np.concatenate([cam.K.ravel(), cam.dist, cam.rvec, cam.tvec])
        if not np.isfinite(values).all():
            return f"camera {cam.name} has non-finite parameters"
    return None


def in_front_problem(calibration: Calibration, points: np.ndarray,
                     seen: np.ndarray | None = None) -> str | None:
    """A camera with points ``(n, 3)`` behind it (of those ``seen`` ``(C, n)`` by it), or None."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(points).all(axis=1)
    for c, cam in enumerate(calibration.cameras):
        mine = finite if seen is None else finite & seen[c]
        behind = int((cam.depth(points[mine]) <= 0).sum())
        if behind:
            return (f"{behind} of the points {cam.name} sees lie behind it: the poses are "
                    "wrong (a mirrored solution)")
    return None


def at_bound(value: float, low: float, high: float, margin: float = BOUND_MARGIN) -> str | None:
    """``"lower"`` or ``"upper"`` when ``value`` is within ``margin`` of the range of a bound
    (or beyond it), else None."""
    slack = margin * (high - low)
    if value <= low + slack:
        return "lower"
    if value >= high - slack:
        return "upper"
    return None


def de_problems(calibration: Calibration, report: CalibrationReport, p1: np.ndarray,
                p2: np.ndarray, parameters, max_residual_px: float) -> list[str]:  # noqa: ANN001
    """What makes a differential-evolution calibration unusable (module docstring), most
    telling first; ``parameters`` are its :class:`DEParameters`, ``p1``, ``p2`` (N, 2) px
    the labelled markers."""
    from openmocap.calibration.differential_evolution import rotation_between_deg, triangulate_two

    problems = []
    if (problem := loader_problem(calibration)) is not None:
        return [problem]
    c1, c2 = calibration.cameras
    n = len(p1)
    rotation = rotation_between_deg(calibration)
    wider = (f"; camera {c2.name} turned {rotation:.0f} degrees: widen --max-rotation (now "
             f"{parameters.max_rotation_deg:g})" if rotation > parameters.max_rotation_deg
             else "")
    K = c1.K
    X = triangulate_two(((p1 - K[:2, 2]) / K[0, 0])[None], ((p2 - K[:2, 2]) / K[0, 0])[None],
                        c2.R[None], c2.tvec[None])[0]
    if (problem := in_front_problem(calibration, X)) is not None:
        problems.append(f"{problem}{wider}; label more markers")
    focal = float(K[0, 0])
    side = at_bound(focal, parameters.min_focal_px, parameters.max_focal_px)
    if side is not None:
        bound = parameters.min_focal_px if side == "lower" else parameters.max_focal_px
        flag = "--min-focal" if side == "lower" else "--max-focal"
        problems.append(
            f"the focal length ended at its search bound ({flag} {bound:g} px): the labelled "
            "markers cannot determine it (cameras facing each other, too few or too flat a "
            f"set of markers){wider}; give --min-focal/--max-focal close around the lens's "
            "focal length, or calibrate with a wand (--method wand)")
    spread = report.focal_std_px
    if side is None and spread is not None and not spread <= MAX_FOCAL_SPREAD * focal:
        problems.append(
            f"the labelled markers do not determine the focal length ({focal:.0f} +/- "
            f"{spread:.0f} px): the cameras' optical axes (nearly) meet, or the markers are "
            f"too few or too flat{wider}; give --min-focal/--max-focal close around the "
            "lens's focal length, or calibrate with a wand (--method wand)")
    dof = n - DE_UNKNOWNS
    limit = rms_limit_px(max_residual_px)
    if dof <= 0:
        problems.append(f"{n} markers fit any calibration exactly, so nothing checks it: label "
                        f"at least {DE_UNKNOWNS + 1} in both cameras")
    else:
        # The fit spends 3 N + 6 of the 4 N coordinates: the residuals say a marker misses by this.
        expected = report.rms_px * np.sqrt(4 * n / dof)
        if not expected <= limit:
            problems.append(
                f"the labelled markers reproject by {report.rms_px:.2f} px RMS ({expected:.2f} "
                f"px for {dof} spare degrees of freedom), more than {limit:g} px: the model "
                f"does not fit{wider} (check the labels, label more markers spread over the "
                "images, or the lens distorts: calibrate with a wand)")
    return problems


def wand_problems(calibration: Calibration, report: CalibrationReport, max_residual_px: float
                  ) -> list[str]:
    """What makes a wand calibration unusable: it does not load, or a camera's wand
    observations reproject by more than :func:`rms_limit_px`."""
    if (problem := loader_problem(calibration)) is not None:
        return [problem]
    limit = rms_limit_px(max_residual_px)
    bad = [cam for cam in report.cameras if not cam.rms_px <= limit]
    if not bad:
        return []
    worst = ", ".join(f"{cam.name} {cam.rms_px:.2f} px" for cam in bad)
    return [f"the wand reprojects by more than {limit:g} px RMS ({worst}): the model does not "
            "fit (wrong --intrinsics, a moved camera, or another take's frames); check the "
            "intrinsics, or wave again"]
