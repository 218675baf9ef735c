"""The default reconstructor: linear triangulation of each label's measured points."""

from __future__ import annotations

import numpy as np

from openmocap.calibration.camera import Calibration
from openmocap.reconstruction.base import Reconstructor
from openmocap.reconstruction.triangulation import (
    CameraArrays,
    reprojection_residual,
    triangulate,
    undistort_points,
)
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
        method: str = "eigh",
    ) -> None:
        super().__init__(calibration, settings)
        self.retry = retry
        self.method = method
        self._rig = CameraArrays.of(calibration)
        self._extrinsics = self._rig.extrinsics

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
        normalised = undistort_points(self._rig, pixels)
        xyz, residual, used = self._solve(normalised, pixels)

        limit = self.settings.max_residual_px
        bad = ~(residual <= limit) & used.any(axis=1)
        if self.retry and bad.any():
            self._retry(np.flatnonzero(bad), normalised, pixels, xyz, residual, used)
            bad = ~(residual <= limit) & used.any(axis=1)
        xyz[bad] = np.nan
        residual[bad] = np.nan
        used[bad] = False
        return Markers3D(labels, xyz, residual, used)

    def _solve(
        self, normalised: np.ndarray, pixels: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Triangulate ``(C, N, 2)`` observations: xyz (N, 3), residual (N,), used (N, C)."""
        xyz = triangulate(
            normalised, self._extrinsics, min_cameras=self.settings.min_cameras,
            method=self.method,
        )
        used = np.isfinite(normalised).all(axis=2).T & np.isfinite(xyz).all(axis=1)[:, None]
        return xyz, reprojection_residual(self._rig, xyz, pixels, used), used

    def _retry(
        self,
        bad: np.ndarray,
        normalised: np.ndarray,
        pixels: np.ndarray,
        xyz: np.ndarray,
        residual: np.ndarray,
        used: np.ndarray,
    ) -> None:
        """Leave-one-camera-out for the markers ``bad``; updates the outputs in place."""
        n_cams = len(self._rig)
        bad = bad[used[bad].sum(axis=1) > self.settings.min_cameras]
        if len(bad) == 0:
            return
        # Candidate j of marker i: camera j blanked. Stacked along the point axis, j major.
        leave_out = np.eye(n_cams, dtype=bool)[:, :, None]  # (j, C, 1)
        sub_norm = np.where(leave_out[..., None], np.nan, normalised[None, :, bad])
        sub_pix = np.where(leave_out[..., None], np.nan, pixels[None, :, bad])
        sub_norm = sub_norm.transpose(1, 0, 2, 3).reshape(n_cams, -1, 2)
        sub_pix = sub_pix.transpose(1, 0, 2, 3).reshape(n_cams, -1, 2)
        cand_xyz, cand_res, cand_used = self._solve(sub_norm, sub_pix)
        cand_res = cand_res.reshape(n_cams, len(bad))
        # Leaving out a camera the marker did not use changes nothing: not a candidate.
        cand_res[~used[bad].T] = np.inf
        cand_res[np.isnan(cand_res)] = np.inf
        best = np.argmin(cand_res, axis=0)
        pick = best * len(bad) + np.arange(len(bad))
        better = cand_res[best, np.arange(len(bad))] < residual[bad]
        keep = bad[better]
        pick = pick[better]
        xyz[keep] = cand_xyz[pick]
        residual[keep] = cand_res.ravel()[pick]
        used[keep] = cand_used[pick]
