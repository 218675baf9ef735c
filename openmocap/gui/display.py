"""A virtual X display (Xvfb) for screenshots, benchmarks and the OpenGL tests."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def _free_display(start: int = 90) -> int:
    for n in range(start, start + 200):
        if not Path(f"/tmp/.X{n}-lock").exists() and not Path(f"/tmp/.X11-unix/X{n}").exists():
            return n
    raise RuntimeError("no free X display number")


@contextmanager
def virtual_display(width: int = 1600, height: int = 1000, timeout: float = 15.0
                    ) -> Iterator[dict[str, str]]:
    """Run Xvfb for the block; yields the environment (``DISPLAY``, ``QT_QPA_PLATFORM=xcb``)
    for processes that should draw on it. Raises RuntimeError when Xvfb is missing or fails."""
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        raise RuntimeError("Xvfb is not installed (Debian: apt-get install xvfb xauth)")
    number = _free_display()
    process = subprocess.Popen(
        [xvfb, f":{number}", "-screen", "0", f"{width}x{height}x24", "-nolisten", "tcp",
         "-noreset"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    socket = Path(f"/tmp/.X11-unix/X{number}")
    try:
        end = time.monotonic() + timeout
        while not socket.exists():
            if process.poll() is not None:
                raise RuntimeError(f"Xvfb :{number} exited: "
                                   f"{process.stderr.read().decode(errors='replace')[-500:]}")
            if time.monotonic() > end:
                raise RuntimeError(f"Xvfb :{number} did not start in {timeout:g} s")
            time.sleep(0.05)
        env = {**os.environ, "DISPLAY": f":{number}", "QT_QPA_PLATFORM": "xcb"}
        env.pop("WAYLAND_DISPLAY", None)
        yield env
    finally:
        process.terminate()
        try:
            process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        if process.stderr is not None:
            process.stderr.close()
