"""Scoring reconstructed markers against a rendered take's ground truth.

- :func:`evaluate_take` scores the named markers (columns named as the truth
  names them): error, reconstructed fraction, label jumps.
- :func:`evaluate_tracks` scores every column without trusting its name:
  each output sample is matched to the nearest true marker of its frame,
  which gives ghosts, identity switches and (for named columns) whether
  the name is right.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from openmocap.errors import InputError
from openmocap.labels.names import UNNAMED  # unlabelled tracks: left out of the named scoring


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
    missing = [n for n in table.names if n not in true_names and not UNNAMED.fullmatch(n)]
    if missing:
        raise InputError(output, f"marker {missing[0]!r} is not in the ground truth")
    named = [i for i, n in enumerate(table.names) if n in true_names]
    columns = np.array([true_names.index(table.names[i]) for i in named], dtype=int)
    n = min(table.n_frames, truth["xyz"].shape[0])
    true_all = truth["xyz"][:n]
    estimate = table.xyz[:n, named]
    true_xyz = true_all[:, columns]
    errors = np.linalg.norm(estimate - true_xyz, axis=2)
    seen2 = truth["visible"][:, :n][:, :, columns].sum(axis=0) >= 2
    reconstructed = np.isfinite(estimate).all(axis=2)
    # A label has jumped where it sits nearer some other real marker than its own.
    to_all = np.linalg.norm(estimate[:, :, None, :] - true_all[:, None, :, :], axis=3)
    nearest = np.nanargmin(np.where(np.isnan(to_all), np.inf, to_all), axis=2)
    jumped = reconstructed & ((nearest != columns[None, :]) | (errors > jump_mm))
    return Evaluation([table.names[i] for i in named], errors, seen2, reconstructed,
                      int(jumped.sum()), jump_mm)


@dataclass
class TrackEvaluation:
    """Every output column against the truth, names not trusted.

    Attributes
    ----------
    names : output column names.
    true_names : the truth's marker names.
    nearest : (F, n) int, the true marker nearest each output sample (-1: none).
    distance : (F, n) mm to it (NaN where the column has no sample).
    seen2 : (F, M) bool, true markers at least two cameras saw.
    covered : (F, M) bool, true markers some output sample is within ``near_mm`` of.
    ghost_mm, near_mm : thresholds used.
    """

    names: list[str]
    true_names: list[str]
    nearest: np.ndarray
    distance: np.ndarray
    seen2: np.ndarray
    covered: np.ndarray
    ghost_mm: float
    near_mm: float

    @property
    def samples(self) -> int:
        return int(np.isfinite(self.distance).sum())

    @property
    def ghost_mask(self) -> np.ndarray:
        return np.isfinite(self.distance) & ~(self.distance <= self.ghost_mm)

    @property
    def ghost_fraction(self) -> float:
        """Output samples with no true marker within ``ghost_mm``, over all output samples."""
        return float(self.ghost_mask.sum() / max(self.samples, 1))

    @property
    def reconstructed_fraction(self) -> float:
        """True marker-frames two cameras saw that an output sample lies within ``near_mm`` of."""
        seen = self.seen2.sum()
        return float((self.covered & self.seen2).sum() / seen) if seen else float("nan")

    @property
    def median_error_mm(self) -> float:
        real = np.isfinite(self.distance) & ~self.ghost_mask
        return float(np.median(self.distance[real])) if real.any() else float("nan")

    @property
    def real_samples(self) -> int:
        return int((np.isfinite(self.distance) & ~self.ghost_mask).sum())

    @property
    def switches(self) -> int:
        """Times an output column moves from one true marker to another (ghost samples skipped)."""
        count = 0
        real = np.isfinite(self.distance) & ~self.ghost_mask
        for j in range(self.nearest.shape[1]):
            seq = self.nearest[real[:, j], j]
            count += int((seq[1:] != seq[:-1]).sum())
        return count

    @property
    def switches_per_1000(self) -> float:
        """Identity switches per 1,000 output marker-frames (ghosts left out)."""
        return 1000.0 * self.switches / max(self.real_samples, 1)

    def name_accuracy(self, names: list[str] | None = None) -> float:
        """Of the real output samples of true markers named in ``names`` (default: every
        true name), the fraction whose column carries that marker's name."""
        allowed = set(self.true_names if names is None else names)
        real = np.isfinite(self.distance) & ~self.ghost_mask
        true = np.array(self.true_names + [""])[np.where(self.nearest >= 0, self.nearest, -1)]
        want = real & np.isin(true, list(allowed))
        right = want & (true == np.array(self.names)[None, :])
        return float(right.sum() / want.sum()) if want.any() else float("nan")

    def summary(self) -> str:
        return (
            f"{len(self.names)} columns, {self.samples} samples: median error "
            f"{self.median_error_mm:.3f} mm, {100 * self.reconstructed_fraction:.2f} % of the "
            f"marker-frames seen by 2+ cameras reconstructed within {self.near_mm:g} mm, "
            f"{100 * self.ghost_fraction:.2f} % ghosts (> {self.ghost_mm:g} mm from any marker), "
            f"{self.switches} identity switches ({self.switches_per_1000:.2f} per 1,000 "
            f"marker-frames), names right {100 * self.name_accuracy():.1f} %"
        )


