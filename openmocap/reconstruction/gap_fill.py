"""Filling short gaps in marker trajectories, offline, and saying which samples were filled.

A gap is a run of missing frames with a measured sample on each side (the
ends of a take are never extrapolated). A gap of up to ``max_gap`` frames
is filled, by the first method that applies:

- **rigid** (Vicon Nexus' "rigid body fill"): three or more donor markers
  on the same rigid segment were seen all through the gap. In each filled
  frame the rigid motion of the donors since the frame before the gap is
  applied to the marker's position there, and likewise back from the frame
  after it; the two estimates are blended linearly across the gap, so the
  fill meets both ends.
- **pattern** ("pattern fill"): one or two such donors. The marker keeps
  its offset from the best donor (the one whose distance to it varied
  least), the offset blended linearly from the one before the gap to the
  one after it.
- **spline**: none. A cubic spline through up to ``context`` measured
  samples on each side (linear when a side has a single sample).

Donors are markers whose distance to the gap's marker varied by at most
``rigid_mm`` (standard deviation) over at least ``min_overlap`` frames
where both were measured.

The filled samples are returned with a mask and a list of the gaps, so a
writer can flag them (residual -1 in C3D; a sidecar file beside a TRC):
filled samples are never silently mixed with measured ones.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

from openmocap.reconstruction.rigid import rigid_fit

METHODS = ("rigid", "pattern", "spline")


@dataclass
class Gap:
    """One filled gap: marker column, first and last filled frame (0-based), method."""

    marker: int
    first: int
    last: int
    method: str


@dataclass
class Filled:
    """The result of :func:`fill_gaps`: ``xyz`` (F, M, 3) with the gaps filled, ``mask``
    (F, M) True where a sample was filled, and the list of gaps filled."""

    xyz: np.ndarray
    mask: np.ndarray
    gaps: list[Gap] = field(default_factory=list)


def fill_gaps(
    xyz: np.ndarray,
    max_gap: int,
    *,
    rigid_mm: float = 3.0,
    min_overlap: int = 10,
    context: int = 10,
) -> Filled:
    """Fill the gaps of up to ``max_gap`` frames of every marker.

    Parameters
    ----------
    xyz : (F, M, 3) float64
        Marker positions (NaN where missing), mm.
    max_gap : longest gap filled, frames (at least 1).
    rigid_mm : a donor's distance to the marker varies by at most this (std), mm.
    min_overlap : frames a donor and the marker must share to judge that.
    context : measured samples on each side a spline goes through.
    """
    if max_gap < 1:
        raise ValueError(f"max_gap must be at least 1 frame, got {max_gap}")
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise ValueError(f"xyz must have shape (F, M, 3), got {xyz.shape}")
    seen = np.isfinite(xyz).all(axis=2)
    out = xyz.copy()
    mask = np.zeros(seen.shape, bool)
    gaps: list[Gap] = []
    spread = _distance_spread(xyz, seen, min_overlap)
    for m in range(xyz.shape[1]):
        for first, last in _gaps(seen[:, m], max_gap):
            before, after = first - 1, last + 1
            donors = _donors(spread[m], seen, m, before, after, rigid_mm)
            if len(donors) >= 3 and not _collinear(xyz[before, donors]):
                fill, method = _rigid_fill(xyz, m, donors, before, after), "rigid"
            elif len(donors):
                fill, method = _pattern_fill(xyz, m, donors[0], before, after), "pattern"
            else:
                fill, method = _spline_fill(xyz[:, m], seen[:, m], first, last, context), "spline"
            out[first : last + 1, m] = fill
            mask[first : last + 1, m] = True
            gaps.append(Gap(m, first, last, method))
    return Filled(out, mask, gaps)


def _gaps(seen: np.ndarray, max_gap: int) -> list[tuple[int, int]]:
    """(first, last) missing frames of each interior gap no longer than ``max_gap``."""
    frames = np.flatnonzero(seen)
    if len(frames) < 2:
        return []
    step = np.diff(frames)
    inner = np.flatnonzero((step > 1) & (step - 1 <= max_gap))
    return [(int(frames[i] + 1), int(frames[i + 1] - 1)) for i in inner]


def _distance_spread(xyz: np.ndarray, seen: np.ndarray, min_overlap: int) -> np.ndarray:
    """(M, M) standard deviation of each pair's distance over the frames both were seen
    (inf where they shared fewer than ``min_overlap``)."""
    M = xyz.shape[1]
    total = np.zeros((M, M))
    total2 = np.zeros((M, M))
    count = np.zeros((M, M))
    for f in range(len(xyz)):
        idx = np.flatnonzero(seen[f])
        if len(idx) < 2:
            continue
        p = xyz[f, idx]
        d = np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(axis=2))
        ix = np.ix_(idx, idx)
        total[ix] += d
        total2[ix] += d * d
        count[ix] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / count
        spread = np.sqrt(np.maximum(total2 / count - mean * mean, 0.0))
    spread[count < min_overlap] = np.inf
    np.fill_diagonal(spread, np.inf)
    return spread


def _donors(spread_m: np.ndarray, seen: np.ndarray, m: int, before: int, after: int,
            rigid_mm: float) -> np.ndarray:
    """Rigid partners of marker ``m`` seen in every frame from ``before`` to ``after``,
    steadiest first."""
    present = seen[before : after + 1].all(axis=0)
    present[m] = False
    candidates = np.flatnonzero(present & (spread_m <= rigid_mm))
    return candidates[np.argsort(spread_m[candidates])]


def _collinear(points: np.ndarray) -> bool:
    s = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return bool(s[1] <= 0.05 * s[0])


def _rigid_fill(xyz: np.ndarray, m: int, donors: np.ndarray, before: int, after: int
                ) -> np.ndarray:
    frames = np.arange(before + 1, after)
    from_before = _carry(xyz[before, donors], xyz[frames][:, donors], xyz[before, m])
    from_after = _carry(xyz[after, donors], xyz[frames][:, donors], xyz[after, m])
    w = ((frames - before) / (after - before))[:, None]
    return (1.0 - w) * from_before + w * from_after


def _carry(ref: np.ndarray, now: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Move ``point`` (3,) by the rigid motion taking donors ``ref`` (k, 3) to each frame's
    ``now`` (L, k, 3): (L, 3)."""
    R, t, _ = rigid_fit(np.broadcast_to(ref, now.shape), now)
    return np.einsum("lij,j->li", R, point) + t


