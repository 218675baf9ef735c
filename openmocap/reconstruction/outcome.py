"""Whether a run reconstructed enough to be used, and if not, the likely cause.

SPEC section 5: a run that writes no 3D point, or reconstructs fewer than
:data:`MIN_RECONSTRUCTED` of its frames, ends with one warning line naming the
likely cause (the threshold, the cameras, the calibration) and exit status 3.
"""

from __future__ import annotations

import numpy as np

from openmocap.types import CameraView, Markers3D

MIN_RECONSTRUCTED = 0.01
"""The fraction of frames with a 3D point below which a run's output is not usable."""
MIN_TRIANGULATED = 0.25
"""Of the labelled markers two cameras measured (the labelled mode), at least this fraction
must triangulate within the residual limit, else the calibration does not fit the take."""
MIN_CANDIDATES = 100
"""Labelled marker-frames measured twice needed before :data:`MIN_TRIANGULATED` is judged."""


class Outcome:
    """Tallies a run frame by frame: use it as (or inside) a core's ``on_frame`` callback.

    ``cameras`` are the take's camera names; ``seen[c]`` counts the frames in
    which camera c found a POI, ``pois[c]`` its POIs in all; ``frames`` the
    frames, ``reconstructed`` those with at least one 3D point; in the labelled mode,
    ``measured_twice`` the marker-frames two cameras' 2D trackers measured and
    ``triangulated`` those of them that became 3D points.
    """

    def __init__(self, cameras: list[str]) -> None:
        self.cameras = list(cameras)
        self.seen = np.zeros(len(cameras), np.int64)
        self.pois = np.zeros(len(cameras), np.int64)
        self.frames = 0
        self.reconstructed = 0
        self.measured_twice = 0
        self.triangulated = 0

    def __call__(self, i: int, markers: Markers3D, views: list[CameraView]) -> None:
        counts = np.fromiter((len(v.pois.xy) for v in views), np.int64, len(views))
        self.seen[: len(counts)] += counts > 0
        self.pois[: len(counts)] += counts
        self.frames += 1
        made = np.isfinite(markers.xyz).all(axis=-1)
        self.reconstructed += bool(made.any())
        if views and all(v.tracked is not None for v in views):
            measured = np.array([np.asarray(v.tracked.measured, bool) for v in views])
            twice = measured.sum(axis=0) >= 2
            if len(twice) == len(made):
                self.measured_twice += int(twice.sum())
                self.triangulated += int((twice & made).sum())

    def __add__(self, other: Outcome) -> Outcome:
        """Two parts of a take (time chunks) as one."""
        total = Outcome(self.cameras)
        for part in (self, other):
            total.seen += part.seen
            total.pois += part.pois
            total.frames += part.frames
            total.reconstructed += part.reconstructed
            total.measured_twice += part.measured_twice
            total.triangulated += part.triangulated
        return total

    def problem(self, threshold: int | None, calibration: str,
                reconstructed: int | None = None) -> str | None:
        """None when enough frames have 3D points; else one line: how many, and why.

        ``reconstructed`` overrides the tally's count (the frames of the table
        actually written, after offline steps); ``threshold`` is the detection
        threshold (None: a detector without one).
        """
        done = self.reconstructed if reconstructed is None else reconstructed
        total = max(self.frames, 1)
        if done > 0 and done >= MIN_RECONSTRUCTED * total:
            if (self.measured_twice >= MIN_CANDIDATES
                    and self.triangulated < MIN_TRIANGULATED * self.measured_twice):
                share = self.triangulated / self.measured_twice
                return (f"only {share:.0%} of the labelled markers two cameras measured "
                        f"triangulate within the residual limit: does {calibration} belong "
                        "to this take's rig?")
            return None
        what = (f"{done} of {self.frames} frames reconstructed in 3D"
                if done else "no 3D point reconstructed")
        return f"{what}: {self._cause(threshold, calibration)}"

    def _cause(self, threshold: int | None, calibration: str) -> str:
        if len(self.cameras) < 2:
            return (f"{len(self.cameras)} camera cannot triangulate (3D needs 2 or more "
                    "cameras seeing each marker)")
        seeing = [n for n, s in zip(self.cameras, self.seen, strict=True)
                  if s >= MIN_RECONSTRUCTED * max(self.frames, 1)]
        at = "" if threshold is None else f" at threshold {threshold}"
        if not seeing:
            return (f"no camera found a marker{at}: check the threshold (0 keeps every pixel, "
                    "255 none) and the blob areas (--min-area, --max-area)")
        if len(seeing) == 1:
            return (f"only {seeing[0]} found markers{at}; the others found none (check their "
                    "frames, the threshold, the blob areas)")
        per_frame = self.pois.sum() / max(self.seen.sum(), 1)
        return (f"the cameras found markers ({per_frame:.0f} per camera-frame) but none "
                f"matched across cameras: does {calibration} belong to this take's rig?")
