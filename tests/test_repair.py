"""``openmocap repair``: what an interrupted run left becomes the file it would have written
(issue 16). Unit tests build the partial files a crash leaves (a writer never closed, a torn
last row); the end-to-end tests kill a real ``openmocap process`` and ``capture`` with
SIGKILL and repair what they left."""

from __future__ import annotations

import csv
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import opensim
import pytest

from openmocap.cli import main
from openmocap.errors import InputError
from openmocap.output.c3d import C3DWriter, read_c3d_points
from openmocap.output.csv import CSVWriter
from openmocap.output.repair import repair
from openmocap.output.trc import TRCWriter, read_trc
from openmocap.types import Markers3D

WRITERS = {"trc": TRCWriter, "csv": CSVWriter, "c3d": C3DWriter}


def frames(n: int = 12, seed: int = 0) -> list[Markers3D]:
    """Markers appear during the take (none, then A, then A and B), some missing."""
    rng = np.random.default_rng(seed)
    out = []
    for f in range(n):
        names = ["A", "B"][: min(f // 3, 2)]
        xyz = rng.uniform(-1500, 1500, (len(names), 3))
        xyz[rng.random(len(names)) < 0.2] = np.nan
        out.append(Markers3D(names, xyz, rng.uniform(0.1, 1, len(names)),
                             rng.random((len(names), 3)) < 0.8))
    return out


def crash(fmt: str, folder: Path, take: list[Markers3D]) -> Path:
    """The partial file a writer leaves when its process dies after ``take``."""
    folder.mkdir()
    writer = WRITERS[fmt](folder / f"take.{fmt}", [], 100.0)
    for markers in take:
        writer.write(markers)
    return writer.partial_path


def finished(fmt: str, folder: Path, take: list[Markers3D]) -> Path:
    """The file the same writer makes when it closes."""
    folder.mkdir()
    writer = WRITERS[fmt](folder / f"take.{fmt}", [], 100.0)
    for markers in take:
        writer.write(markers)
    writer.close()
    return writer.path


@pytest.mark.parametrize("fmt", ["trc", "csv"])
def test_an_intact_partial_repairs_to_the_file_close_writes(fmt: str, tmp_path: Path) -> None:
    partial = crash(fmt, tmp_path / "crashed", frames())
    done = repair(partial)
    assert done.path == tmp_path / "crashed" / f"take.{fmt}"
    assert done.line() == f"repaired {done.path}: 12 frames, 2 markers"
    assert done.path.read_bytes() == finished(fmt, tmp_path / "closed", frames()).read_bytes()
    assert partial.exists()  # left as it was


def test_a_torn_trc_row_is_dropped_and_opensim_loads_the_rest(tmp_path: Path) -> None:
    partial = crash("trc", tmp_path / "crashed", frames())
    with open(partial, "ab") as out:
        out.write(b"13\t0.120000\t12.5\t-3")  # the row the crash cut
    assert read_trc(partial).names == ["A", "B"]  # the partial itself reads, growth and all
    done = repair(partial, tmp_path / "repaired.trc")
    assert done.line() == (f"repaired {tmp_path / 'repaired.trc'}: 12 frames, 2 markers "
                           "(1 torn row dropped)")
    header = done.path.read_text().split("\n")[:3]
    assert header[0] == "PathFileType\t4\t(X/Y/Z)\trepaired.trc"
    assert header[2].split("\t") == ["100", "100", "12", "2", "mm", "100", "1", "12"]
    table = opensim.TimeSeriesTableVec3(str(done.path))
    assert table.getNumRows() == 12 and list(table.getColumnLabels()) == ["A", "B"]
    got = np.array([[table.getRowAtIndex(i)[j].to_numpy() for j in range(2)]
                    for i in range(12)])
    expected = read_trc(finished("trc", tmp_path / "closed", frames())).xyz
    np.testing.assert_array_equal(np.isnan(got), np.isnan(expected))
    np.testing.assert_allclose(got, expected, equal_nan=True)


def test_a_torn_csv_frame_is_dropped(tmp_path: Path) -> None:
    partial = crash("csv", tmp_path / "crashed", frames())
    rows = partial.read_bytes().split(b"\n")
    partial.write_bytes(b"\n".join(rows[:-2]) + b"\n" + rows[-2][:9])  # frame 11: 1.5 rows
    done = repair(partial)
    assert done.line() == f"repaired {done.path}: 11 frames, 2 markers (1 torn row dropped)"
    with open(done.path, newline="") as handle:
        got = list(csv.reader(handle))
    with open(finished("csv", tmp_path / "closed", frames()), newline="") as handle:
        whole = list(csv.reader(handle))
    assert got == whole[:-2] and got[-1][0] == "10"


def test_a_torn_spool_record_is_dropped_and_the_c3d_reads(tmp_path: Path) -> None:
    partial = crash("c3d", tmp_path / "crashed", frames())
    partial.write_bytes(partial.read_bytes()[:-7])
    done = repair(partial)
    assert done.line() == f"repaired {done.path}: 11 frames, 2 markers (1 torn row dropped)"
    points = read_c3d_points(done.path)
    expected = read_c3d_points(finished("c3d", tmp_path / "closed", frames())).table.xyz[:11]
    assert points.table.names == ["A", "B"]
    np.testing.assert_allclose(points.table.xyz, expected, atol=0.1, equal_nan=True)
    as_trc = repair(partial, tmp_path / "also.trc")  # a spool may become a TRC as well
    assert read_trc(as_trc.path).n_frames == 11


def cli(args: list[str], capsys: pytest.CaptureFixture) -> tuple[int, str]:
    status = main(["repair", *args])
    return status, capsys.readouterr().err.strip()


def test_bad_input_is_one_line_status_2_and_writes_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    empty = tmp_path / "empty.trc.partial"
    empty.write_bytes(b"")
    other = tmp_path / "notes.csv.partial"
    other.write_text("shopping list\n")
    header_only = crash("trc", tmp_path / "header", [])
    finished_trc = finished("trc", tmp_path / "done", frames(3))
    named = tmp_path / "take.trc"
    named.write_bytes(finished_trc.read_bytes())
    spool_of_bvh = tmp_path / "walk.bvh.partial"
    spool_of_bvh.write_bytes(crash("c3d", tmp_path / "spool", frames()).read_bytes())
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    for args, problem in [
        ([str(empty)], "is empty"),
        ([str(other)], "not a partial file of OpenMoCap"),
        ([str(header_only)], "holds no complete frame"),
        ([str(named)], "not a .partial file"),
        ([str(named), "-o", str(tmp_path / "copy.trc")], "a finished file?"),
        ([str(spool_of_bvh)], "give -o NAME.c3d"),
        ([str(tmp_path / "missing.trc.partial")], "file not found"),
        ([str(other), "-o", str(tmp_path / "no" / "x.csv")], ""),
    ]:
        status, message = cli(args, capsys)
        assert status == 2 and message.startswith("openmocap: error: "), (args, message)
        assert "\n" not in message and problem in message, (args, message)
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_an_existing_file_is_replaced_only_with_force(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture) -> None:
    partial = crash("trc", tmp_path / "crashed", frames())
    target = tmp_path / "crashed" / "take.trc"
    target.write_text("an older take\n")
    status, message = cli([str(partial)], capsys)
    assert status == 2 and "exists: give --force" in message
    assert target.read_text() == "an older take\n"
    status, message = cli([str(partial), "--force"], capsys)
    assert status == 0 and message == f"repaired {target}: 12 frames, 2 markers"
    assert read_trc(target).n_frames == 12


# --- a real kill -9 ----------------------------------------------------------------------


def header_end(raw: bytes, fmt: str) -> int:
    """Bytes of the partial file's header: 5 lines of TRC, 1 of CSV or of a spool."""
    at = -1
    for _ in range(5 if fmt == "trc" else 1):
        at = raw.find(b"\n", at + 1)
        if at < 0:
            return len(raw) + 1
    return at + 1


GROWN = 2048
"""Bytes past the header a partial file holds when its process is killed: a few frames with
markers (the first frames of a take without labels may have none)."""


def kill_when_grown(args: list[str], partial: Path, fmt: str, final: Path) -> None:
    """Run ``openmocap ARGS``, SIGKILL it once ``partial`` holds frames past its header."""
    process = subprocess.Popen([sys.executable, "-m", "openmocap", *args],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 600
    try:
        while time.monotonic() < deadline and process.poll() is None:
            raw = partial.read_bytes() if partial.exists() else b""
            if len(raw) > header_end(raw, fmt) + GROWN:
                process.send_signal(signal.SIGKILL)
                break
            time.sleep(0.005)
    finally:
        if process.poll() is None and time.monotonic() >= deadline:
            process.kill()
        process.wait()
    assert process.returncode == -signal.SIGKILL, process.stderr.read().decode()
    process.stderr.close()
    assert partial.exists() and not final.exists()


@pytest.mark.parametrize("fmt", ["trc", "csv", "c3d"])
def test_a_process_killed_mid_take_is_repaired(fmt: str, small_take: Path,
                                               tmp_path: Path) -> None:
    """``--no-labels``: the streaming path (with labels, process names the markers offline
    and writes only at the end)."""
    final = tmp_path / f"walk.{fmt}"
    partial = final.with_name(final.name + ".partial")
    kill_when_grown(["process", str(small_take), "-o", str(final), "--format", fmt,
                     "--no-labels", "--quiet"], partial, fmt, final)
    done = subprocess.run([sys.executable, "-m", "openmocap", "repair", str(partial)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stderr.startswith(f"repaired {final}: ") and final.exists()
    n_frames = int(done.stderr.split(": ")[1].split()[0])
    assert n_frames >= 1
    if fmt == "trc":
        table = opensim.TimeSeriesTableVec3(str(final))
        assert table.getNumRows() == n_frames
        assert table.getNumColumns() == len(read_trc(final).names)
    elif fmt == "c3d":
        assert read_c3d_points(final).table.n_frames == n_frames
    else:
        with open(final, newline="") as handle:
            rows = list(csv.DictReader(handle))
        assert rows and int(rows[-1]["frame"]) == n_frames - 1


def test_a_capture_killed_mid_take_keeps_a_repairable_live_trc(tmp_path: Path) -> None:
    take = tmp_path / "take"
    final = tmp_path / "take.trc"
    partial = tmp_path / "take.trc.partial"
    kill_when_grown(["capture", "--cameras", "2", "--frames", "300", "-o", str(take),
                     "--quiet"], partial, "trc", final)
    done = repair(partial)
    assert done.path == final and done.n_frames >= 1
    table = opensim.TimeSeriesTableVec3(str(final))
    assert table.getNumRows() == done.n_frames and table.getNumColumns() == done.n_markers
    with pytest.raises(InputError, match="exists"):
        repair(partial)
