"""Generic cameras through OpenCV (``opencv:N``): UVC webcams and anything else
``cv2.VideoCapture`` opens, as 8-bit grayscale frames time-stamped on arrival."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

import cv2
import numpy as np

from openmocap.cameras.base import Camera
from openmocap.errors import InputError
from openmocap.types import Frame

DEFAULT_RATE = 30.0
"""Assumed when the backend reports no frame rate."""


class CameraLost(OSError):
    """A live camera stopped delivering frames (unplugged, or its driver failed)."""


def to_gray8(image: np.ndarray) -> np.ndarray:
    """``(h, w)`` uint8 from a gray, BGR or BGRA image of 8 or 16 bits."""
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3:
        if image.shape[2] not in (3, 4):
            raise ValueError(f"cannot convert a {image.shape[2]}-channel image to gray")
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code)
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"unsupported frame: shape {image.shape}, dtype {image.dtype}")
    return np.ascontiguousarray(image)


def parse_index(spec: str) -> int:
    """``"opencv:N"`` -> N; raises InputError for anything else."""
    kind, _, index = spec.partition(":")
    if kind != "opencv" or not index.isdigit():
        raise InputError("--source", f"expected opencv:N (N a camera index), got {spec!r}")
    return int(index)


@contextmanager
def _quiet_opencv() -> Iterator[None]:
    """OpenCV's backends log every failed probe; our one-line error says it better."""
    logging = cv2.utils.logging
    level = logging.getLogLevel()
    logging.setLogLevel(logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        logging.setLogLevel(level)


class OpenCVCamera(Camera):
    """A camera (or a video file, for tests) through ``cv2.VideoCapture``.

    Parameters
    ----------
    source : camera index (``opencv:N``), or a video file / URL.
    name : the camera's name in the take.
    size : requested (width, height); the backend may choose another, and
        :attr:`size` is what it delivers.
    rate : requested frames per second; :attr:`rate` is what the backend reports
        (``DEFAULT_RATE`` when it reports nothing).
    exposure : manual exposure in the backend's units (V4L2: 100 µs steps;
        DirectShow: log2 seconds); None keeps automatic exposure.
    api : an OpenCV backend (``cv2.CAP_V4L2``, ``cv2.CAP_DSHOW`` ...), default any.
    epoch : ``time.perf_counter()`` value that timestamps count from (share one
        across a rig); default the time of :meth:`open`.

    Frames are converted to 8-bit grayscale; ``timestamp`` is the arrival time.
    :attr:`applied` says which requested settings the backend accepted. A
    camera index that does not open raises InputError; a camera that stops
    delivering raises :class:`CameraLost`; a file source ends with None.
    """

    def __init__(self, source: int | str, *, name: str = "cam0",
                 size: tuple[int, int] | None = None, rate: float | None = None,
                 exposure: float | None = None, api: int = cv2.CAP_ANY,
                 epoch: float | None = None) -> None:
        self.source = source
        self.name = name
        self.requested = {"size": size, "rate": rate, "exposure": exposure}
        self.size = size or (0, 0)
        self.rate = float(rate or DEFAULT_RATE)
        self.api = api
        self.epoch = epoch
        self.applied: dict[str, bool] = {}
        self._capture: cv2.VideoCapture | None = None
        self._index = 0

    @property
    def where(self) -> str:
        return f"opencv:{self.source}" if isinstance(self.source, int) else str(self.source)

    def open(self) -> None:
        with _quiet_opencv():
            capture = cv2.VideoCapture(self.source, self.api)
        if not capture.isOpened():
            capture.release()
            problem = ("no camera at this index (OpenCV cannot open it)"
                       if isinstance(self.source, int) else "OpenCV cannot open this source")
            raise InputError(self.where, problem)
        size, rate, exposure = (self.requested[k] for k in ("size", "rate", "exposure"))
        if size is not None:
            width_ok = capture.set(cv2.CAP_PROP_FRAME_WIDTH, size[0])
            height_ok = capture.set(cv2.CAP_PROP_FRAME_HEIGHT, size[1])
            self.applied["size"] = bool(width_ok and height_ok)
        if rate is not None:
            self.applied["rate"] = bool(capture.set(cv2.CAP_PROP_FPS, rate))
        if exposure is not None:
            # V4L2 takes 1 for manual exposure, DirectShow 0.25; try both.
            manual = capture.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1) or capture.set(
                cv2.CAP_PROP_AUTO_EXPOSURE, 0.25)
            self.applied["exposure"] = bool(manual) and bool(
                capture.set(cv2.CAP_PROP_EXPOSURE, exposure))
        width = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if width > 0 and height > 0:
            self.size = (width, height)
        reported = capture.get(cv2.CAP_PROP_FPS)
        if reported and np.isfinite(reported) and 0 < reported < 10000:
            self.rate = float(reported)
        self._capture = capture
        self._index = 0
        if self.epoch is None:
            self.epoch = time.perf_counter()

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None

    def grab(self) -> Frame | None:
        if self._capture is None:
            self.open()
        assert self._capture is not None
        ok, image = self._capture.read()
        arrival = time.perf_counter() - (self.epoch or 0.0)
        if not ok or image is None:
            if isinstance(self.source, int):
                raise CameraLost(f"{self.where}: the camera stopped delivering frames")
            return None
        gray = to_gray8(image)
        self.size = (gray.shape[1], gray.shape[0])
        frame = Frame(self.name, self._index, arrival, gray)
        self._index += 1
        return frame
