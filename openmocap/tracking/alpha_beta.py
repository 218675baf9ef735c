"""Per-camera 2D tracking of labelled POIs with alpha-beta filters (thesis section 3.6).

Each label carries a position and a velocity in pixels. Every frame, for all
labels at once (state arrays ``(m, 2)``):

- predict (eq. 3.20-3.21): ``x_p = x_s + dt * v_s``, ``v_p = v_s``;
- match: labels and detections are paired by one global assignment
  (:func:`~openmocap.tracking.gating.gated_pairs`) minimising the sum of squared
  distances from the predictions, where a pair farther apart than the gate
  (``TrackingSettings.gate_px``) is not allowed and leaving a label unmatched
  costs the gate squared. Unlike the original's per-label nearest-neighbour
  search, one detection can never be claimed by two labels;
- correct (eq. 3.22-3.24): ``r = x_m - x_p``, ``x_s = x_p + alpha r``,
  ``v_s = v_p + (beta / dt) r``; an unmatched label coasts on ``x_p``, ``v_p``.

A label that coasts for longer than ``hold_after`` seconds (0.5 s by default;
at least one frame) stops moving with its last velocity and holds its position, so that a marker
hidden for a while is looked for where it was last seen instead of flying off;
when it is found again its filter restarts from that detection with zero
velocity. Labels whose starting position is NaN (this camera did not see them
in the first frame) are never matched and stay unmeasured.

The reported position of a matched label is its detection (what reconstruction
should use); of a coasting label, the prediction. :meth:`AlphaBetaTracker.correct`
takes the 3D feedback (a label moved to where the rig says it is).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from openmocap.settings import TrackingSettings
from openmocap.tracking.base import Tracker2D
from openmocap.tracking.gating import gated_pairs
from openmocap.types import POIs, Tracked2D


class AlphaBetaTracker(Tracker2D):
    """Alpha-beta filters for the labelled POIs of one camera, with global matching.

    Parameters
    ----------
    settings : TrackingSettings
        ``alpha``, ``beta`` and the gate (percent of the image diagonal).
    image_size : (width, height) px
    hold_after : float
        Seconds of coasting after which a label holds its position instead of
        moving on with its last velocity.
    """

    def __init__(
        self,
        settings: TrackingSettings | None = None,
        image_size: tuple[int, int] = (640, 480),
        *,
        hold_after: float = 0.5,
    ) -> None:
        super().__init__(settings, image_size)
        if hold_after < 0:
            raise ValueError(f"hold_after must be >= 0 seconds, got {hold_after}")
        self.hold_after = hold_after
        self.gate = self.settings.gate_px(*image_size)
        self.labels: list[str] = []
        self._x = np.empty((0, 2))
        self._v = np.empty((0, 2))
        self._coasting = np.empty(0, dtype=np.int64)
        self._live = np.empty(0, dtype=bool)
        self._dt = 1.0
        self._hold_frames = 0

    @property
    def position(self) -> np.ndarray:
        """(m, 2) px: the filters' smoothed positions (NaN for labels never seen)."""
        return self._x.copy()

    @property
    def velocity(self) -> np.ndarray:
        """(m, 2) px/s: the filters' smoothed velocities."""
        return self._v.copy()

    @property
    def coasting_frames(self) -> np.ndarray:
        """(m,) int: frames since each label was last matched."""
        return self._coasting.copy()

    def start(self, labels: list[str], xy: np.ndarray, dt: float) -> None:
        xy = np.asarray(xy, dtype=np.float64)
        if xy.shape != (len(labels), 2):
            raise ValueError(f"xy must be ({len(labels)}, 2) for {len(labels)} labels, "
                             f"got shape {xy.shape}")
        if not dt > 0:
            raise ValueError(f"dt must be a positive frame period in seconds, got {dt}")
        self.labels = list(labels)
        self._x = xy.copy()
        self._v = np.zeros_like(self._x)
        self._live = np.isfinite(xy).all(axis=1)
        self._x[~self._live] = np.nan
        self._coasting = np.zeros(len(labels), dtype=np.int64)
        self._dt = float(dt)
        # The frame right after a detection is always predicted with the velocity.
        self._hold_frames = max(1, math.ceil(self.hold_after / self._dt - 1e-9))

    def update(self, pois: POIs) -> Tracked2D:
        predicted, targets = _predict(self._x, self._v, self._coasting, self._live,
                                      self._hold_frames, self._dt)
        label, detection = gated_pairs(targets, pois.xy, self.gate, miss=self.gate * self.gate)
        xy, measured = _correct(
            self._x, self._v, self._coasting, predicted, label, detection,
            np.ascontiguousarray(pois.xy, dtype=np.float64), self.settings.alpha,
            self.settings.beta, self._dt, self._hold_frames,
        )
        return Tracked2D(list(self.labels), xy, measured)

    def correct(self, index: np.ndarray, xy: np.ndarray, measured: bool) -> None:
        """Restart labels ``index`` at ``xy`` ``(k, 2)`` px with zero velocity (3D feedback).

        A detection (``measured``) starts the filter afresh; a projection (not
        ``measured``) holds there until a detection comes within the gate. A
        label this camera never saw becomes tracked from there.
        """
        index = np.asarray(index, dtype=np.intp).reshape(-1)
        xy = np.asarray(xy, dtype=np.float64)
        if xy.shape != (len(index), 2):
            raise ValueError(f"xy must be ({len(index)}, 2), got shape {xy.shape}")
        self._x[index] = xy
        self._v[index] = 0.0
        self._live[index] = True
        self._coasting[index] = 0 if measured else self._hold_frames


@njit(cache=True, nogil=True)
def _predict(x, v, coasting, live, hold_frames, dt):
    """Eq. 3.20-3.21 for every label: (predicted (m, 2), the same with NaN where not live)."""
    predicted = np.empty_like(x)
    targets = np.empty_like(x)
    for i in range(x.shape[0]):
        moving = 1.0 if coasting[i] < hold_frames else 0.0
        for k in range(2):
            predicted[i, k] = x[i, k] + dt * v[i, k] * moving
            targets[i, k] = predicted[i, k] if live[i] else np.nan
    return predicted, targets


@njit(cache=True, nogil=True)
def _correct(x, v, coasting, predicted, label, detection, detections, alpha, beta, dt,
             hold_frames):
    """Eq. 3.22-3.24 for the matched labels, coasting for the rest; updates ``x``, ``v``
    and ``coasting`` in place and returns the reported (m, 2) positions and (m,) measured."""
    xy = predicted.copy()
    measured = np.zeros(x.shape[0], dtype=np.bool_)
    x[:] = predicted
    for k in range(label.shape[0]):
        i, j = label[k], detection[k]
        restart = coasting[i] >= hold_frames
        measured[i] = True
        for d in range(2):
            x_m = detections[j, d]
            xy[i, d] = x_m
            residual = x_m - predicted[i, d]
            if restart:
                x[i, d] = x_m
                v[i, d] = 0.0
            else:
                x[i, d] = predicted[i, d] + alpha * residual
                v[i, d] = v[i, d] + (beta / dt) * residual
    for i in range(x.shape[0]):
        coasting[i] = 0 if measured[i] else coasting[i] + 1
        if coasting[i] >= hold_frames:
            # Entering the hold: forget the velocity it would otherwise keep on flying with.
            v[i, 0] = 0.0
            v[i, 1] = 0.0
    return xy, measured
