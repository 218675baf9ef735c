"""Ctrl-C and dead consoles: ``process`` and ``capture`` end cleanly whenever they are hit."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from openmocap.cameras.sparse import SparseReader
from openmocap.cli import main
from openmocap.output.trc import read_trc
from openmocap.synthetic.take import render_take
from openmocap.take import open_take

RUNS = 50
PARALLEL = 3
DIAGNOSE = {**os.environ, "PYTHONFAULTHANDLER": "1"}
"""A child that aborts prints its threads' stacks."""


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2-camera, 60-frame take."""
    return render_take(tmp_path_factory.mktemp("signals") / "take", n_cameras=2, n_frames=60)


def started(process: subprocess.Popen, timeout: float = 120.0) -> float:
    """Wait until ``process`` runs openmocap's main() (it has loaded numpy, which only
    main() imports); the time it took, s."""
    begin = time.monotonic()
    maps = Path(f"/proc/{process.pid}/maps")
    while process.poll() is None and time.monotonic() - begin < timeout:
        try:
            if "_multiarray_umath" in maps.read_text():
                break
        except OSError:
            pass
        time.sleep(0.01)
    return time.monotonic() - begin


def clean(err: str) -> bool:
    return not any(sign in err for sign in ("Traceback", "terminate called", "Fatal Python"))


def test_ctrl_c_on_process_at_any_moment_exits_130_and_leaves_nothing(
        take: Path, tmp_path: Path) -> None:
    timed = tmp_path / "timed.trc"
    process = subprocess.Popen(["openmocap", "process", str(take), "-o", str(timed), "--quiet"],
                               stderr=subprocess.PIPE, text=True)
    started(process)
    begin = time.monotonic()
    _, err = process.communicate(timeout=300)
    run = time.monotonic() - begin  # from main() to the end
    assert process.returncode == 0, err
    rng = random.Random(16)

    def interrupt(k: int) -> tuple[int, str, float, list[str]]:
        out = tmp_path / f"out{k}.trc"
        child = subprocess.Popen(["openmocap", "process", str(take), "-o", str(out),
                                  "--quiet"], stderr=subprocess.PIPE, text=True,
                                 env=DIAGNOSE)
        started(child)
        delay = rng.uniform(0.0, run)
        time.sleep(delay)
        if child.poll() is None:
            child.send_signal(signal.SIGINT)
        _, err = child.communicate(timeout=120)
        left = sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(out.name)
                      or p.name.startswith(f".{out.name}."))
        return child.returncode, err, delay, left

    with ThreadPoolExecutor(PARALLEL) as pool:
        results = list(pool.map(interrupt, range(RUNS)))
    interrupted = 0
    for k, (status, err, delay, left) in enumerate(results):
        where = f"run {k}, SIGINT {delay:.2f} s after main() started: status {status}, " \
                f"{err!r}, left {left}"
        assert clean(err), where
        if status == 0:  # it had finished (or all but) when the signal came: a whole file
            assert left == [f"out{k}.trc"] and read_trc(tmp_path / left[0]).n_frames == 60, \
                where
            continue
        interrupted += 1
        assert status == 130 and err == "openmocap: interrupted\n" and left == [], where
    assert interrupted >= RUNS // 2


def run_capture(take: Path, delay_range: tuple[float, float], rng: random.Random,
                **popen: object) -> tuple[subprocess.Popen, float]:
    child = subprocess.Popen(["openmocap", "capture", "--cameras", "2", "-o", str(take)],
                             text=True, env=DIAGNOSE, **popen)
    started(child)
    delay = rng.uniform(*delay_range)
    time.sleep(delay)
    return child, delay


def stored_frames(path: Path) -> int:
    """Frames a capture has written so far to a camera's sparse file (0 before its header)."""
    if not path.is_file() or path.stat().st_size < 16:
        return 0
    with SparseReader(path) as reader:
        return reader.n_frames


def assert_finished(take: Path) -> None:
    """The take, its capture.toml and its live TRC are whole, and no partial file is left."""
    summary = tomllib.loads((take / "capture.toml").read_text())
    assert summary["stopped_by"] == "Ctrl-C"
    n = open_take(take).n_frames
    assert n == summary["frames"]
    trc = take.with_name(take.name + ".trc")
    assert not trc.with_name(trc.name + ".partial").exists()
    if n:
        assert read_trc(trc).n_frames == n


def test_ctrl_c_on_capture_at_any_moment_finishes_its_files(tmp_path: Path) -> None:
    rng = random.Random(1)

    def interrupt(k: int) -> tuple[int, str, float, Path]:
        take = tmp_path / f"take{k}"
        child, delay = run_capture(take, (0.0, 6.0), rng, stderr=subprocess.PIPE)
        child.send_signal(signal.SIGINT)
        _, err = child.communicate(timeout=120)
        return child.returncode, err, delay, take

    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(interrupt, range(6)))
    for status, err, delay, take in results:
        where = f"SIGINT {delay:.2f} s in: status {status}, {err[-500:]!r}"
        assert clean(err), where
        if status == 130:  # before recording began: nothing is left
            assert err.endswith("openmocap: interrupted\n"), where
            assert not take.exists() and not list(tmp_path.glob(f"{take.name}.trc*")), where
        else:
            assert status == 0, where
            assert_finished(take)


def test_a_capture_whose_console_pipe_died_still_finishes_its_files(tmp_path: Path) -> None:
    # As 'capture ... 2>&1 | tee log' when Ctrl-C kills tee first: every later print and
    # progress update meets a broken pipe.
    take = tmp_path / "piped"
    read, write = os.pipe()
    try:
        child = subprocess.Popen(["openmocap", "capture", "--cameras", "2", "-o", str(take)],
                                 stdout=write, stderr=write)
    finally:
        os.close(write)
    try:
        try:
            deadline = time.monotonic() + 120
            while stored_frames(take / "cam0.runs") < 30:
                assert child.poll() is None and time.monotonic() < deadline
                time.sleep(0.1)
        finally:
            os.close(read)  # the reader is gone
        time.sleep(1.0)  # the progress bar writes into the dead pipe meanwhile
        child.send_signal(signal.SIGINT)
        assert child.wait(120) == 0
    finally:  # a failed check must not leave a capture running (it records until killed)
        if child.poll() is None:
            child.kill()
            child.wait()
    assert_finished(take)


def test_a_one_camera_capture_keeps_its_frames_warns_and_exits_3(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    take = tmp_path / "one"
    assert main(["capture", "--cameras", "1", "--frames", "20", "-o", str(take)]) == 3
    err = capsys.readouterr().err
    assert "1 camera cannot triangulate: no 3D markers will be written" in err
    warning = [line for line in err.splitlines() if line.startswith("openmocap: warning:")]
    assert len(warning) == 1 and "no 3D marker was written" in warning[0]
    assert open_take(take).n_frames == 20 and (take / "capture.toml").is_file()
    assert not list(tmp_path.glob("one.trc*"))  # no empty marker file, no partial
