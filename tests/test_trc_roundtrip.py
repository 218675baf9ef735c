"""TRC -> C3D -> TRC on OpenSim's test_walking recording (the same data as test_walking.c3d)."""

from __future__ import annotations

import warnings
from pathlib import Path

import c3d
import ezc3d
import numpy as np
import pytest

from openmocap.output.c3d import read_c3d_points, write_c3d
from openmocap.output.trc import read_trc, write_trc

OPENSIM = Path(__file__).resolve().parents[1] / "fixtures" / "opensim"


@pytest.fixture(scope="module")
def walking() -> tuple[Path, Path]:
    trc, c3d_file = OPENSIM / "test_walking.trc", OPENSIM / "test_walking.c3d"
    for path in (trc, c3d_file):
        assert path.is_file(), f"missing {path.resolve()}"
    return trc, c3d_file


def c3d_package_points(path: Path) -> tuple[list[str], np.ndarray]:
    """Labels and (F, M, 3) positions, NaN where the residual is negative (the c3d package)."""
    with open(path, "rb") as handle, warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="No analog data found")
        reader = c3d.Reader(handle)
        labels = [label.strip() for label in reader.point_labels]
        points = np.array([p.copy() for _, p, _ in reader.read_frames()])
    return labels, np.where(points[..., 3:4] < 0, np.nan, points[..., :3])


def ezc3d_points(path: Path) -> tuple[list[str], np.ndarray]:
    data = ezc3d.c3d(str(path))
    labels = [str(v).strip() for v in data["parameters"]["POINT"]["LABELS"]["value"]]
    return labels, np.asarray(data["data"]["points"])[:3].transpose(2, 1, 0)


def test_trc_to_c3d_to_trc(walking: tuple[Path, Path], tmp_path: Path) -> None:
    trc_path, reference = walking
    original = read_trc(trc_path, zeros_missing=True)  # this file writes a missing marker as 0
    assert original.xyz.shape == (806, 40, 3) and original.rate == 250.0
    assert np.isnan(original.xyz).any()

    ours = tmp_path / "walking.c3d"
    write_c3d(ours, original)
    ref_labels, ref_xyz = ezc3d_points(reference)
    for reader in (c3d_package_points, ezc3d_points):
        labels, xyz = reader(ours)
        assert labels == original.names == ref_labels
        np.testing.assert_array_equal(np.isnan(xyz), np.isnan(original.xyz))
        np.testing.assert_array_equal(np.isnan(xyz), np.isnan(ref_xyz))
        # C3D stores float32: 1e-4 of a millimetre at these distances.
        np.testing.assert_allclose(xyz, original.xyz, rtol=1e-7, atol=2e-4)
        np.testing.assert_allclose(xyz, ref_xyz, rtol=1e-7, atol=2e-4)

    points = read_c3d_points(ours)
    assert points.table.rate == 250.0 and points.table.units == "mm"
    missing = np.isnan(original.xyz).any(axis=-1)
    assert (points.residual[missing] == -1).all() and (points.residual[~missing] == 0).all()

    back = tmp_path / "walking.trc"
    write_trc(back, points.table)
    again = read_trc(back)
    assert again.names == original.names and again.rate == 250.0 and again.units == "mm"
    np.testing.assert_array_equal(np.isnan(again.xyz), np.isnan(original.xyz))
    np.testing.assert_allclose(again.xyz, original.xyz, rtol=1e-7, atol=2e-4)


def test_reference_c3d_through_our_reader(walking: tuple[Path, Path]) -> None:
    """A C3D written elsewhere (residual 0 on every sample, -1 when missing) reads as the TRC."""
    trc_path, reference = walking
    original = read_trc(trc_path, zeros_missing=True)
    points = read_c3d_points(reference)
    assert points.table.names == original.names and points.table.rate == 250.0
    assert points.mask_meaning == "cameras"
    np.testing.assert_array_equal(np.isnan(points.table.xyz), np.isnan(original.xyz))
    np.testing.assert_allclose(points.table.xyz, original.xyz, rtol=1e-7, atol=2e-4)
