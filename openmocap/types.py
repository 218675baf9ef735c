"""The data that flows through the pipeline.

Conventions, used everywhere in the package:

- Image coordinates are ``(x, y)`` in pixels, x to the right, y down, with the
  centre of pixel ``image[r, c]`` at ``(x, y) = (c, r)`` (OpenCV's convention).
- World coordinates are millimetres unless a calibration says otherwise, Z up.
- Arrays are struct-of-arrays: one array per field, the first axis is the
  point (POI or marker); a missing value is ``NaN``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MM_PER_UNIT = {"mm": 1.0, "cm": 10.0, "dm": 100.0, "m": 1000.0, "in": 25.4}
"""Millimetres in each length unit a file may use (a calibration's: mm, cm or m)."""


@dataclass(frozen=True)
class Frame:
    """One exposure of one camera.

    ``image`` is ``(height, width)`` uint8 grayscale; ``timestamp`` is seconds
    since the start of the take (frame ``index`` of every camera of a
    synchronous rig shares it).
    """

    camera: str
    index: int
    timestamp: float
    image: np.ndarray


@dataclass
class POIs:
    """Points of interest found in one image.

    Attributes
    ----------
    xy : (n, 2) float64
        Sub-pixel centroids, pixels.
    area : (n,) int64
        Pixels above the threshold in each blob.
    labels : (n,) object
        Semantic label of each POI, ``""`` when it has none.
    """

    xy: np.ndarray
    area: np.ndarray
    labels: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.xy = np.asarray(self.xy, dtype=np.float64).reshape(-1, 2)
        self.area = np.asarray(self.area, dtype=np.int64).reshape(-1)
        if self.labels is None:
            self.labels = np.full(len(self.xy), "", dtype=object)
        else:
            self.labels = np.asarray(self.labels, dtype=object).reshape(-1)
        if not (len(self.xy) == len(self.area) == len(self.labels)):
            raise ValueError(
                f"POIs fields differ in length: xy {len(self.xy)}, area {len(self.area)}, "
                f"labels {len(self.labels)}"
            )

    def __len__(self) -> int:
        return len(self.xy)

    @classmethod
    def empty(cls) -> POIs:
        return cls(np.empty((0, 2)), np.empty(0, dtype=np.int64))


@dataclass
class Tracked2D:
    """The 2D tracker's state for one camera after one frame.

    Attributes
    ----------
    labels : list of str, length m
        The tracked labels, in a fixed order for the whole take.
    xy : (m, 2) float64
        Each label's position in pixels: the matched detection, or the
        alpha-beta prediction while it coasts.
    measured : (m,) bool
        True where ``xy`` is a detection of this frame, False while coasting
        (or never found). Reconstruction uses measured points only.
    """

    labels: list[str]
    xy: np.ndarray
    measured: np.ndarray


@dataclass
class CameraView:
    """What one camera contributes to a frame's reconstruction.

    ``pois`` are all of the frame's detections; ``tracked`` is the 2D
    tracker's labelled state, or ``None`` when the camera runs unlabelled
    (the reconstructor then works from the POIs alone).
    """

    camera: str
    index: int
    timestamp: float
    pois: POIs
    tracked: Tracked2D | None = None


@dataclass
class Markers3D:
    """Reconstructed markers of one frame.

    Attributes
    ----------
    names : list of str, length m
    xyz : (m, 3) float64
        Positions in calibration units (mm by default); NaN when missing.
    residual : (m,) float64
        RMS reprojection error in pixels over the cameras used; NaN when missing.
    cameras : (m, c) bool
        Which of the calibration's c cameras were used for each marker.
    """

    names: list[str]
    xyz: np.ndarray
    residual: np.ndarray
    cameras: np.ndarray

    @property
    def n_cameras(self) -> np.ndarray:
        """(m,) int: how many cameras each marker was triangulated from."""
        return self.cameras.sum(axis=1)


@dataclass
class MarkerTable:
    """A whole take of 3D markers, as read from or written to a file.

    ``xyz`` is ``(n_frames, n_markers, 3)`` float64 with NaN for missing
    samples, in ``units``; frame i is at ``i / rate`` seconds.
    """

    names: list[str]
    xyz: np.ndarray
    rate: float
    units: str = "mm"

    @property
    def n_frames(self) -> int:
        return int(self.xyz.shape[0])
