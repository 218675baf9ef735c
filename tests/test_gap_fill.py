"""Gap filling: rigid, pattern and spline fills, the flags, and ``process --fill-gaps``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from openmocap.cli import main
from openmocap.output.trc import read_trc
from openmocap.reconstruction.gap_fill import fill_gaps, gaps_csv, read_gaps_csv


@pytest.fixture(scope="module")
def walk(fixtures: Path) -> np.ndarray:
    """walking2.c3d's busy frames at 100 Hz, (F, 44, 3) mm: real marker motion."""
    from openmocap.motion.sources import load_motion, resample, trim_missing

    motion = trim_missing(load_motion(fixtures / "opensim" / "walking2.c3d"), 0.9)
    return resample(motion, 100.0).xyz


def punch(xyz: np.ndarray, marker: int, first: int, length: int) -> np.ndarray:
    out = xyz.copy()
    out[first : first + length, marker] = np.nan
    return out


def worst(filled: np.ndarray, truth: np.ndarray, marker: int, first: int, length: int) -> float:
    span = slice(first, first + length)
    return float(np.linalg.norm(filled[span, marker] - truth[span, marker], axis=1).max())


def test_rigid_fill_follows_the_segment(walk: np.ndarray) -> None:
    holed = punch(walk, 23, 60, 15)  # RTH2 (a thigh marker), 0.15 s
    out = fill_gaps(holed, 20)
    assert [(g.marker, g.first, g.last) for g in out.gaps] == [(23, 60, 74)]
    assert out.gaps[0].method in ("rigid", "pattern")
    assert worst(out.xyz, walk, 23, 60, 15) < 10.0
    assert out.mask.sum() == 15 and out.mask[60:75, 23].all()
    np.testing.assert_array_equal(out.xyz[~out.mask], holed[~out.mask])  # measured untouched


def test_each_method_where_it_applies(walk: np.ndarray) -> None:
    rng = np.random.default_rng(0)
    holed, holes = walk.copy(), []
    for m in range(walk.shape[1]):
        first, length = int(rng.integers(20, 130)), int(rng.integers(2, 12))
        holed[first : first + length, m] = np.nan
        holes.append((m, first, length))
    out = fill_gaps(holed, 12)
    assert len(out.gaps) == len(holes)
    errors = {method: [] for method in ("rigid", "pattern", "spline")}
    for gap in out.gaps:
        _, first, length = holes[gap.marker]
        errors[gap.method].append(worst(out.xyz, walk, gap.marker, first, length))
    assert len(errors["rigid"]) > len(holes) // 2  # most markers have rigid partners
    assert np.median(errors["rigid"]) < 2.0


def test_spline_when_nothing_moves_with_the_marker() -> None:
    t = np.arange(100) / 100.0
    xyz = np.stack([np.sin(2 * t), np.cos(3 * t), t], axis=1)[:, None, :] * 500.0
    holed = punch(xyz, 0, 40, 8)
    out = fill_gaps(holed, 10)
    assert [g.method for g in out.gaps] == ["spline"]
    assert worst(out.xyz, xyz, 0, 40, 8) < 0.5


def test_long_gaps_and_the_ends_are_left_alone(walk: np.ndarray) -> None:
    holed = punch(punch(walk, 3, 50, 30), 4, 0, 10)  # too long; at the start
    holed[-5:, 5] = np.nan  # at the end
    out = fill_gaps(holed, 20)
    assert out.gaps == [] and not out.mask.any()
    assert np.isnan(out.xyz[50:80, 3]).all() and np.isnan(out.xyz[:10, 4]).all()


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="max_gap must be at least 1"):
        fill_gaps(np.zeros((3, 1, 3)), 0)
    with pytest.raises(ValueError, match=r"shape \(F, M, 3\)"):
        fill_gaps(np.zeros((3, 3)), 2)


def test_the_sidecar_lists_the_gaps(walk: np.ndarray, tmp_path: Path) -> None:
    out = fill_gaps(punch(walk, 2, 10, 4), 5)
    path = tmp_path / "x.trc.filled.csv"
    path.write_text(gaps_csv(out.gaps, [f"m{i}" for i in range(walk.shape[1])]))
    assert read_gaps_csv(path) == [("m2", 11, 14, out.gaps[0].method)]  # TRC frame numbers


def test_process_fill_gaps_flags_every_filled_sample(small_take: Path, tmp_path: Path) -> None:
    plain, filled = tmp_path / "plain.trc", tmp_path / "filled.trc"
    assert main(["process", str(small_take), "-o", str(plain), "--quiet"]) == 0
    assert main(["process", str(small_take), "-o", str(filled), "--quiet",
                 "--fill-gaps", "10"]) == 0
    a, b = read_trc(plain), read_trc(filled)
    assert a.names == b.names
    sidecar = filled.with_name("filled.trc.filled.csv")
    listed = np.zeros(b.xyz.shape[:2], bool)
    for name, first, last, _ in read_gaps_csv(sidecar):
        listed[first - 1 : last, b.names.index(name)] = True
    gained = np.isfinite(b.xyz).all(axis=2) & ~np.isfinite(a.xyz).all(axis=2)
    np.testing.assert_array_equal(gained, listed)  # every new sample is listed, and only those
    same = np.isfinite(a.xyz).all(axis=2)
    np.testing.assert_allclose(b.xyz[same], a.xyz[same], atol=1e-4)
    assert not plain.with_name("plain.trc.filled.csv").exists()
