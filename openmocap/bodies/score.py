"""Scoring rigid-body poses against a synthetic take's truth
(:func:`openmocap.synthetic.bodies.render_body_take`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from openmocap.bodies.csv import read_bodies_csv
from openmocap.bodies.find import signature_gap
from openmocap.bodies.model import RigidBody
from openmocap.reconstruction.rigid import rigid_fit

SWAP_MM = 50.0
"""A tracked pose farther than this from its own body's true place is a swap (or worse)."""


@dataclass
class BodyScore:
    """How found bodies' poses compare with the truth.

    matched : for each true body, the found body's name (None: not found).
    gap_mm : per true body, how far the found layout's distances are from the truth's.
    coverage : per true body, tracked frames / frames where 3 or more of its markers are
        visible in 2 or more cameras (the truth's ``visible``: wholly in the image, isolated).
    coverage_reconstructed : per true body, tracked frames / frames where 3 or more of its
        markers are in the reconstruction (a sample within 5 mm of the true place; a
        reconstructed marker is seen by 2 cameras or more); NaN without ``markers``.
    position_mm, rotation_deg : median pose errors over every tracked frame of every body.
    marker_mm : median error of the take's reconstructed markers (mm).
    swaps : tracked poses farther than :data:`SWAP_MM` from their body's true place.
    """

    matched: list[str | None]
    gap_mm: list[float]
    coverage: list[float]
    coverage_reconstructed: list[float]
    position_mm: float
    rotation_deg: float
    marker_mm: float
    swaps: int

    def summary(self) -> str:
        cov = ", ".join(f"{c:.2%}" for c in self.coverage)
        rec = ", ".join(f"{c:.2%}" for c in self.coverage_reconstructed)
        return (f"found {self.matched} (layout gaps {[round(g, 2) for g in self.gap_mm]} mm); "
                f"pose where >=3 markers visible in 2 cameras: {cov}; where >=3 markers "
                f"reconstructed: {rec}; position error median "
                f"{self.position_mm:.3f} mm = {self.position_mm / self.marker_mm:.2f} x the "
                f"marker error median {self.marker_mm:.3f} mm; rotation error median "
                f"{self.rotation_deg:.3f} deg; swaps {self.swaps}")


def score_bodies(take: str | Path, found: list[RigidBody], poses_csv: str | Path,
                 markers: np.ndarray | None = None) -> BodyScore:
    """Score ``found`` bodies and their poses (``OUT.bodies.csv``) on a rendered body take;
    ``markers`` (F, n, 3) mm is the take's reconstructed marker table (for the marker
    error), or None."""
    from openmocap.synthetic.bodies import load_body_truth
    from openmocap.synthetic.take import load_ground_truth

    truth = load_body_truth(take)
    gt = load_ground_truth(take)
    layouts, T, Q = truth["layouts"], truth["position"], truth["quaternion"]
    n_frames, n_true = T.shape[:2]
    seen2 = gt.visible.sum(axis=0) >= 2  # (F, M), markers body after body, 4 each
    per_body = seen2.reshape(n_frames, n_true, -1).sum(axis=2) >= 3
    marker = float("nan")
    per_body_rec = None
    if markers is not None:
        d = np.linalg.norm(markers[:, :, None] - gt.xyz[:, None], axis=-1)  # (F, n, M)
        d = np.where(np.isfinite(d), d, np.inf)
        nearest = d.min(axis=2)
        marker = float(np.median(nearest[nearest < 20.0]))
        present = d.min(axis=1) < 5.0  # (F, M)
        per_body_rec = present.reshape(n_frames, n_true, -1).sum(axis=2) >= 3
    coverage_rec = []
    table = read_bodies_csv(poses_csv)
    matched, gaps, coverage = [], [], []
    pos_err, rot_err, swaps = [], [], 0
    for b in range(n_true):
        tries = [((signature_gap(f.layout, layouts[b]) if len(f.layout) == len(layouts[b])
                   else (np.inf, ())), f) for f in found]
        (gap, perm), body = min(tries, key=lambda g: g[0][0]) if tries else ((np.inf, ()),
                                                                              None)
        if body is None or gap > 5.0:
            matched.append(None)
            gaps.append(float(gap))
            coverage.append(0.0)
            coverage_rec.append(0.0)
            continue
        matched.append(body.name)
        gaps.append(float(gap))
        R_o, t_o, _ = rigid_fit(body.layout, layouts[b][list(perm)])
        rows = table["body"] == body.name
        frame = table["frame"][rows].astype(int)
        tracked = np.zeros(n_frames, bool)
        ok = table["tracked"][rows] == 1
        tracked[frame[ok]] = True
        want = per_body[:, b]
        coverage.append(float((tracked & want).sum() / max(want.sum(), 1)))
        if per_body_rec is None:
            coverage_rec.append(float("nan"))
        else:
            want = per_body_rec[:, b]
            coverage_rec.append(float((tracked & want).sum() / max(want.sum(), 1)))
        f_ok = frame[ok]
        pos = np.stack([table[k][rows][ok] for k in "xyz"], axis=1)
        quat = np.stack([table[k][rows][ok] for k in ("qx", "qy", "qz", "qw")], axis=1)
        R_true = Rotation.from_quat(Q[f_ok, b])
        expect_pos = R_true.apply(R_o @ body.pivot + t_o) + T[f_ok, b]
        err = np.linalg.norm(pos - expect_pos, axis=1)
        swaps += int((err > SWAP_MM).sum())
        pos_err.append(err)
        expect_rot = R_true * Rotation.from_matrix(R_o)
        rot_err.append(np.degrees((Rotation.from_quat(quat).inv() * expect_rot).magnitude()))
    pe = np.concatenate(pos_err) if pos_err else np.array([np.nan])
    re = np.concatenate(rot_err) if rot_err else np.array([np.nan])
    return BodyScore(matched, gaps, coverage, coverage_rec, float(np.median(pe)),
                     float(np.median(re)), marker, swaps)
