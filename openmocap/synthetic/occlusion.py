"""Which markers the body hides from a camera.

Two body models:

- With a skeleton (BVH motion), the body is a capsule of ``radius`` mm around
  every bone. A marker is hidden when the straight line from the camera
  centre to it passes within ``radius`` of a bone. Bones that touch the
  marker's own joint are left out (the marker sits on their axis), and so is
  any capsule that contains the marker.
- Without one (C3D, TRC), the body is a vertical cylinder around the frame's
  marker centroid, as tall as the markers' vertical extent, whose radius puts
  the marker on its surface. A marker is hidden when the line to the camera
  runs inside that cylinder for more than ``margin`` mm, i.e. when it faces
  away from the camera and no cap lets the line out first.
"""

from __future__ import annotations

import numpy as np


def hidden_by_capsules(
    camera_center: np.ndarray,
    markers: np.ndarray,
    bones: np.ndarray,
    radius: float = 60.0,
    max_pairs: int = 250_000,
) -> np.ndarray:
    """Markers hidden by capsules around the bones.

    Parameters
    ----------
    camera_center : (3,) float64, mm
    markers : (F, M, 3) float64, mm (NaN where missing)
    bones : (B, 2) int64 marker index pairs
    radius : capsule radius, mm

    Returns
    -------
    (F, M) bool, True where hidden; False for missing markers.
    """
    markers = np.asarray(markers, dtype=np.float64)
    n_frames, n_markers, _ = markers.shape
    bones = np.asarray(bones, dtype=np.int64).reshape(-1, 2)
    hidden = np.zeros((n_frames, n_markers), bool)
    if len(bones) == 0 or n_markers == 0:
        return hidden
    own = (bones[None, :, 0] == np.arange(n_markers)[:, None]) | (
        bones[None, :, 1] == np.arange(n_markers)[:, None]
    )
    chunk = max(1, max_pairs // (n_markers * len(bones)))
    c = np.asarray(camera_center, dtype=np.float64)
    for start in range(0, n_frames, chunk):
        p = markers[start : start + chunk]
        a = p[:, bones[:, 0]]
        b = p[:, bones[:, 1]]
        ray = segment_distance(c, p[:, :, None], a[:, None], b[:, None])
        inside = point_segment_distance(p[:, :, None], a[:, None], b[:, None]) < radius
        blocked = (ray < radius) & ~inside & ~own
        hidden[start : start + chunk] = blocked.any(axis=-1)
    return hidden


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points ``p`` to segments ``a``-``b`` (``(..., 3)``, broadcast) -> ``(...)``."""
    ab = b - a
    denom = np.einsum("...i,...i->...", ab, ab)
    t = np.einsum("...i,...i->...", p - a, ab) / np.where(denom > 0, denom, 1.0)
    t = np.clip(np.where(denom > 0, t, 0.0), 0.0, 1.0)
    return np.linalg.norm(a + t[..., None] * ab - p, axis=-1)


def segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Shortest distance between segments ``p0``-``p1`` and ``q0``-``q1``.

    All ``(..., 3)``, broadcast together; returns ``(...)``. Degenerate
    (zero-length) segments are handled as points.
    """
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    f = np.einsum("...i,...i->...", d2, r)
    c = np.einsum("...i,...i->...", d1, r)
    b = np.einsum("...i,...i->...", d1, d2)
    a, e, f, c, b = np.broadcast_arrays(a, e, f, c, b)
    tiny = 1e-12
    point_p, point_q = a <= tiny, e <= tiny
    safe_a = np.where(point_p, 1.0, a)
    safe_e = np.where(point_q, 1.0, e)
    denom = a * e - b * b
    parallel = denom <= tiny * a * e
    s = np.where(parallel, 0.0, np.clip((b * f - c * e) / np.where(parallel, 1.0, denom), 0, 1))
    t = (b * s + f) / safe_e
    s = np.where(t < 0.0, np.clip(-c / safe_a, 0, 1),
                 np.where(t > 1.0, np.clip((b - c) / safe_a, 0, 1), s))
    t = np.clip(t, 0.0, 1.0)
    s = np.where(point_p, 0.0, np.where(point_q, np.clip(-c / safe_a, 0, 1), s))
    t = np.where(point_q, 0.0, np.where(point_p, np.clip(f / safe_e, 0, 1), t))
    closest = (p0 + s[..., None] * d1) - (q0 + t[..., None] * d2)
    return np.linalg.norm(closest, axis=-1)


def hidden_by_cylinder(
    camera_center: np.ndarray, markers: np.ndarray, margin: float = 10.0
) -> np.ndarray:
    """Markers hidden by an approximate body: a vertical cylinder with the marker on its surface.

    Parameters
    ----------
    camera_center : (3,) float64, mm
    markers : (F, M, 3) float64, mm, Z up (NaN where missing)
    margin : how far (mm) the line to the camera must run inside the body to hide the marker

    Returns
    -------
    (F, M) bool, True where hidden; False for missing markers.
    """
    markers = np.asarray(markers, dtype=np.float64)
    valid = np.isfinite(markers).all(axis=-1)
    if not valid.any():
        return np.zeros(valid.shape, bool)
    masked = np.where(valid[..., None], markers, np.nan)
    counts = valid.sum(axis=1)
    good = counts > 0
    centroid = np.zeros((len(markers), 2))
    z_low = np.zeros(len(markers))
    z_high = np.zeros(len(markers))
    centroid[good] = np.nanmean(masked[good, :, :2], axis=1)
    z_low[good] = np.nanmin(masked[good, :, 2], axis=1)
    z_high[good] = np.nanmax(masked[good, :, 2], axis=1)
    p = np.where(valid[..., None], markers, 0.0)
    d = np.asarray(camera_center, dtype=np.float64) - p
    q = p[..., :2] - centroid[:, None]
    dxy2 = np.einsum("fmi,fmi->fm", d[..., :2], d[..., :2])
    # The line p + s d (s in [0, 1]) is inside the cylinder for 0 < s < s_out.
    s_out = np.where(dxy2 > 0, -2.0 * np.einsum("fmi,fmi->fm", q, d[..., :2])
                     / np.where(dxy2 > 0, dxy2, 1.0), 0.0)
    dz = d[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s_cap = np.where(dz > 0, (z_high[:, None] - p[..., 2]) / dz,
                         np.where(dz < 0, (z_low[:, None] - p[..., 2]) / dz, np.inf))
    s_in = np.clip(np.minimum(np.minimum(s_out, s_cap), 1.0), 0.0, None)
    return valid & (s_in * np.linalg.norm(d, axis=-1) > margin)
