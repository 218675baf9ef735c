"""What a POI detector and a 2D tracker provide."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING

import numpy as np

from openmocap.settings import DetectionSettings, TrackingSettings
from openmocap.types import POIs, Tracked2D

if TYPE_CHECKING:
    from openmocap.types import Frame

DETECT_BATCH = 8
"""Frames a camera's thread reads ahead from a source that is not live and hands to
:meth:`Detector.detect_many` at once."""


class Detector(ABC):
    """Finds the points of interest (marker images) in one grayscale frame.

    Construct with the detection settings; a researcher's subclass may ignore
    them. ``detect`` must not keep state between frames.
    """

    def __init__(self, settings: DetectionSettings | None = None) -> None:
        self.settings = settings or DetectionSettings()

    @abstractmethod
    def detect(self, image: np.ndarray) -> POIs:
        """``(height, width)`` uint8 image -> the POIs found in it (sub-pixel, pixels)."""

    def detect_many(self, images: list[np.ndarray]) -> list[POIs]:
        """:meth:`detect` of each of one camera's frames, in order. A subclass may do them
        in one call: a compiled detector that lets go of Python's lock once for all of
        them leaves it to the other threads for longer."""
        return [self.detect(image) for image in images]

    def detect_frames(self, frames: list[Frame]) -> list[POIs]:
        """The POIs of each of one camera's frames, in order: :meth:`detect_many` of their
        images. A detector that can work on what a frame holds (the runs of a sparse
        frame) without its image overrides this."""
        return self.detect_many([frame.image for frame in frames])


class Tracker2D(ABC):
    """Keeps labelled POIs' identities from frame to frame in one camera."""

    def __init__(
        self, settings: TrackingSettings | None = None, image_size: tuple[int, int] = (640, 480)
    ) -> None:
        self.settings = settings or TrackingSettings()
        self.image_size = image_size

    @abstractmethod
    def start(self, labels: list[str], xy: np.ndarray, dt: float) -> None:
        """Begin tracking ``labels`` at positions ``xy`` ``(m, 2)`` pixels; NaN rows
        are labels this camera does not see yet. ``dt`` is the frame period in seconds."""

    @abstractmethod
    def update(self, pois: POIs) -> Tracked2D:
        """Match this frame's detections to the labels; return every label's state."""

    def correct(self, index: np.ndarray, xy: np.ndarray, measured: bool) -> None:
        """Move labels ``index`` to ``xy`` ``(k, 2)`` px, as the 3D result says they are.

        ``measured``: ``xy`` is a detection of this frame (restart the label's
        filter there), else a projection to coast from. Called after
        :meth:`update` when ``tracking.feedback`` is on; a tracker that
        cannot be corrected raises, and the core then runs without feedback.
        """
        raise NotImplementedError(f"{type(self).__name__} does not take 3D feedback")
