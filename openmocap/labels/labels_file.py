"""First-frame labels (SPEC section 3), and binding them to frame 0's POIs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import tomli_w
from scipy.optimize import linear_sum_assignment

from openmocap.errors import InputError
from openmocap.output.atomic import write_atomic
from openmocap.toml_file import read_toml

Labels = dict[str, dict[str, tuple[float, float]]]
"""camera name -> label name -> (x, y) pixel in frame 0."""


def read_labels(path: str | Path) -> Labels:
    """Read a labels file: every POI a finite ``[x, y]`` pixel; a bad file is InputError."""
    path = Path(path)
    data = read_toml(path, "labels file")
    labels: Labels = {}
    for camera, table in data.items():
        if not isinstance(table, dict):
            raise InputError(path, f"{camera!r} must be a table [camera] of name = [x, y]")
        labels[camera] = {}
        for name, xy in table.items():
            ok = (
                isinstance(xy, list)
                and len(xy) == 2
                and all(isinstance(v, int | float) and not isinstance(v, bool) for v in xy)
                and all(math.isfinite(v) for v in xy)
            )
            if not ok:
                raise InputError(path, f"[{camera}] {name} must be [x, y] in pixels, got {xy!r}")
            labels[camera][name] = (float(xy[0]), float(xy[1]))
    if not any(labels.values()):
        raise InputError(path, "labels file names no POI")
    return labels


def write_labels(path: str | Path, labels: Labels) -> None:
    data = {cam: {name: [float(x), float(y)] for name, (x, y) in table.items()}
            for cam, table in labels.items()}
    write_atomic(Path(path), tomli_w.dumps(data).encode())


def label_names(labels: Labels) -> list[str]:
    """Every label, in order of first appearance over the cameras."""
    names: dict[str, None] = {}
    for table in labels.values():
        names.update(dict.fromkeys(table))
    return list(names)


def bind_labels(
    clicks: dict[str, tuple[float, float]], pois_xy: np.ndarray, max_distance: float
) -> dict[str, int]:
    """Which POI each clicked label names: label -> row of ``pois_xy`` ``(n, 2)`` px.

    Each label takes the POI nearest its click, globally (no POI named twice);
    a label with no POI within ``max_distance`` pixels is left out.
    """
    if not clicks or len(pois_xy) == 0:
        return {}
    names = list(clicks)
    targets = np.array([clicks[n] for n in names], dtype=np.float64)
    distance = np.linalg.norm(targets[:, None, :] - pois_xy[None, :, :], axis=2)
    cost = np.where(distance <= max_distance, distance, 1e9)
    rows, cols = linear_sum_assignment(cost)
    return {names[r]: int(c) for r, c in zip(rows, cols, strict=True) if cost[r, c] < 1e9}
