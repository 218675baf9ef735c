"""C3D marker data, read with ezc3d."""

from __future__ import annotations

import struct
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
    check_layout(path)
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
    if residuals is not None and n_points:
        residuals = np.asarray(residuals).reshape(-1, n_points, points.shape[2])[0].T
        xyz[residuals < 0] = np.nan
    xyz[np.all(xyz == 0.0, axis=-1)] = np.nan
    if not (np.isfinite(rate) and rate > 0):
        raise InputError(path, f"C3D POINT:RATE must be positive, got {rate}")
    return MarkerTable(labels, xyz, rate, units or "mm")


BLOCK = 512
"""Bytes in a C3D block (the header, parameter and data sections start at blocks)."""


def check_layout(path: Path) -> None:
    """Refuse a C3D file whose sections are not all there, before ezc3d reads it.

    ezc3d 1.7 loops forever when the parameter section ends early (a truncated file),
    and allocates whatever a damaged header or parameter asks for. Checked here: the
    header; that the parameter section is whole, each record inside it with its data
    (dimensions times type size); and that the file is long enough for the frames the
    header counts (at 2 bytes a value, the smallest). Raises :class:`InputError`.
    """
    size = path.stat().st_size
    with open(path, "rb") as handle:
        header = handle.read(BLOCK)
        if len(header) < BLOCK or header[1] != 0x50 or header[0] < 2:
            raise InputError(path, "not a C3D file (its first block is not a C3D header)")
        start = (header[0] - 1) * BLOCK
        handle.seek(start)
        params = handle.read(4)
        if len(params) < 4 or params[3] not in (84, 85, 86):
            raise InputError(path, "not a C3D file (no parameter section where the header says)")
        order = ">" if params[3] == 86 else "<"  # 86: MIPS, big-endian
        end = start + params[2] * BLOCK
        if size < end:
            raise InputError(path, "the file ends inside its parameter section (truncated?)")
        handle.seek(start)
        params = handle.read(end - start)
    _check_parameters(path, params, order)
    points, analog, first, last = struct.unpack(order + "4H", header[2:10])
    (data_block,) = struct.unpack(order + "H", header[16:18])
    frames = max(last - first + 1, 0)
    if size < (max(data_block, 1) - 1) * BLOCK + frames * (4 * points + analog) * 2:
        raise InputError(path, f"the file is too short for the {frames} frames of {points} "
                         "points its header counts (truncated?)")


def _check_parameters(path: Path, params: bytes, order: str) -> None:
    """Walk the records (groups and parameters) of a whole parameter section: each must
    hold its name, data and description before the next record starts."""
    pos = 4
    while pos + 2 <= len(params):
        name_length = abs(params[pos] - 256 if params[pos] > 127 else params[pos])
        if name_length == 0:
            return
        at = pos + 2 + name_length  # the offset to the next record is counted from here
        if at + 2 > len(params):
            break
        (offset,) = struct.unpack(order + "h", params[at:at + 2])
        end = len(params) if offset == 0 else at + offset
        body = at + 2
        if params[pos + 1] < 128:  # a parameter: type, dimensions, data
            if body + 2 > end:
                break
            kind, n_dims = params[body], params[body + 1]
            dims = params[body + 2:body + 2 + n_dims]
            count = abs(kind - 256 if kind > 127 else kind)
            for d in dims:
                count *= d
            body += 2 + n_dims + count
        if body + 1 > end or body + 1 + params[body] > end or end > len(params) or offset < 0:
            break
        if offset == 0:
            return
        pos = end
    raise InputError(path, f"damaged C3D parameter section (the record at byte {pos} of it "
                     "does not fit)")
