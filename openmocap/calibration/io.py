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
    """Read a calibration file; raises :class:`InputError` naming the file and the problem.

    Every number must be finite; ``size`` is two positive whole numbers (px), ``matrix``
    is ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with positive ``fx`` and ``fy`` (px).
    """
    path = Path(path)
    data = read_toml(path, "calibration file")
    metadata = data.get("metadata", {})
    if not isinstance(metadata, dict):
        raise InputError(path, "metadata must be a table [metadata]")
    metadata = dict(metadata)
    units = metadata.pop("units", "mm")
    if not isinstance(units, str) or units not in UNITS:
        raise InputError(path, f"metadata.units must be one of {', '.join(UNITS)}, got {units!r}")
    sections = sorted(
        (k for k in data if k.startswith("cam_") and k[4:].isascii() and k[4:].isdigit()),
        key=lambda k: int(k[4:]),
    )
    if not sections:
        raise InputError(path, "no [cam_N] sections")
    cameras = []
    for key in sections:
        if not isinstance(data[key], dict):
            raise InputError(path, f"{key} must be a table [{key}]")
        cameras.append(_camera_from_section(path, key, data[key]))
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise InputError(path, f"camera names repeat: {names}")
    return Calibration(cameras, units, metadata)


def _camera_from_section(path: Path, key: str, section: dict[str, Any]) -> CameraModel:
    for needed in ("size", "matrix", "rotation", "translation"):
        if needed not in section:
            raise InputError(path, f"[{key}] has no '{needed}'")
    name = section.get("name", key)
    if not isinstance(name, str) or not name.strip():
        raise InputError(path, f"[{key}] name must be a non-empty string, got {name!r}")
    size = _numbers(path, key, "size", section["size"], (2,))
    K = _numbers(path, key, "matrix", section["matrix"], (3, 3))
    distortions = section.get("distortions", [0, 0, 0, 0, 0])
    count = len(distortions) if isinstance(distortions, list) else 0
    if count not in (4, 5, 8, 12, 14):
        raise InputError(path, f"[{key}] distortions must have 4, 5, 8, 12 or 14 values")
    dist = _numbers(path, key, "distortions", distortions, (count,))
    rvec = _numbers(path, key, "rotation", section["rotation"], (3,))
    tvec = _numbers(path, key, "translation", section["translation"], (3,))
    if np.any(size <= 0) or np.any(size != np.round(size)) or np.any(size >= 2**31):
        raise InputError(path, f"[{key}] size must be two positive whole numbers (px), "
                         f"got {section['size']!r}")
    if np.any(dist[5:] != 0):
        raise InputError(path, f"[{key}] only k1 k2 p1 p2 k3 distortion is supported")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(path, f"[{key}] matrix must have positive focal lengths")
    if K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
        raise InputError(path, f"[{key}] matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    extra = {k: v for k, v in section.items() if k not in _CAMERA_KEYS}
    return CameraModel(name, (int(size[0]), int(size[1])), K, dist[:5], rvec, tvec, extra)


def _numbers(path: Path, key: str, name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` (nested lists of TOML numbers of ``shape``) as float64, every one finite."""
    if not _has_shape(value, shape):
        raise InputError(path, f"[{key}] {name} must have shape {shape} (a list of numbers), "
                         f"got {_shape_of(value)}")
    try:
        array = np.array(value, dtype=np.float64)
    except OverflowError:
        raise InputError(path, f"[{key}] {name} has a number too large for a float") from None
    bad = array[~np.isfinite(array)]
    if bad.size:
        raise InputError(path, f"[{key}] {name} has a non-finite value ({bad[0]})")
    return array


def _has_shape(value: Any, shape: tuple[int, ...]) -> bool:
    if not shape:
        return isinstance(value, int | float) and not isinstance(value, bool)
    return (isinstance(value, list) and len(value) == shape[0]
            and all(_has_shape(v, shape[1:]) for v in value))


def _shape_of(value: Any) -> str:
    """What ``value`` is, for a message: its shape when it is a list of numbers."""
    if not isinstance(value, list):
        return f"a {type(value).__name__}"
    leaves = list(_leaves(value))
    odd = next((v for v in leaves if not _has_shape(v, ())), None)
    if odd is not None:
        return f"a list holding a {type(odd).__name__}"
    try:
        return f"shape {np.shape(np.array(value, dtype=np.float64))}"
    except (ValueError, OverflowError):
        return "a ragged list"


def _leaves(value: Any) -> Any:
    if isinstance(value, list):
        for v in value:
            yield from _leaves(v)
    else:
        yield value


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