def _pattern_fill(xyz: np.ndarray, m: int, donor: int, before: int, after: int) -> np.ndarray:
    frames = np.arange(before + 1, after)
    start = xyz[before, m] - xyz[before, donor]
    end = xyz[after, m] - xyz[after, donor]
    w = ((frames - before) / (after - before))[:, None]
    return xyz[frames, donor] + (1.0 - w) * start + w * end


def _spline_fill(track: np.ndarray, seen: np.ndarray, first: int, last: int, context: int
                 ) -> np.ndarray:
    frames = np.flatnonzero(seen)
    left = frames[frames < first][-context:]
    right = frames[frames > last][:context]
    known = np.concatenate([left, right])
    wanted = np.arange(first, last + 1)
    if len(left) < 2 or len(right) < 2:
        return np.stack([np.interp(wanted, known, track[known, i]) for i in range(3)], axis=1)
    return CubicSpline(known, track[known], axis=0)(wanted)


def gaps_csv(gaps: list[Gap], names: list[str]) -> str:
    """The sidecar text beside a TRC: one line per filled gap, frames numbered as in the TRC
    (from 1): ``marker,first_frame,last_frame,frames,method``."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["marker", "first_frame", "last_frame", "frames", "method"])
    for g in gaps:
        writer.writerow([names[g.marker], g.first + 1, g.last + 1, g.last - g.first + 1,
                         g.method])
    return out.getvalue()


def read_gaps_csv(path: str | Path) -> list[tuple[str, int, int, str]]:
    """The gaps listed in a sidecar: (marker, first frame, last frame, method), frames from 1."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return [(r["marker"], int(r["first_frame"]), int(r["last_frame"]), r["method"])
            for r in rows]
