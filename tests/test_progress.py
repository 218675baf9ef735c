"""Progress output goes to a terminal only (SPEC section 5): no bar in a file or a pipe,
a bar on a terminal, the compile notice once, and no ETA before any work is done."""

from __future__ import annotations

import fcntl
import os
import pty
import select
import struct
import subprocess
import sys
import termios
from pathlib import Path

import pytest

from openmocap import cli
from openmocap.cli import _progress

ROOT = Path(__file__).resolve().parents[1]


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def _command(*argv: object) -> list[str]:
    return [sys.executable, "-m", "openmocap", *map(str, argv)]


def _has_bar(text: str) -> bool:
    return "\r" in text or "%|" in text


def test_no_bar_when_stderr_is_a_pipe(tmp_path):
    done = subprocess.run(_command("render", tmp_path / "take", "--cameras", "2", "--frames",
                                   "20"), capture_output=True, text=True, env=_env())
    assert done.returncode == 0, done.stderr
    assert not _has_bar(done.stderr), done.stderr[:300]
    assert done.stderr.strip() == f"wrote {tmp_path / 'take'}"


def test_capture_to_a_pipe_has_no_bar(tmp_path):
    done = subprocess.run(_command("capture", "--cameras", "2", "--frames", "60", "-o",
                                   tmp_path / "take"), capture_output=True, text=True,
                          env=_env(), timeout=300)
    assert done.returncode == 0, done.stderr
    assert not _has_bar(done.stderr), done.stderr[:300]


def test_calibrate_de_log_has_no_bar(tmp_path):
    """A redirected ``calibrate --method de`` log: the report and the warning, no bar."""
    take = tmp_path / "take"
    assert cli.main(["render", str(take), "--cameras", "2", "--frames", "2", "--quiet"]) == 0
    log = tmp_path / "calibrate.log"
    with log.open("w") as err:
        status = subprocess.run(_command("calibrate", take, "--method", "de", "--labels",
                                         take / "labels.toml", "--generations", "20", "-o",
                                         tmp_path / "de.toml"),
                                stderr=err, stdout=subprocess.DEVNULL, env=_env()).returncode
    text = log.read_text()
    assert status in (0, 3), text
    assert "calibration (differential evolution)" in text
    assert not _has_bar(text), text[:300]
    assert len(text.splitlines()) < 20


def _run_on_a_terminal(argv: list[str]) -> tuple[int, str]:
    """Run ``argv`` with stdout and stderr on a pseudo-terminal (24 x 100); its output."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave,
                            env=_env())
    os.close(slave)
    out = b""
    try:
        while select.select([master], [], [], 300)[0]:
            try:
                data = os.read(master, 65536)
            except OSError:  # the child closed the terminal
                break
            if not data:
                break
            out += data
    finally:
        os.close(master)
    return proc.wait(), out.decode(errors="replace")


def test_a_bar_on_a_terminal(tmp_path):
    status, out = _run_on_a_terminal(_command("render", tmp_path / "take", "--cameras", "2",
                                              "--frames", "20"))
    assert status == 0, out
    assert "%|" in out and "render" in out


@pytest.fixture
def fake_terminal(monkeypatch, capsys):
    """stderr (captured) taken for a terminal; the notice not yet shown in this run."""
    monkeypatch.setattr("openmocap.console.is_terminal", lambda stream: True)
    monkeypatch.setattr(_progress, "noted", False)
    return capsys


def test_the_compile_notice_prints_once_per_run(fake_terminal):
    bars = [_progress("render", "frame", 10), _progress("process", "frame", 10)]
    for bar in bars:
        bar._slow_start()  # what the timer does after SLOW_START_S without progress
    for bar in bars:
        bar.close()
    assert fake_terminal.readouterr().err.count("compiles the numeric kernels") == 1
    later = _progress("again", "frame")
    assert later._note is None  # no second timer in this run
    later.close()


def test_no_notice_and_no_bar_off_a_terminal(monkeypatch, capsys):
    monkeypatch.setattr(_progress, "noted", False)
    bar = _progress("render", "frame", 10)  # capsys's stderr is no terminal
    assert bar._note is None
    bar._slow_start()
    bar(5, 10)
    bar.close()
    assert bar.n == 5
    assert capsys.readouterr().err == ""


def test_no_eta_from_the_wait_before_the_first_unit(fake_terminal):
    bar = _progress("wand: detect", "frame", 1000)
    bar.bar.start_t -= 3600.0  # an hour compiling before the first frame
    bar.update(1)
    state = bar.bar.format_dict
    assert state["elapsed"] < 600  # the clock started with the first frame done
    assert state["n"] == 1 and state["initial"] == 1  # so no rate, no ETA, yet
    assert "<?" in str(bar.bar)
    bar.update(1)
    assert bar.n == 2 and bar.bar.n == 2
    bar.close()
