"""C3D marker data, read with ezc3d."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from openmocap.errors import InputError
from openmocap.types import MarkerTable


def read_c3d(path: str | Path) -> MarkerTable:
    """The 3D points of a C3D file.

    Names come from ``POINT:LABELS`` (and ``LABELS2``... for more than 255
    points), units from ``POINT:UNITS``, the rate from ``POINT:RATE``. A
    sample with a negative residual (ezc3d gives NaN) or exactly ``0 0 0`` is
    missing (NaN).
    """
    import ezc3d

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "C3D file not found")
    try:
        c3d = ezc3d.c3d(str(path))
    except Exception as err:  # ezc3d raises bare RuntimeError/IOError on bad files
        raise InputError(path, f"cannot read C3D file: {err}") from None
    try:
        point = c3d["parameters"]["POINT"]
        points = np.asarray(c3d["data"]["points"], dtype=np.float64)
        rate = float(np.ravel(point["RATE"]["value"])[0])
    except (KeyError, IndexError, TypeError) as err:
        raise InputError(path, f"C3D file has no POINT data: {err}") from None
    n_points = points.shape[1]
    labels: list[str] = []
    for key in ["LABELS"] + [f"LABELS{i}" for i in range(2, 100)]:
        if key not in point:
            break
        labels.extend(str(v).strip() for v in point[key]["value"])
    labels = labels[:n_points] + [f"M{i + 1:03d}" for i in range(len(labels), n_points)]
    units_value = point.get("UNITS", {}).get("value", ["mm"])
    units = str(units_value[0]).strip() if len(units_value) else "mm"
    xyz = np.ascontiguousarray(points[:3].transpose(2, 1, 0))
    residuals = c3d["data"].get("meta_points", {}).get("residuals")
    if residuals is not None:
        residuals = np.asarray(residuals).reshape(-1, n_points, points.shape[2])[0].T
        xyz[residuals < 0] = np.nan
    xyz[np.all(xyz == 0.0, axis=-1)] = np.nan
    if not (np.isfinite(rate) and rate > 0):
        raise InputError(path, f"C3D POINT:RATE must be positive, got {rate}")
    return MarkerTable(labels, xyz, rate, units or "mm")
