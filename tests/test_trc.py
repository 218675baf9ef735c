"""TRC writing (SPEC section 4), streaming and crash safety, and reading real files."""

from __future__ import annotations

import gc
from pathlib import Path

import ezc3d
import numpy as np
import opensim
import pytest

from openmocap.errors import InputError
from openmocap.output.trc import TRCWriter, read_trc, write_trc
from openmocap.types import Markers3D, MarkerTable

OPENSIM_DATA = Path(__file__).resolve().parents[1] / "fixtures" / "opensim"
REAL_TRC = sorted(OPENSIM_DATA.glob("*.trc"))


@pytest.fixture(scope="module")
def opensim_data() -> Path:
    assert REAL_TRC, f"the real TRC files are missing: expected *.trc in {OPENSIM_DATA.resolve()}"
    return OPENSIM_DATA


def take(n_frames: int = 50, n_markers: int = 12, seed: int = 0) -> np.ndarray:
    """(frames, markers, 3) positions in mm with missing samples, the last one included."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-3000, 3000, (n_frames, n_markers, 3))
    xyz[rng.random((n_frames, n_markers)) < 0.15] = np.nan
    xyz[:, 0] = np.nan  # a marker never seen
    xyz[-1, -1] = np.nan  # the last field of the file is missing
    return xyz


def names_of(n: int) -> list[str]:
    return [f"M{i:03d}" for i in range(1, n + 1)]


def frame(names: list[str], xyz: np.ndarray) -> Markers3D:
    return Markers3D(names, xyz, np.zeros(len(names)), np.ones((len(names), 2), dtype=bool))


def write_take(path: Path, xyz: np.ndarray, rate: float = 100.0, **kwargs) -> TRCWriter:
    writer = TRCWriter(path, names_of(xyz.shape[1]), rate, **kwargs)
    for positions in xyz:
        writer.write(frame(writer.names, positions))
    return writer


def test_layout_follows_the_spec(tmp_path):
    xyz = np.array([[[1, 2, 3], [np.nan] * 3, [7, 8, 9]],
                    [[1.5, 2.5, 3.5], [4, 5, 6], [np.nan] * 3]], dtype=float)
    path = tmp_path / "take.trc"
    with TRCWriter(path, ["Head", "LWrist", "RWrist"], 50.0) as writer:
        for positions in xyz:
            writer.write(frame(writer.names, positions))
    text = path.read_text()
    assert text.endswith("\t\n") and "\r" not in text
    lines = text.split("\n")[:-1]
    assert lines[:5] == [
        "PathFileType\t4\t(X/Y/Z)\ttake.trc",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame"
        "\tOrigNumFrames",
        "50\t50\t2\t3\tmm\t50\t1\t2",
        "Frame#\tTime\tHead\t\t\tLWrist\t\t\tRWrist\t\t",
        "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\tX3\tY3\tZ3",
    ]
    assert lines[5:] == [
        "1\t0.000000\t1.00000\t2.00000\t3.00000\t\t\t\t7.00000\t8.00000\t9.00000\t",
        "2\t0.020000\t1.50000\t2.50000\t3.50000\t4.00000\t5.00000\t6.00000\t\t\t\t",
    ]


def test_rows_frames_and_times(tmp_path):
    xyz = take(n_frames=120, n_markers=7)
    write_take(tmp_path / "t.trc", xyz, rate=120.0).close()
    lines = (tmp_path / "t.trc").read_text().split("\n")
    assert lines[-1] == ""  # ends with a newline, nothing after it
    rows = lines[5:-1]
    assert len(rows) == 120 and all(row.strip() for row in rows)
    for i, row in enumerate(rows):
        fields = row.split("\t")
        assert len(fields) == 2 + 3 * 7 + 1 and fields[-1] == ""  # every row ends with a tab
        assert int(fields[0]) == i + 1
        assert float(fields[1]) == pytest.approx(i / 120.0, abs=1e-6)
        values = np.array([float(v) if v else np.nan for v in fields[2:-1]]).reshape(7, 3)
        missing = np.isnan(xyz[i]).any(axis=1)
        assert (np.array(fields[2:-1]).reshape(7, 3)[missing] == "").all()
        np.testing.assert_allclose(values, xyz[i], atol=6e-6)


@pytest.mark.parametrize("units", ["mm", "cm", "m"])
def test_numbers_are_written_as_printf_writes_them(tmp_path, units):
    """Every field is Python's ``%.Nf`` of the value, whatever its size and sign, ties and
    values that round to zero included; a marker with any non-finite coordinate is blank."""
    decimals = {"mm": 5, "cm": 6, "m": 8}[units]
    rng = np.random.default_rng(7)
    xyz = rng.uniform(-1, 1, (60, 40, 3)) * 10.0 ** rng.uniform(-9, 6, (60, 40, 1))
    edge = [-0.0, 0.0, -1e-12, 0.5 * 10.0**-decimals, 2.5, 0.125, -9.999995, 999999.999999,
            1.0000049999999999, 123456.000005]
    xyz[0, : len(edge), 0] = edge
    xyz[1, :3] = [[np.nan, 1.0, 2.0], [np.inf, 0.0, 0.0], [1.0, 2.0, -np.inf]]
    with TRCWriter(tmp_path / "t.trc", names_of(40), 100.0, units) as writer:
        for frame in xyz:
            writer.write_xyz(frame)
    rows = (tmp_path / "t.trc").read_text().split("\n")[5:-1]
    for i, (row, frame) in enumerate(zip(rows, xyz, strict=True)):
        fields = [f"{i + 1}", f"{i / 100.0:.6f}"]
        for marker in frame:
            ok = np.isfinite(marker).all()
            fields += [f"{v:.{decimals}f}" if ok else "" for v in marker.tolist()]
        assert row == "\t".join(fields) + "\t"


def test_round_trip(tmp_path):
    xyz = take()
    write_take(tmp_path / "t.trc", xyz, rate=250.0).close()
    table = read_trc(tmp_path / "t.trc")
    assert table.names == names_of(12) and table.rate == 250.0 and table.units == "mm"
    np.testing.assert_array_equal(np.isnan(table.xyz), np.isnan(xyz))
    np.testing.assert_allclose(table.xyz, xyz, atol=5e-6)


def test_write_trc_and_other_units(tmp_path):
    xyz = take(n_frames=10, n_markers=3) / 1000.0
    write_trc(tmp_path / "m.trc", MarkerTable(["a", "b", "c"], xyz, 60.0, "m"))
    table = read_trc(tmp_path / "m.trc")
    assert table.units == "m" and table.rate == 60.0
    np.testing.assert_allclose(table.xyz, xyz, atol=5e-9)  # 8 decimals for metres


def test_opensim_reads_our_files(tmp_path):
    """The real OpenSim package, not a stand-in: marker count, rate, rows, NaN for missing."""
    xyz = take(n_frames=40, n_markers=9)
    path = tmp_path / "opensim.trc"
    write_take(path, xyz, rate=100.0).close()
    table = opensim.TimeSeriesTableVec3(str(path))
    assert table.getNumColumns() == 9
    assert float(table.getTableMetaDataAsString("DataRate")) == 100.0
    assert table.getNumRows() == 40
    assert list(table.getColumnLabels()) == names_of(9)
    times = np.array(table.getIndependentColumn())
    np.testing.assert_allclose(times, np.arange(40) / 100.0, atol=1e-9)
    got = np.array([[table.getRowAtIndex(i)[j].to_numpy() for j in range(9)] for i in range(40)])
    np.testing.assert_array_equal(np.isnan(got), np.isnan(xyz))
    np.testing.assert_allclose(got, xyz, atol=5e-6)


def test_partial_file_keeps_every_row_written(tmp_path):
    path = tmp_path / "crash.trc"
    xyz = take(n_frames=30)
    writer = write_take(path, xyz)
    partial = path.with_name("crash.trc.partial")
    assert writer.partial_path == partial
    assert not path.exists() and partial.exists()
    # Read while the writer is still open: every row written is on disk.
    np.testing.assert_allclose(read_trc(partial).xyz, xyz, atol=5e-6)
    # A crash: the writer goes away without close().
    del writer
    gc.collect()
    assert not path.exists()
    recovered = read_trc(partial)
    assert recovered.n_frames == 30
    np.testing.assert_array_equal(np.isnan(recovered.xyz), np.isnan(xyz))
    # OpenSim loads the partial file once it has a .trc name (it picks readers by extension).
    renamed = partial.rename(tmp_path / "recovered.trc")
    assert opensim.TimeSeriesTableVec3(str(renamed)).getNumRows() == 30


def test_close_produces_the_final_file_only(tmp_path):
    path = tmp_path / "done.trc"
    path.write_text("an older take\n")
    writer = write_take(path, take(n_frames=5))
    assert path.read_text() == "an older take\n"  # untouched until close()
    writer.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["done.trc"]
    assert path.read_text().split("\n")[2].split("\t")[2] == "5"  # NumFrames
    writer.close()  # a second close changes nothing
    assert read_trc(path).n_frames == 5


def test_abort(tmp_path):
    path = tmp_path / "aborted.trc"
    write_take(path, take(n_frames=3)).abort(keep_partial=True)
    assert not path.exists()
    assert read_trc(path.with_name("aborted.trc.partial")).n_frames == 3  # kept for recovery

    rerunnable = tmp_path / "offline.trc"
    write_take(rerunnable, take(n_frames=3)).abort()
    assert not rerunnable.exists() and not rerunnable.with_name("offline.trc.partial").exists()

    empty = tmp_path / "empty.trc"
    TRCWriter(empty, ["A"], 100.0).abort()
    assert not empty.exists() and not empty.with_name("empty.trc.partial").exists()

    existing = tmp_path / "existing.trc"
    existing.write_text("keep me\n")
    write_take(existing, take(n_frames=2)).abort()
    assert existing.read_text() == "keep me\n"


def test_context_manager_aborts_on_error(tmp_path):
    path = tmp_path / "ctx.trc"
    with pytest.raises(RuntimeError), TRCWriter(path, ["A", "B"], 100.0) as writer:
        writer.write_xyz(np.zeros((2, 3)))
        raise RuntimeError("capture failed")
    assert not path.exists()
    assert path.with_name("ctx.trc.partial").exists()


def test_writer_checks(tmp_path):
    writer = TRCWriter(tmp_path / "w.trc", ["A", "B"], 100.0)
    with pytest.raises(ValueError, match="names differ"):
        writer.write(frame(["B", "A"], np.zeros((2, 3))))
    with pytest.raises(ValueError, match=r"shape \(2, 3\)"):
        writer.write_xyz(np.zeros((3, 3)))
    writer.close()
    with pytest.raises(ValueError, match="after close"):
        writer.write_xyz(np.zeros((2, 3)))
    for bad in (["A", "A"], ["A\tB"], [""]):
        with pytest.raises(ValueError):
            TRCWriter(tmp_path / "x.trc", bad, 100.0)
    with pytest.raises(ValueError, match="rate"):
        TRCWriter(tmp_path / "x.trc", ["A"], 0.0)
    with pytest.raises(InputError, match="no_such_dir"):
        TRCWriter(tmp_path / "no_such_dir" / "x.trc", ["A"], 100.0)


def test_fsync_option(tmp_path):
    write_take(tmp_path / "s.trc", take(n_frames=3), fsync=True).close()
    assert read_trc(tmp_path / "s.trc").n_frames == 3


# --- reading -----------------------------------------------------------------------------


def opensim_values(path: Path) -> tuple[list[str], np.ndarray, float]:
    table = opensim.TimeSeriesTableVec3(str(path))
    xyz = np.array([[table.getRowAtIndex(i)[j].to_numpy() for j in range(table.getNumColumns())]
                    for i in range(table.getNumRows())])
    return list(table.getColumnLabels()), xyz, float(table.getTableMetaDataAsString("DataRate"))


@pytest.mark.parametrize("path", REAL_TRC, ids=[p.name for p in REAL_TRC])
def test_reads_every_real_file_as_opensim_does(opensim_data, path):
    table = read_trc(path)
    names, xyz, rate = opensim_values(path)
    assert table.names == names and table.rate == rate
    assert table.xyz.shape == xyz.shape
    np.testing.assert_array_equal(np.isnan(table.xyz), np.isnan(xyz))
    np.testing.assert_allclose(table.xyz, xyz, rtol=1e-12)


def test_real_file_variants(opensim_data):
    example = read_trc(opensim_data / "exampleFormat.trc")  # Nan/nan/NAN, no final newline
    assert example.units == "m" and example.xyz.shape == (5, 3, 3)
    assert np.isnan(example.xyz[0, 0]).all() and np.isnan(example.xyz[2, 1]).all()
    blanks = read_trc(opensim_data / "dataWithBlanksForMissingMarkers.trc")
    assert blanks.xyz.shape == (464, 40, 3) and np.isnan(blanks.xyz[0]).all()


def test_zeros_missing_matches_the_c3d(opensim_data):
    """test_walking.trc writes missing markers as 0 0 0; the same take's C3D has them NaN."""
    table = read_trc(opensim_data / "test_walking.trc", zeros_missing=True)
    c3d = ezc3d.c3d(str(opensim_data / "test_walking.c3d"))
    labels = list(c3d["parameters"]["POINT"]["LABELS"]["value"])
    points = c3d["data"]["points"][:3].transpose(2, 1, 0)[:, [labels.index(n) for n in table.names]]
    np.testing.assert_array_equal(np.isnan(table.xyz), np.isnan(points))
    np.testing.assert_allclose(table.xyz, points, atol=1e-9)
    assert not np.isnan(read_trc(opensim_data / "test_walking.trc").xyz).any()


