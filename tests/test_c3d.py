"""C3D output: read back by both ezc3d and c3d, residuals, camera masks, streaming, recovery."""

from __future__ import annotations

import warnings
from pathlib import Path

import c3d
import ezc3d
import numpy as np
import pytest

from openmocap.errors import InputError
from openmocap.output.c3d import C3DWriter, read_c3d_points, write_c3d
from openmocap.output.spool import read_spool
from openmocap.types import Markers3D, MarkerTable

NAMES = ["Head", "LeftWrist", "RightWrist", "LeftAnkle", "RightAnkle", "Sacrum"]


def take(n_frames: int = 40, n_cameras: int = 4, seed: int = 0):
    """(xyz (F, M, 3) mm with gaps, residual (F, M) px, cameras (F, M, C) bool, filled (F, M))."""
    rng = np.random.default_rng(seed)
    m = len(NAMES)
    xyz = rng.uniform(-2500, 2500, (n_frames, m, 3))
    missing = rng.random((n_frames, m)) < 0.15
    missing[:, 1] = True  # never seen
    missing[-1, -1] = True
    xyz[missing] = np.nan
    residual = rng.uniform(0.05, 1.5, (n_frames, m))
    cameras = rng.random((n_frames, m, n_cameras)) < 0.7
    cameras[..., :2] = True
    filled = (rng.random((n_frames, m)) < 0.1) & ~missing
    return xyz, residual, cameras, filled


def read_with_c3d(path: Path) -> tuple[list[str], float, str, np.ndarray]:
    """The c3d package's view: labels, rate, units, (F, M, 5) points."""
    with open(path, "rb") as handle, warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="No analog data found")
        reader = c3d.Reader(handle)
        labels = [label.strip() for label in reader.point_labels]
        units = reader.get("POINT:UNITS").string_value.strip()
        frames = np.array([p.copy() for _, p, _ in reader.read_frames()])
        return labels, float(reader.point_rate), units, frames


def read_with_ezc3d(path: Path) -> tuple[list[str], float, str, np.ndarray]:
    """ezc3d's view: labels, rate, units, (F, M, 3) positions (NaN where invalid)."""
    data = ezc3d.c3d(str(path))
    point = data["parameters"]["POINT"]
    xyz = np.asarray(data["data"]["points"])[:3].transpose(2, 1, 0)
    return ([str(v).strip() for v in point["LABELS"]["value"]], float(point["RATE"]["value"][0]),
            str(point["UNITS"]["value"][0]).strip(), xyz)


def test_both_libraries_read_the_same_coordinates(tmp_path: Path) -> None:
    xyz, residual, cameras, filled = take()
    path = tmp_path / "take.c3d"
    write_c3d(path, MarkerTable(NAMES, xyz, 120.0, "mm"), residual=residual, cameras=cameras,
              filled=filled)
    missing = np.isnan(xyz).any(axis=-1)

    labels, rate, units, points = read_with_c3d(path)
    assert labels == NAMES and rate == 120.0 and units == "mm"
    assert points.shape == (40, len(NAMES), 5)
    np.testing.assert_allclose(points[..., :3][~missing], xyz[~missing], rtol=1e-6, atol=1e-3)

    e_labels, e_rate, e_units, e_xyz = read_with_ezc3d(path)
    assert e_labels == NAMES and e_rate == 120.0 and e_units == "mm"
    np.testing.assert_array_equal(np.isnan(e_xyz).any(axis=-1), missing)
    np.testing.assert_array_equal(e_xyz[~missing], points[..., :3][~missing])


def test_residuals_cameras_and_filled_samples(tmp_path: Path) -> None:
    xyz, residual, cameras, filled = take()
    path = tmp_path / "take.c3d"
    write_c3d(path, MarkerTable(NAMES, xyz, 100.0), residual=residual, cameras=cameras,
              filled=filled)
    missing = np.isnan(xyz).any(axis=-1)
    measured = ~missing & ~filled
    _, _, _, points = read_with_c3d(path)
    stored = points[..., 3]
    assert (stored[missing] == -1).all(), "a missing sample must have residual -1"
    assert (stored[filled] == 0).all() and (points[..., 4][filled] == 0).all()
    step = 5000.0 / 32000  # the largest coordinate / 32000, as the standard asks
    np.testing.assert_allclose(stored[measured], residual[measured], atol=step / 2 + 1e-6)
    assert (stored[measured] > 0).all()
    mask = (cameras * (1 << np.arange(cameras.shape[-1]))).sum(axis=-1)
    np.testing.assert_array_equal(points[..., 4][measured], mask[measured])

    ours = read_c3d_points(path)
    assert ours.mask_meaning == "cameras"
    np.testing.assert_array_equal(ours.filled, filled)
    np.testing.assert_array_equal(ours.cameras[measured], cameras.sum(axis=-1)[measured])
    np.testing.assert_array_equal(np.isnan(ours.table.xyz).any(axis=-1), missing)
    assert (ours.residual[missing] == -1).all()


