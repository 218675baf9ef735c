"""``calibration.toml`` (SPEC section 2): the layout anipose and Pose2Sim use."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from openmocap.calibration.camera import Calibration, CameraModel
from openmocap.errors import InputError
from openmocap.output.atomic import write_atomic
from openmocap.toml_file import read_toml

UNITS = ("mm", "cm", "m")
_CAMERA_KEYS = ("name", "size", "matrix", "distortions", "rotation", "translation")


def load_calibration(path: str | Path) -> Calibration:
    """Read a calibration file; raises :class:`InputError` naming the file and the problem."""
    path = Path(path)
    data = read_toml(path, "calibration file")
    metadata = dict(data.get("metadata", {}))
    units = metadata.pop("units", "mm")
    if units not in UNITS:
        raise InputError(path, f"metadata.units must be one of {', '.join(UNITS)}, got {units!r}")
    sections = sorted(
        (k for k in data if k.startswith("cam_") and k[4:].isdigit()), key=lambda k: int(k[4:])
    )
    if not sections:
        raise InputError(path, "no [cam_N] sections")
    cameras = []
    for key in sections:
        cameras.append(_camera_from_section(path, key, data[key]))
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise InputError(path, f"camera names repeat: {names}")
    return Calibration(cameras, units, metadata)


def _camera_from_section(path: Path, key: str, section: dict[str, Any]) -> CameraModel:
    for needed in ("size", "matrix", "rotation", "translation"):
        if needed not in section:
            raise InputError(path, f"[{key}] has no '{needed}'")
    try:
        size = np.asarray(section["size"], dtype=np.float64)
        K = np.asarray(section["matrix"], dtype=np.float64)
        dist = np.asarray(section.get("distortions", [0, 0, 0, 0, 0]), dtype=np.float64).ravel()
        rvec = np.asarray(section["rotation"], dtype=np.float64)
        tvec = np.asarray(section["translation"], dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise InputError(path, f"[{key}] has a non-numeric value: {err}") from None
    shapes = {"size": (size, (2,)), "matrix": (K, (3, 3)), "rotation": (rvec, (3,)),
              "translation": (tvec, (3,))}
    for name, (value, shape) in shapes.items():
        if value.shape != shape:
            raise InputError(path, f"[{key}] {name} must have shape {shape}, got {value.shape}")
    if len(dist) not in (4, 5, 8, 12, 14):
        raise InputError(path, f"[{key}] distortions must have 4, 5, 8, 12 or 14 values")
    if np.any(dist[5:] != 0):
        raise InputError(path, f"[{key}] only k1 k2 p1 p2 k3 distortion is supported")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(path, f"[{key}] matrix must have positive focal lengths")
    extra = {k: v for k, v in section.items() if k not in _CAMERA_KEYS}
    name = str(section.get("name", key))
    return CameraModel(name, (int(size[0]), int(size[1])), K, dist[:5], rvec, tvec, extra)


def calibration_to_dict(calibration: Calibration) -> dict[str, Any]:
    data: dict[str, Any] = {}
    for i, cam in enumerate(calibration.cameras):
        data[f"cam_{i}"] = {
            "name": cam.name,
            "size": [int(cam.size[0]), int(cam.size[1])],
            "matrix": cam.K.tolist(),
            "distortions": cam.dist.tolist(),
            "rotation": cam.rvec.tolist(),
            "translation": cam.tvec.tolist(),
            **cam.extra,
        }
    data["metadata"] = {"units": calibration.units, **calibration.metadata}
    return data


def save_calibration(calibration: Calibration, path: str | Path) -> None:
    """Write atomically: the file appears complete under its name, or not at all."""
    write_atomic(Path(path), tomli_w.dumps(calibration_to_dict(calibration)).encode())

