"""Per-camera 2D tracking of labelled POIs with alpha-beta filters (thesis section 3.6).

Each label carries a position and a velocity in pixels. Every frame, for all
labels at once (state arrays ``(m, 2)``):

- predict (eq. 3.20-3.21): ``x_p = x_s + dt * v_s``, ``v_p = v_s``;
- match: labels and detections are paired by one global assignment
  (``scipy.optimize.linear_sum_assignment``) minimising the sum of squared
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
from scipy.optimize import linear_sum_assignment

from openmocap.settings import TrackingSettings
from openmocap.tracking.base import Tracker2D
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
        alpha, beta, dt = self.settings.alpha, self.settings.beta, self._dt
        moving = self._coasting < self._hold_frames
        predicted = self._x + dt * self._v * moving[:, None]
        label, detection = self._match(predicted, pois.xy)

        measured = np.zeros(len(self.labels), dtype=bool)
        measured[label] = True
        x_m = pois.xy[detection]
        xy = predicted.copy()
        xy[label] = x_m
        residual = x_m - predicted[label]
        restart = ~moving[label]
        x_new = np.where(restart[:, None], x_m, predicted[label] + alpha * residual)
        v_new = np.where(restart[:, None], 0.0, self._v[label] + (beta / dt) * residual)

        self._x = predicted
        self._x[label] = x_new
        self._v[label] = v_new
        self._coasting += 1
        self._coasting[label] = 0
        # Entering the hold: forget the velocity it would otherwise keep on flying with.
        self._v[self._coasting >= self._hold_frames] = 0.0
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

    def _match(self, predicted: np.ndarray, detections: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Label and detection indices of the gated minimum-cost assignment."""
        live = np.flatnonzero(self._live)
        if len(live) == 0 or len(detections) == 0:
            return np.empty(0, dtype=np.intp), np.empty(0, dtype=np.intp)
        p = predicted[live]
        cost = ((p[:, None, 0] - detections[None, :, 0]) ** 2
                + (p[:, None, 1] - detections[None, :, 1]) ** 2)
        gate2 = self.gate * self.gate
        inside = cost <= gate2
        per_label = inside.sum(axis=1)
        per_detection = inside.sum(axis=0)
        # A label with one candidate that no other label wants takes it: the assignment
        # splits there, and only the contested rest goes to the solver.
        only = inside.argmax(axis=1)
        alone = (per_label == 1) & (per_detection[only] == 1)
        label, detection = np.flatnonzero(alone), only[alone]
        rows = np.flatnonzero((per_label > 0) & ~alone)
        if len(rows):
            cols = np.flatnonzero(inside[rows].any(axis=0))
            sub = inside[rows][:, cols]
            k = len(rows)
            # Each label may take its own "unmatched" column at the cost of the gate squared;
            # a pair outside the gate costs more than leaving all k labels unmatched.
            forbidden = gate2 * (k + 1)
            full = np.full((k, len(cols) + k), forbidden)
            full[:, : len(cols)] = np.where(sub, cost[rows][:, cols], forbidden)
            full[np.arange(k), len(cols) + np.arange(k)] = gate2
            r, c = linear_sum_assignment(full)
            real = c < len(cols)
            r, c = r[real], c[real]
            keep = sub[r, c]
            label = np.concatenate([label, rows[r[keep]]])
            detection = np.concatenate([detection, cols[c[keep]]])
        return live[label], detection
