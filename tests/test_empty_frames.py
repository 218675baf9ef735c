"""Frames where nothing was found go through every writer: no markers yet, every marker
missing, no camera array (issue 16: ``process --format csv/c3d`` crashed on such a frame)."""

from __future__ import annotations

import csv
from importlib import resources
from pathlib import Path

import numpy as np
import opensim
import pytest

from openmocap.errors import InputError
from openmocap.labels.bvh import read_bvh
from openmocap.output.bvh import BVHWriter
from openmocap.output.c3d import C3DWriter, read_c3d_points
from openmocap.output.csv import CSVWriter
from openmocap.output.trc import TRCWriter, read_trc
from openmocap.types import Markers3D

NAMES = ["A", "B"]
POINT = np.array([[10.0, 20.0, 30.0], [-5.0, 0.5, 1200.0]])


def frames() -> list[Markers3D]:
    """No marker yet; two markers, both missing; the same without a camera array (an
    aligned capture's padding, ``(m, 0)``, and None); then both seen by 3 cameras."""
    nothing = np.full((2, 3), np.nan)
    return [
        Markers3D([], np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3), bool)),
        Markers3D([], np.zeros((0, 3)), np.zeros(0), np.zeros((0, 0), bool)),
        Markers3D(NAMES, nothing, np.full(2, np.nan), np.zeros((2, 3), bool)),
        Markers3D(NAMES, nothing, np.full(2, np.nan), np.zeros((2, 0), bool)),
        Markers3D(NAMES, nothing, np.full(2, np.nan), None),  # type: ignore[arg-type]
        Markers3D(NAMES, POINT, np.array([0.25, 0.5]), np.ones((2, 3), bool)),
    ]


def write(cls: type, path: Path) -> None:
    writer = cls(path, [], 100.0, "mm")
    for markers in frames():
        writer.write(markers)
    writer.close()
    assert [p.name for p in path.parent.iterdir()] == [path.name]


def expected_xyz() -> np.ndarray:
    xyz = np.full((6, 2, 3), np.nan)
    xyz[5] = POINT
    return xyz


def test_trc_loads_in_opensim(tmp_path: Path) -> None:
    path = tmp_path / "empty.trc"
    write(TRCWriter, path)
    table = opensim.TimeSeriesTableVec3(str(path))
    assert table.getNumRows() == 6 and list(table.getColumnLabels()) == NAMES
    got = np.array([[table.getRowAtIndex(i)[j].to_numpy() for j in range(2)] for i in range(6)])
    np.testing.assert_array_equal(np.isnan(got), np.isnan(expected_xyz()))
    np.testing.assert_allclose(got[5], POINT)
    assert read_trc(path).xyz.shape == (6, 2, 3)


def test_csv_reads_back(tmp_path: Path) -> None:
    path = tmp_path / "empty.csv"
    write(CSVWriter, path)
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    # Frames 0 and 1 had no marker: no rows; frames 2-4 one empty row per marker.
    assert [(r["frame"], r["marker"]) for r in rows] == [
        (str(f), name) for f in range(2, 6) for name in NAMES]
    for row in rows[:6]:
        assert [row[k] for k in ("x", "y", "z", "residual", "cameras", "filled")] == [
            "", "", "", "", "0", "0"]
    got = np.array([[float(r[k]) for k in "xyz"] for r in rows[6:]])
    np.testing.assert_allclose(got, POINT)
    assert [r["cameras"] for r in rows[6:]] == ["3", "3"]


def test_c3d_reads_back(tmp_path: Path) -> None:
    path = tmp_path / "empty.c3d"
    write(C3DWriter, path)
    points = read_c3d_points(path)
    assert points.table.names == NAMES and points.table.n_frames == 6
    np.testing.assert_array_equal(np.isnan(points.table.xyz), np.isnan(expected_xyz()))
    np.testing.assert_allclose(points.table.xyz[5], POINT, atol=1e-3)
    np.testing.assert_array_equal(points.cameras[:5], 0)
    np.testing.assert_array_equal(points.cameras[5], 3)


def test_c3d_of_a_take_without_any_marker_is_refused(tmp_path: Path) -> None:
    writer = C3DWriter(tmp_path / "none.c3d", [], 100.0)
    writer.write(frames()[0])
    with pytest.raises(InputError, match="no markers"):
        writer.close()
    assert list(tmp_path.iterdir()) == []  # nor the partial file


def test_bvh_takes_frames_without_markers_or_cameras(tmp_path: Path) -> None:
    with resources.as_file(resources.files("openmocap.synthetic") / "data"
                           / "cmu_131_01_walk.bvh") as source:
        skeleton = read_bvh(Path(source)).skeleton
    names = ["Hips", "LeftHip", "LeftKnee", "Head"]
    rng = np.random.default_rng(0)
    writer = BVHWriter(tmp_path / "walk.bvh", names, 100.0, skeleton=skeleton)
    for cameras in (np.zeros((4, 0), bool), None):
        writer.write(Markers3D(names, np.full((4, 3), np.nan), np.full(4, np.nan), cameras))
    for _ in range(3):
        writer.write(Markers3D(names, rng.uniform(0, 1000, (4, 3)), np.zeros(4),
                               np.ones((4, 3), bool)))
    writer.close()
    assert read_bvh(tmp_path / "walk.bvh").motion.shape[0] == 5
