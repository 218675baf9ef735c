"""Scoring reconstructed markers against a rendered take's ground truth."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from openmocap.errors import InputError


@dataclass
class Evaluation:
    """How an output file compares with the truth, over the markers it names.

    ``errors`` is ``(n_frames, n_markers)`` millimetres (NaN where not
    reconstructed); ``seen2`` says where at least two cameras saw the marker.
    """

    names: list[str]
    errors: np.ndarray
    seen2: np.ndarray
    reconstructed: np.ndarray
    jumps: int
    jump_mm: float

    @property
    def median_error_mm(self) -> float:
        return float(np.nanmedian(self.errors))

    @property
    def p95_error_mm(self) -> float:
        return float(np.nanpercentile(self.errors, 95))

    @property
    def reconstructed_fraction(self) -> float:
        """Of the marker-frames two cameras saw, the fraction reconstructed."""
        seen = self.seen2.sum()
        return float((self.reconstructed & self.seen2).sum() / seen) if seen else float("nan")

    def summary(self) -> str:
        return (
            f"{len(self.names)} markers x {len(self.errors)} frames: "
            f"median error {self.median_error_mm:.3f} mm, 95th percentile "
            f"{self.p95_error_mm:.3f} mm, {100 * self.reconstructed_fraction:.1f} % of the "
            f"marker-frames seen by 2+ cameras reconstructed, {self.jumps} label jumps "
            f"(> {self.jump_mm:g} mm or nearer another marker)"
        )


def load_truth(take: str | Path) -> dict[str, np.ndarray]:
    path = Path(take) / "ground_truth.npz"
    if not path.exists():
        raise InputError(path, "no ground truth (only rendered takes have one)")
    with np.load(path, allow_pickle=False) as data:
        return {key: data[key] for key in data.files}


def evaluate_take(take: str | Path, output: str | Path, jump_mm: float = 20.0) -> Evaluation:
    """Compare a TRC written for ``take`` with the take's ``ground_truth.npz``."""
    from openmocap.output.trc import read_trc

    truth = load_truth(take)
    table = read_trc(output)
    true_names = [str(n) for n in truth["names"]]
    missing = [n for n in table.names if n not in true_names]
    if missing:
        raise InputError(output, f"marker {missing[0]!r} is not in the ground truth")
    columns = np.array([true_names.index(n) for n in table.names], dtype=int)
    n = min(table.n_frames, truth["xyz"].shape[0])
    true_all = truth["xyz"][:n]
    estimate = table.xyz[:n]
    true_xyz = true_all[:, columns]
    errors = np.linalg.norm(estimate - true_xyz, axis=2)
    seen2 = truth["visible"][:, :n][:, :, columns].sum(axis=0) >= 2
    reconstructed = np.isfinite(estimate).all(axis=2)
    # A label has jumped where it sits nearer some other real marker than its own.
    to_all = np.linalg.norm(estimate[:, :, None, :] - true_all[:, None, :, :], axis=3)
    nearest = np.nanargmin(np.where(np.isnan(to_all), np.inf, to_all), axis=2)
    jumped = reconstructed & ((nearest != columns[None, :]) | (errors > jump_mm))
    return Evaluation(list(table.names), errors, seen2, reconstructed, int(jumped.sum()), jump_mm)
