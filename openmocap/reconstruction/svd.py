"""The default reconstructor: linear triangulation of each label's measured points."""

from __future__ import annotations

import numpy as np

from openmocap.calibration.camera import Calibration
from openmocap.reconstruction.base import Reconstructor
from openmocap.reconstruction.triangulation import CameraArrays, triangulate_checked
from openmocap.settings import ReconstructionSettings
from openmocap.types import CameraView, Markers3D, Tracked2D


class SVDReconstructor(Reconstructor):
    """Triangulates every label from the cameras that measured it this frame.

    A marker needs ``settings.min_cameras`` cameras, and is dropped (NaN) when
    its RMS reprojection error exceeds ``settings.max_residual_px``. Before
    dropping a marker seen by more than ``min_cameras`` cameras, it is
    triangulated again leaving out each of its cameras in turn, and the best
    of those is kept if it passes (``retry=False`` turns this off). One camera
    at most is left out per marker.
    """

    name = "svd"

    def __init__(
        self,
        calibration: Calibration,
        settings: ReconstructionSettings | None = None,
        *,
        retry: bool = True,
    ) -> None:
        super().__init__(calibration, settings)
        self.retry = retry
        self._rig = CameraArrays.of(calibration)

    def reconstruct(self, views: list[CameraView]) -> Markers3D:
        if any(v.tracked is None for v in views):
            raise ValueError("SVDReconstructor needs labelled views (view.tracked)")
        return self.reconstruct_tracked([v.tracked for v in views])  # type: ignore[misc]

    def reconstruct_tracked(self, views: list[Tracked2D]) -> Markers3D:
        """The labels of every camera's 2D tracker, triangulated."""
        if len(views) != len(self._rig):
            raise ValueError(
                f"expected one view per calibrated camera ({len(self._rig)}), got {len(views)}"
            )
        labels = list(views[0].labels)
        for i, view in enumerate(views[1:], start=1):
            if list(view.labels) != labels:
                raise ValueError(f"view {i} tracks other labels than view 0")
        pixels = np.stack(
            [np.where(np.asarray(v.measured, dtype=bool)[:, None], v.xy, np.nan) for v in views]
        ).reshape(len(views), len(labels), 2)
        xyz, residual, used = triangulate_checked(
            self._rig, pixels, min_cameras=self.settings.min_cameras,
            max_residual_px=self.settings.max_residual_px, retry=self.retry,
        )
        return Markers3D(labels, xyz, residual, used)
