"""Looking again: a named marker's missing frames measured from the cameras' POIs.

The 3D tracker writes a marker only while it is sure of it; a marker that two cameras
still saw can go missing for a few frames (a merge, an ambiguous match, a track that had
to wait). Once a whole take is named (:mod:`~openmocap.labels.naming`), each named marker
is followed into its gaps from the frames on both sides, one frame at a time, as a
tracker would: its next position is predicted at constant velocity, projected into
every camera, the POI nearest the projection is taken when it is within ``search_px``
and no other marker of the frame projects near it, and the point those POIs triangulate
to is kept when it reprojects within ``max_residual_px`` and lies within ``gate`` of the
prediction. Nothing is filled in: every sample written is measured.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from openmocap.calibration.camera import Calibration
from openmocap.reconstruction.triangulation import project_points, triangulate_checked

SEARCH_PX = 4.0
"""How far from the predicted projection a marker's POI may be."""
CLAIMED_PX = 1.5
"""A POI this close to another marker's projection is that marker's."""
MAX_GAP = 30
"""Frames a marker is followed into a gap from each side, at most."""


def refind(
    xyz: np.ndarray,
    residual: np.ndarray,
    seen_by: np.ndarray,
    columns: np.ndarray,
    pois: list[list[np.ndarray]],
    calibration: Calibration,
    *,
    gate: float,
    max_residual_px: float,
    search_px: float = SEARCH_PX,
    max_gap: int = MAX_GAP,
    fits: Callable[[int, int, np.ndarray], bool] | None = None,
) -> int:
    """Measure the named markers ``columns`` of the take ``xyz`` (F, n, 3) in their gaps.

    ``residual`` (F, n) px and ``seen_by`` (F, n, C) are filled in place with ``xyz``;
    ``pois`` holds each frame's POIs (C arrays of (k, 2) px, in the calibration's camera
    order); ``gate`` is in the calibration's units; ``fits(frame, column, point)`` may
    refuse a point (the marker set's distances). Returns the samples measured.
    """
    F = len(xyz)
    found = 0
    for side in (1, -1):  # forward from the frames before a gap, back from those after
        for _ in range(max_gap):
            prev = np.roll(xyz[:, columns], side, axis=0)
            prev2 = np.roll(xyz[:, columns], 2 * side, axis=0)
            ok_prev = np.isfinite(prev).all(axis=2) & np.isfinite(prev2).all(axis=2)
            if side == 1:
                ok_prev[:2] = False
            else:
                ok_prev[F - 2:] = False
            want = ok_prev & ~np.isfinite(xyz[:, columns]).all(axis=2)  # (F, m)
            if not want.any():
                break
            f, j = np.nonzero(want)
            guess = 2 * prev[f, j] - prev2[f, j]
            got = _measure(xyz, f, columns[j], guess, pois, calibration, search_px,
                           max_residual_px, gate)
            if not got:
                break
            got = [g for g in got if fits is None or fits(g[0], g[1], g[2])]
            if not got:
                break
            for frame, col, point, res, cams in got:
                xyz[frame, col] = point
                residual[frame, col] = res
                seen_by[frame, col] = cams
            found += len(got)
    return found


def _measure(xyz, frames, cols, guess, pois, calibration, search_px, max_residual_px, gate):
    """The POIs nearest each guess's projections, triangulated; the points that pass."""
    C = len(calibration)
    pixels = np.full((C, len(frames), 2), np.nan)
    projected = project_points(calibration, guess)  # (C, N, 2)
    for frame in np.unique(frames):
        here = np.flatnonzero(frames == frame)
        others = xyz[frame]
        others = others[np.isfinite(others).all(axis=1)]
        claimed = project_points(calibration, others) if len(others) else np.empty((C, 0, 2))
        for c in range(C):
            xy = pois[frame][c]
            if len(xy) == 0:
                continue
            free = np.ones(len(xy), bool)
            if claimed.shape[1]:
                near = np.linalg.norm(xy[:, None, :] - claimed[c][None], axis=2)
                free = (near > CLAIMED_PX).all(axis=1)
            if not free.any():
                continue
            cand = xy[free]
            d = np.linalg.norm(projected[c, here][:, None, :] - cand[None], axis=2)
            best = np.argmin(d, axis=1)
            nearest = d[np.arange(len(here)), best]
            order = np.sort(d, axis=1)
            second = order[:, 1] if order.shape[1] > 1 else np.full(len(here), np.inf)
            take = (nearest <= search_px) & (second > 2 * np.maximum(nearest, 0.5))
            pixels[c, here[take]] = cand[best[take]]
    xyz_new, res, used = triangulate_checked(calibration, pixels, min_cameras=2,
                                             max_residual_px=max_residual_px)
    close = np.linalg.norm(xyz_new - guess, axis=1) <= gate
    keep = np.isfinite(xyz_new).all(axis=1) & close
    # Two markers that took the same POIs in a frame: neither is sure.
    for frame in np.unique(frames[keep]):
        same = np.flatnonzero(keep & (frames == frame))
        if len(same) > 1:
            d = np.linalg.norm(xyz_new[same][:, None] - xyz_new[same][None], axis=2)
            np.fill_diagonal(d, np.inf)
            keep[same[(d < 1e-6 * np.abs(xyz_new[same]).max() + 1e-9).any(axis=1)]] = False
    keep = np.flatnonzero(keep)
    return [(int(frames[i]), int(cols[i]), xyz_new[i], float(res[i]), used[i]) for i in keep]
