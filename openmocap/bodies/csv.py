"""``OUT.bodies.csv`` (SPEC section 7): one row per frame and body.

``frame,time,body,x,y,z,qx,qy,qz,qw,residual_mm,markers,tracked``: frame from 0, time in s,
the pivot in the world frame (mm), the rotation body -> world (x, y, z, w), the mean marker
residual (mm), the markers used, and 1 or 0; the pose fields (and the residual) are empty
when not tracked.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from openmocap.output.atomic import write_atomic

HEADER = "frame,time,body,x,y,z,qx,qy,qz,qw,residual_mm,markers,tracked"


def bodies_csv_path(marker_file: str | Path) -> Path:
    """``OUT.bodies.csv`` beside the marker file ``OUT.trc`` (or ``.c3d``, ``.csv``...)."""
    path = Path(marker_file)
    return path.with_name(path.stem + ".bodies.csv")


def bodies_csv(names: list[str], rate: float, position: np.ndarray, quaternion: np.ndarray,
               residual: np.ndarray, markers: np.ndarray, tracked: np.ndarray) -> str:
    """The CSV text of F frames of B bodies: ``position`` (F, B, 3) mm, ``quaternion``
    (F, B, 4) x y z w, ``residual`` (F, B) mm, ``markers`` (F, B) int, ``tracked`` (F, B)
    bool; ``rate`` in Hz."""
    lines = [HEADER]
    n_frames = len(tracked)
    for f in range(n_frames):
        time = f"{f / rate:.6f}"
        for b, name in enumerate(names):
            if tracked[f, b]:
                x, y, z = position[f, b]
                qx, qy, qz, qw = quaternion[f, b]
                lines.append(f"{f},{time},{name},{x:.4f},{y:.4f},{z:.4f},{qx:.7f},{qy:.7f},"
                             f"{qz:.7f},{qw:.7f},{residual[f, b]:.4f},{int(markers[f, b])},1")
            else:
                lines.append(f"{f},{time},{name},,,,,,,,,0,0")
    return "\n".join(lines) + "\n"


def write_bodies_csv(path: str | Path, names: list[str], rate: float, position: np.ndarray,
                     quaternion: np.ndarray, residual: np.ndarray, markers: np.ndarray,
                     tracked: np.ndarray) -> Path:
    """Write :func:`bodies_csv` to ``path`` atomically (all of it or nothing); returns it."""
    path = Path(path)
    write_atomic(path, bodies_csv(names, rate, position, quaternion, residual, markers,
                                  tracked).encode())
    return path


def read_bodies_csv(path: str | Path) -> dict[str, np.ndarray]:
    """An ``OUT.bodies.csv`` back: ``body`` (R,) str and every other column (R,) float
    (NaN where empty), rows in the file's order."""
    rows = Path(path).read_text().splitlines()
    head = rows[0].split(",")
    cells = [r.split(",") for r in rows[1:] if r]
    out: dict[str, np.ndarray] = {}
    for k, key in enumerate(head):
        column = [c[k] for c in cells]
        if key == "body":
            out[key] = np.array(column, dtype=str)
        else:
            out[key] = np.array([float(v) if v else np.nan for v in column])
    return out
