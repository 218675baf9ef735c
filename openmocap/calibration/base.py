"""What a calibrator provides."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from openmocap.calibration.camera import Calibration


class Calibrator(ABC):
    """Estimates the rig's camera models from 2D observations."""

    @abstractmethod
    def calibrate(
        self, observations: np.ndarray, names: list[str], sizes: list[tuple[int, int]]
    ) -> Calibration:
        """``observations`` is ``(n_cameras, n_points, 2)`` pixels, NaN where a camera
        did not see a point; ``names`` and ``sizes`` describe the cameras."""
