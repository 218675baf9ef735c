"""The best rigid motion between two sets of corresponding points (Kabsch/Umeyama, no scale).

One implementation for the project: the naming's check that a marker sits where its segment
puts it, rigid gap filling, the floor's frame from an L-frame, the first pose of the skeleton
fit, and the comparison of a calibration with the truth.
"""

from __future__ import annotations

import numpy as np


def rigid_fit(src: np.ndarray, dst: np.ndarray, weight: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Proper rotations ``R`` and shifts ``t`` with ``dst ~ R @ src + t``, least squares.

    Parameters
    ----------
    src, dst : (..., p, 3) corresponding points (any units; NaN allowed where the weight
        is 0).
    weight : (..., p), optional: how much each pair counts (0 leaves it out).

    Returns
    -------
    R : (..., 3, 3), t : (..., 3), and spread (..., 3): the singular values of the weighted
    cross-covariance, largest first (a second one near 0: the points are collinear and the
    rotation about their line is not fixed).
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    w = np.ones(src.shape[:-1]) if weight is None else np.asarray(weight, np.float64)
    w = np.where(np.isfinite(src).all(axis=-1) & np.isfinite(dst).all(axis=-1), w, 0.0)
    src = np.where(w[..., None] > 0, src, 0.0)
    dst = np.where(w[..., None] > 0, dst, 0.0)
    total = np.maximum(w.sum(axis=-1, keepdims=True), 1e-12)[..., None]
    ms = (w[..., None] * src).sum(axis=-2, keepdims=True) / total
    md = (w[..., None] * dst).sum(axis=-2, keepdims=True) / total
    H = np.einsum("...pi,...pj->...ij", w[..., None] * (src - ms), dst - md)
    U, S, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    D = np.zeros(H.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = np.where(d == 0, 1.0, d)
    R = np.swapaxes(Vt, -1, -2) @ D @ np.swapaxes(U, -1, -2)
    t = md[..., 0, :] - np.einsum("...ij,...j->...i", R, ms[..., 0, :])
    return R, t, S