def evaluate_tracks(
    take: str | Path, output: str | Path, ghost_mm: float = 20.0, near_mm: float = 5.0
) -> TrackEvaluation:
    """Compare every column of a TRC written for ``take`` with the truth, by position."""
    from openmocap.output.trc import read_trc

    truth = load_truth(take)
    table = read_trc(output)
    n = min(table.n_frames, truth["xyz"].shape[0])
    true_xyz = truth["xyz"][:n]
    estimate = table.xyz[:n]
    gap = np.linalg.norm(estimate[:, :, None, :] - true_xyz[:, None, :, :], axis=3)
    gap = np.where(np.isnan(gap), np.inf, gap)  # (F, n, M)
    nearest = np.argmin(gap, axis=2) if gap.shape[2] else np.zeros(gap.shape[:2], int)
    distance = np.take_along_axis(gap, nearest[..., None], axis=2)[..., 0]
    sampled = np.isfinite(estimate).all(axis=2)
    distance = np.where(sampled & np.isfinite(distance), distance, np.nan)
    distance[sampled & ~np.isfinite(distance)] = np.inf
    nearest = np.where(sampled, nearest, -1)
    seen2 = truth["visible"][:, :n].sum(axis=0) >= 2
    covered = (gap <= near_mm).any(axis=1) if gap.shape[1] else np.zeros(seen2.shape, bool)
    return TrackEvaluation(list(table.names), [str(x) for x in truth["names"]], nearest,
                           distance, seen2, covered, ghost_mm, near_mm)


@dataclass
class NamingScore:
    """How well the output's names follow the true markers (issue "Names that stick").

    A true marker-frame seen by two or more cameras is *named* when the output column of
    its own name has a sample within ``near_mm`` of it; an output sample is *wrong* when its
    column carries a true marker's name but the sample lies nearer another true marker, or
    farther than ``near_mm`` from its own.
    """

    names: list[str]
    """The output's columns."""
    true_names: list[str]
    seen2: int
    named: int
    samples: int
    """Output samples in columns that carry a true marker's name."""
    wrong: int

    @property
    def coverage(self) -> float:
        return self.named / self.seen2 if self.seen2 else float("nan")

    @property
    def wrong_fraction(self) -> float:
        return self.wrong / self.samples if self.samples else 0.0

    def summary(self) -> str:
        return (f"named {100 * self.coverage:.2f} % of the {self.seen2} marker-frames seen by "
                f"2+ cameras, {100 * self.wrong_fraction:.3f} % of {self.samples} named "
                f"samples wrong, {len(self.names)} columns for {len(self.true_names)} markers")


def score_naming(take: str | Path, output: str | Path, near_mm: float = 20.0) -> NamingScore:
    """Score the names of a file written for a rendered ``take`` (see :class:`NamingScore`)."""
    from openmocap.output.trc import read_trc

    truth = load_truth(take)
    table = read_trc(output)
    return score_naming_arrays([str(n) for n in truth["names"]], truth["xyz"], truth["visible"],
                               list(table.names), table.xyz, near_mm)


def score_naming_arrays(true_names: list[str], true_xyz: np.ndarray, visible: np.ndarray,
                        names: list[str], xyz: np.ndarray, near_mm: float = 20.0
                        ) -> NamingScore:
    """:func:`score_naming` on arrays: the truth's ``true_xyz`` (F, M, 3) mm and ``visible``
    (C, F, M), the output's ``names`` and ``xyz`` (F', n, 3) mm."""
    n = min(len(xyz), true_xyz.shape[0])
    true_xyz = true_xyz[:n]
    seen2 = visible[:, :n].sum(axis=0) >= 2  # (F, M)
    index = {name: m for m, name in enumerate(true_names)}
    named = np.zeros(seen2.shape, bool)
    samples = wrong = 0
    for j, name in enumerate(names):
        m = index.get(name)
        if m is None:
            continue
        est = xyz[:n, j]
        has = np.isfinite(est).all(axis=1)
        own = np.linalg.norm(est - true_xyz[:, m], axis=1)
        named[:, m] |= has & (own <= near_mm)
        to_all = np.linalg.norm(est[:, None, :] - true_xyz, axis=2)
        to_all = np.where(np.isnan(to_all), np.inf, to_all)
        nearest = np.argmin(to_all, axis=1)
        samples += int(has.sum())
        wrong += int((has & ((nearest != m) | ~(own <= near_mm))).sum())
    return NamingScore(list(names), true_names, int(seen2.sum()),
                       int((named & seen2).sum()), samples, wrong)