def test_crlf_trailing_whitespace_and_blank_lines(opensim_data, tmp_path):
    source = opensim_data / "gait10dof18musc_walk_CRLF_line_ending.trc"
    reference = read_trc(source)
    lines = source.read_text().splitlines()
    messy = lines[:5] + ["", "  "] + [line + " \t " for line in lines[5:] if line] + [""]
    (tmp_path / "crlf.trc").write_bytes("\r\n".join(messy).encode())
    table = read_trc(tmp_path / "crlf.trc")
    assert table.names == reference.names and table.rate == 60.0
    np.testing.assert_array_equal(table.xyz, reference.xyz)


def test_wrong_header_counts_and_ragged_rows(tmp_path):
    path = tmp_path / "ragged.trc"
    path.write_text(
        "PathFileType\t4\t(X/Y/Z)\tragged.trc\n"
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame"
        "\tOrigNumFrames\n"
        "200\t200\t99\t7\tmm\t200\t1\t99\n"
        "Frame#\tTime\tA\t\t\tB\t\t\n"
        "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n"
        "1\t0\t1\t2\t3\n"  # short row: B missing
        "2\t0.005\t1\t2\t3\t4\t5\t6\t7\t8\t9\n"  # long row: extra values ignored
        "3\t0.01\t0\t0\t0\tnan\tNaN\tNAN\n"
        "4"  # a frame number alone, and no final newline
    )
    table = read_trc(path)
    assert table.names == ["A", "B"] and table.rate == 200.0 and table.n_frames == 4
    assert np.isnan(table.xyz[3]).all()
    assert np.isnan(table.xyz[0, 1]).all() and np.isnan(table.xyz[2, 1]).all()
    np.testing.assert_array_equal(table.xyz[1], [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(table.xyz[2, 0], [0, 0, 0])
    assert np.isnan(read_trc(path, zeros_missing=True).xyz[2, 0]).all()


def test_header_without_the_coordinate_line(tmp_path):
    path = tmp_path / "short.trc"
    path.write_text("PathFileType\t4\t(X/Y/Z)\tx\nDataRate\n100\nFrame#\tTime\tA\n"
                    "1\t0\t1\t2\t3\n2\t0.01\t4\t5\t6\n")
    np.testing.assert_array_equal(read_trc(path).xyz[:, 0], [[1, 2, 3], [4, 5, 6]])


def test_rate_from_the_time_column(tmp_path):
    path = tmp_path / "norate.trc"
    path.write_text("PathFileType\t4\t(X/Y/Z)\tx\nDataRate\tUnits\n\tmm\nFrame#\tTime\tA\t\t\n"
                    "\t\tX1\tY1\tZ1\n1\t0\t1\t2\t3\n2\t0.04\t1\t2\t3\n3\t0.08\t1\t2\t3\n")
    assert read_trc(path).rate == pytest.approx(25.0)


def test_read_errors_name_the_file_and_line(tmp_path):
    with pytest.raises(InputError, match="missing.trc: file not found"):
        read_trc(tmp_path / "missing.trc")
    bad = tmp_path / "bad.trc"
    bad.write_text("hello\n")
    with pytest.raises(InputError, match=r"bad.trc:1: not a TRC file"):
        read_trc(bad)
    bad.write_text("PathFileType\t4\t(X/Y/Z)\tx\nDataRate\n100\nFrame#\tTime\tA\t\t\n"
                   "\t\tX1\tY1\tZ1\n1\t0\t1\t2\t3\n2\t0.01\t1\tabc\t3\n")
    with pytest.raises(InputError, match=r"bad.trc:7: not a number: 'abc'"):
        read_trc(bad)
    bad.write_text("PathFileType\t4\t(X/Y/Z)\tx\nDataRate\n100\n")
    with pytest.raises(InputError, match="bad.trc:.*header"):
        read_trc(bad)