def test_more_than_seven_cameras_keep_the_count(tmp_path: Path) -> None:
    xyz, residual, cameras, _ = take(n_cameras=10)
    cameras[0, 0, 9] = True  # camera 10 was used somewhere
    write_c3d(tmp_path / "t.c3d", MarkerTable(NAMES, xyz, 100.0), residual=residual,
              cameras=cameras)
    ours = read_c3d_points(tmp_path / "t.c3d")
    valid = ~np.isnan(xyz).any(axis=-1)
    assert ours.mask_meaning == "count"
    np.testing.assert_array_equal(ours.cameras[valid],
                                  np.minimum(cameras.sum(axis=-1), 7)[valid])


def frames(xyz: np.ndarray, residual: np.ndarray, cameras: np.ndarray) -> list[Markers3D]:
    return [Markers3D(NAMES, xyz[i].copy(), residual[i].copy(), cameras[i].copy())
            for i in range(len(xyz))]


def test_writer_streams_to_a_partial_file_then_publishes(tmp_path: Path) -> None:
    xyz, residual, cameras, filled = take(n_frames=25)
    path = tmp_path / "live.c3d"
    writer = C3DWriter(path, NAMES, 100.0)
    for i, markers in enumerate(frames(xyz, residual, cameras)):
        writer.write(markers, filled=filled[i])
        assert not path.exists()
    spooled = read_spool(writer.partial_path)  # what a crash would leave
    assert spooled.table.n_frames == 25
    np.testing.assert_array_equal(spooled.table.xyz, xyz)
    writer.close()
    assert path.exists() and not writer.partial_path.exists()
    ours = read_c3d_points(path)
    missing = np.isnan(xyz).any(axis=-1)
    np.testing.assert_allclose(ours.table.xyz[~missing], xyz[~missing], rtol=1e-6, atol=1e-3)
    np.testing.assert_array_equal(ours.filled, filled)
    assert ours.table.names == NAMES and ours.table.rate == 100.0


def test_abort_keeps_nothing_or_a_recoverable_partial(tmp_path: Path) -> None:
    xyz, residual, cameras, _ = take(n_frames=10)
    writer = C3DWriter(tmp_path / "a.c3d", NAMES, 50.0)
    for markers in frames(xyz, residual, cameras):
        writer.write(markers)
    writer.abort()
    assert list(tmp_path.iterdir()) == []

    writer = C3DWriter(tmp_path / "b.c3d", NAMES, 50.0)
    for markers in frames(xyz, residual, cameras):
        writer.write(markers)
    writer.abort(keep_partial=True)
    assert not (tmp_path / "b.c3d").exists() and writer.partial_path.exists()
    recovered = C3DWriter.recover(writer.partial_path)
    assert recovered == tmp_path / "b.c3d"
    table = read_c3d_points(recovered).table
    assert table.n_frames == 10 and table.rate == 50.0


def test_bad_input_is_refused(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="at most 255 markers"):
        C3DWriter(tmp_path / "big.c3d", [f"M{i:03d}" for i in range(300)], 100.0)
    with pytest.raises(InputError, match="no frames"):
        write_c3d(tmp_path / "empty.c3d", MarkerTable(NAMES, np.zeros((0, 6, 3)), 100.0))
    assert list(tmp_path.iterdir()) == []


def test_markers_found_during_the_take(tmp_path: Path) -> None:
    """Names that grow (3D tracking finds markers as they appear): missing before they do;
    a partial file cut mid-frame by a crash reads up to its last whole frame."""
    xyz, residual, cameras, _ = take(n_frames=15)
    path = tmp_path / "grow.c3d"
    writer = C3DWriter(path, NAMES[:3], 100.0)
    for i in range(15):
        m = 3 if i < 5 else 5 if i < 10 else 6
        writer.write(Markers3D(NAMES[:m], xyz[i, :m], residual[i, :m], cameras[i, :m]))
    assert writer.names == NAMES
    raw = writer.partial_path.read_bytes()
    cut = tmp_path / "cut.partial"
    cut.write_bytes(raw[:-10])
    assert read_spool(cut).table.n_frames == 14
    writer.close()
    points = read_c3d_points(path)
    assert points.table.names == NAMES and points.table.n_frames == 15
    expected = xyz.copy()
    expected[:5, 3:] = np.nan
    expected[:10, 5:] = np.nan
    np.testing.assert_array_equal(np.isnan(points.table.xyz), np.isnan(expected))
    valid = ~np.isnan(expected)
    np.testing.assert_allclose(points.table.xyz[valid], expected[valid], rtol=1e-6, atol=1e-3)
    other = C3DWriter(tmp_path / "x.c3d", NAMES[:2], 100.0)
    with pytest.raises(ValueError, match="differ"):
        other.write(Markers3D(NAMES[1:3], xyz[0, 1:3], residual[0, 1:3], cameras[0, 1:3]))
    other.abort()


def test_process_writes_a_c3d_beside_the_take(small_take: Path) -> None:
    from openmocap.cli import main

    assert main(["process", str(small_take), "--format", "c3d", "--quiet"]) == 0
    points = read_c3d_points(small_take.with_name(small_take.name + ".c3d"))
    assert points.table.n_frames == 30 and points.table.rate == 100.0
    assert points.table.units == "mm" and len(points.table.names) >= 20
    valid = ~np.isnan(points.table.xyz).any(axis=-1)
    assert valid.mean() > 0.5
    assert (points.residual[valid] > 0).all() and (points.cameras[valid] >= 2).all()
    assert points.mask_meaning == "cameras"  # a 4-camera rig: the mask names them
