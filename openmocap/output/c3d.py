"""C3D marker files, the biomechanics standard, written with the ``c3d`` package.

Library: ``c3d`` (py-c3d), not ezc3d, because c3d stores each sample's
residual and camera mask where the C3D standard puts them (residual in the
low byte of the fourth word, scaled by ``|POINT:SCALE|``; camera mask in the
high byte) and keeps the header and ``POINT:SCALE`` consistent, while ezc3d
1.7.2 swaps the two bytes of float files (pyomeca/ezc3d#386) and always
writes a header scale of -1, which rounds sub-pixel residuals to 0 (the
standard's "not measured"). ezc3d reads our files' coordinates, labels, rate
and units the same as c3d does (tested).

What a file holds, per marker and frame (float format, ``POINT:UNITS`` the
calibration's units):

- a measured sample: its position, its RMS reprojection residual in **px**
  (``OPENMOCAP:RESIDUAL_UNITS``), rounded to ``|POINT:SCALE|`` and at
  least one step, and the cameras used: their mask (bit k = camera k + 1)
  when only the first 7 cameras (C3D's limit) were used anywhere in the
  take, else the lowest ``min(count, 7)`` bits set, so the number of set bits
  is still the camera count (``OPENMOCAP:CAMERA_MASK`` is ``"cameras"`` or
  ``"count"``);
- a gap-filled sample: its position, residual 0 and no cameras, the
  standard's mark of an interpolated point (a measured sample whose residual
  is unknown, such as one converted from TRC, is written so too);
- a missing sample: residual -1 (invalid); its coordinates mean nothing.

``|POINT:SCALE|`` is the largest coordinate / 32000, as the standard asks,
raised if need be so that the largest residual fits in the residual's 255
steps.

Writing: :class:`C3DWriter` spools each frame to ``<path>.partial``
(:mod:`openmocap.output.spool`; kept after a crash, and
:meth:`C3DWriter.recover` turns it into a C3D), and on ``close()`` builds the
file in memory (about 40 bytes per marker and frame) and writes it to a
temporary file renamed over ``path``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from openmocap.errors import InputError
from openmocap.output.atomic import atomic_output
from openmocap.output.spool import Samples, SpooledWriter, read_spool, samples_of
from openmocap.types import MarkerTable

C3D_CAMERAS = 7
"""Cameras a C3D camera mask can name."""
MAX_MARKERS = 255
"""Markers the ``c3d`` package can label (one ``POINT:LABELS`` parameter)."""


def _load_c3d():  # -> module
    try:
        import c3d
    except ImportError:
        raise InputError("--format c3d", "C3D output needs the c3d package: pip install c3d"
                         ) from None
    return c3d


def point_scale(samples: Samples) -> float:
    """``|POINT:SCALE|``: largest coordinate / 32000, raised to fit the largest residual."""
    xyz = samples.table.xyz[~samples.missing]
    biggest = float(np.abs(xyz).max()) if xyz.size else 0.0
    measured = ~samples.missing & ~samples.filled & np.isfinite(samples.residual)
    residual = float(samples.residual[measured].max()) if measured.any() else 0.0
    step = max(biggest / 32000.0, residual / 255.0)
    return step if step > 0 else 0.01


def camera_bytes(samples: Samples) -> tuple[np.ndarray, str]:
    """(F, M) uint8 C3D camera masks and what they hold: ``"cameras"`` or ``"count"``."""
    counts = np.clip(samples.n_cameras, 0, C3D_CAMERAS)
    if samples.mask is not None and not (samples.mask >> np.uint64(C3D_CAMERAS)).any():
        return samples.mask.astype(np.uint8), "cameras"
    return ((1 << counts) - 1).astype(np.uint8), "count"


def write_samples(path: str | Path, samples: Samples) -> None:
    """Write ``samples`` to a C3D file at ``path``, atomically (see the module docstring)."""
    c3d = _load_c3d()
    path = Path(path)
    table = samples.table
    names = list(table.names)
    if len(names) > MAX_MARKERS:
        raise InputError(path, f"C3D output holds at most {MAX_MARKERS} markers, "
                               f"got {len(names)}")
    if table.n_frames == 0:
        raise InputError(path, "no frames to write: a C3D file needs at least one")
    if not names:
        raise InputError(path, "no markers to write: a C3D file needs at least one")
    step = point_scale(samples)
    missing, filled = samples.missing, samples.filled
    measured = ~missing & ~filled & np.isfinite(samples.residual)
    residual = np.zeros(missing.shape)
    residual[measured] = np.clip(np.rint(samples.residual[measured] / step), 1, 255) * step
    residual[missing] = -1.0
    masks, meaning = camera_bytes(samples)
    masks = np.where(measured, masks, 0)
    points = np.zeros((*missing.shape, 5))
    points[..., :3] = np.where(missing[..., None], 0.0, table.xyz)
    points[..., 3] = residual
    points[..., 4] = masks
    no_analog = np.zeros((0, 0), dtype=np.float32)

    writer = c3d.Writer(point_rate=float(table.rate), point_scale=-step,
                        point_units=str(table.units))
    writer.set_point_labels(names)
    group = writer.get_create("OPENMOCAP")
    group.add_str("RESIDUAL_UNITS", "Units of the point residuals", "px", 2)
    group.add_str("CAMERA_MASK", "What the camera mask bits hold: cameras, or a count",
                  meaning, len(meaning))
    writer.add_frames([(frame, no_analog) for frame in points])
    with atomic_output(path) as out, warnings.catch_warnings():  # errors name ``path``
        warnings.filterwarnings("ignore", message="No analog data found")
        writer.write(out)


def write_c3d(
    path: str | Path,
    table: MarkerTable,
    *,
    residual: np.ndarray | None = None,
    cameras: np.ndarray | None = None,
    filled: np.ndarray | None = None,
) -> None:
    """Write a whole take to a C3D file, atomically.

    Parameters
    ----------
    table : MarkerTable
        ``xyz`` (F, M, 3) in ``table.units``, NaN where missing.
    residual : (F, M) float, optional
        RMS reprojection residual, px (default unknown: written as 0).
    cameras : (F, M) int counts or (F, M, C) bool per camera, optional
    filled : (F, M) bool, optional
        Gap-filled samples (written with residual 0 and no cameras).
    """
    write_samples(path, samples_of(table, residual, cameras, filled))


class C3DWriter(SpooledWriter):
    """Streams frames to ``<path>.partial``; ``close()`` publishes the C3D file.

    ``write(markers, filled=None)`` takes an optional (m,) bool array of
    gap-filled samples.
    """

    suffix = ".c3d"

    def __init__(self, path: str | Path, names: list[str], rate: float, units: str = "mm",
                 *, fsync: bool = False) -> None:
        _load_c3d()
        if len(names) > MAX_MARKERS:
            raise InputError(path, f"C3D output holds at most {MAX_MARKERS} markers, "
                                   f"got {len(names)}")
        super().__init__(path, names, rate, units, fsync=fsync)

    def publish(self, samples: Samples) -> None:
        write_samples(self.path, samples)

    @staticmethod
    def recover(partial: str | Path, path: str | Path | None = None) -> Path:
        """Write the C3D file of a kept ``.partial`` (default: its name without ``.partial``)."""
        partial = Path(partial)
        path = Path(path) if path else partial.with_name(partial.name.removesuffix(".partial"))
        write_samples(path, read_spool(partial))
        return path


@dataclass
class C3DPoints:
    """A C3D file's points with their per-sample quality.

    Attributes
    ----------
    table : MarkerTable
        ``xyz`` (F, M, 3) float64, NaN where the sample is invalid.
    residual : (F, M) float64
        As stored: -1 invalid, 0 not measured (filled, or unknown), else the
        residual (px in our files, ``POINT:UNITS`` by the standard).
    camera_mask : (F, M) uint8
        The 7-bit camera mask (0 where invalid).
    cameras : (F, M) int64
        Set bits of the mask: the cameras used.
    mask_meaning : str
        ``OPENMOCAP:CAMERA_MASK`` (``"cameras"`` or ``"count"``), ``"cameras"``
        for files written elsewhere.
    """

    table: MarkerTable
    residual: np.ndarray
    camera_mask: np.ndarray
    cameras: np.ndarray
    mask_meaning: str

    @property
    def filled(self) -> np.ndarray:
        """(F, M) bool: valid samples marked as not measured (residual 0)."""
        return self.residual == 0


def read_c3d_points(path: str | Path) -> C3DPoints:
    """Read a C3D file's points, residuals and camera masks (with the ``c3d`` package)."""
    c3d = _load_c3d()
    path = Path(path)
    try:
        with open(path, "rb") as handle, warnings.catch_warnings():
            warnings.simplefilter("error")  # c3d warns of a truncated or damaged file
            warnings.filterwarnings("ignore", message="No analog data found")
            warnings.filterwarnings("ignore", message="No point data found")
            reader = c3d.Reader(handle)
            labels = [str(label).strip() for label in reader.point_labels]
            units = reader.get("POINT:UNITS")
            units = units.string_value.strip() if units is not None else "mm"
            rate = float(reader.point_rate)
            frames = [points.copy() for _, points, _ in reader.read_frames(copy=True)]
            meaning_param = reader.get("OPENMOCAP:CAMERA_MASK")
            meaning = meaning_param.string_value.strip() if meaning_param else "cameras"
    except FileNotFoundError:
        raise InputError(path, "C3D file not found") from None
    except Exception as err:  # c3d raises struct.error, ValueError, ... on a damaged file
        raise InputError(path, f"cannot read C3D file: {' '.join(str(err).split())}") from None
    try:
        points = np.array(frames, dtype=np.float64).reshape(len(frames), len(labels), 5)
    except ValueError:
        raise InputError(path, f"POINT:LABELS names {len(labels)} points, the frames hold "
                         "another number") from None
    residual = points[..., 3]
    invalid = ~(residual >= 0)
    xyz = np.where(invalid[..., None], np.nan, points[..., :3])
    mask = np.where(invalid, 0, np.nan_to_num(points[..., 4])).clip(0, 255).astype(np.uint8)
    cameras = np.unpackbits(mask[..., None], axis=-1).sum(axis=-1).astype(np.int64)
    residual = np.where(invalid, -1.0, residual)
    return C3DPoints(MarkerTable(labels, xyz, rate, units or "mm"), residual, mask, cameras,
                     meaning)
