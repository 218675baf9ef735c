"""What a reconstructor provides."""

from __future__ import annotations

from abc import ABC, abstractmethod

from openmocap.calibration.camera import Calibration
from openmocap.settings import ReconstructionSettings
from openmocap.types import CameraView, Markers3D


class Reconstructor(ABC):
    """Turns one frame's 2D observations from every camera into 3D markers."""

    def __init__(
        self, calibration: Calibration, settings: ReconstructionSettings | None = None
    ) -> None:
        self.calibration = calibration
        self.settings = settings or ReconstructionSettings()

    @abstractmethod
    def reconstruct(self, views: list[CameraView]) -> Markers3D:
        """``views[i]`` is camera ``i`` of the calibration, all of one frame.

        A labelled reconstructor reads ``view.tracked`` (every view tracks the
        same labels in the same order) and returns one marker per label, NaN
        where dropped; an unlabelled one works from ``view.pois``.
        """
