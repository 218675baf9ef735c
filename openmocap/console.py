"""The command line's console: Ctrl-C handled in one place, and messages a dead terminal
cannot stop.

- :func:`interrupts` makes Ctrl-C (SIGINT) a :class:`KeyboardInterrupt`, except while the
  main thread is importing a module or compiling with numba: an interrupt raised there can
  be swallowed (an import lock's callback, llvmlite's ctypes callbacks ignore it, and the
  run goes on to write its output) or turned into an ``ImportError`` (numpy reports a "bad
  install"). There it is held back and raised again 50 ms later, until that is over.
- :func:`say` prints a line to stderr (or stdout) and ignores a broken pipe or a closed
  terminal: a ``capture ... | tee log`` whose ``tee`` died with the Ctrl-C must still finish
  its files.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from types import FrameType
from typing import TextIO

RETRY_S = 0.05
"""An interrupt held back during an import is raised again after this long, s."""


HOLD_IN = ("<frozen importlib", f"{os.sep}numba{os.sep}", f"{os.sep}llvmlite{os.sep}")
"""Code an interrupt must not be raised in (file names containing these): the import
machinery, and numba's compiler, whose llvmlite ctypes callbacks swallow it."""


def _held(frame: FrameType | None) -> bool:
    """Whether ``frame`` (the main thread's) runs inside code listed in :data:`HOLD_IN`."""
    while frame is not None:
        name = frame.f_code.co_filename
        if any(part in name for part in HOLD_IN):
            return True
        frame = frame.f_back
    return False


_finished = False


def finished() -> None:
    """The command's output is published: a Ctrl-C from now on changes nothing (it would
    turn a complete run into exit status 130 beside its file)."""
    global _finished
    _finished = True


def _on_sigint(signum: int, frame: FrameType | None) -> None:
    if _finished:
        return
    if _held(frame):
        timer = threading.Timer(RETRY_S, os.kill, (os.getpid(), signal.SIGINT))
        timer.daemon = True
        timer.start()
        return
    raise KeyboardInterrupt


@contextlib.contextmanager
def interrupts(program: bool = False) -> Iterator[None]:
    """Ctrl-C raises :class:`KeyboardInterrupt`, never inside an import (see the module), nor
    once :func:`finished` is called; the previous handler comes back at the end -- for the
    ``program`` itself (nothing of ours runs after it), Ctrl-C is ignored from then on.
    Outside the main thread: nothing changes."""
    global _finished
    _finished = False
    try:
        previous = signal.signal(signal.SIGINT, _on_sigint)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN if program else previous)


def settle(timeout: float = 2.0) -> None:
    """Wait (at most ``timeout`` s in all) for the other Python threads to end: after an
    interrupt they are stopping, and one still in native code when the interpreter exits
    aborts the process (``terminate called without an active exception``)."""
    deadline = time.monotonic() + timeout
    for thread in threading.enumerate():
        if thread is threading.current_thread() or isinstance(thread, threading.Timer):
            continue
        left = deadline - time.monotonic()
        if left <= 0:
            return
        thread.join(left)


def exit_now(status: int) -> None:
    """Flush the console and end the process with ``status`` at once, without the
    interpreter's teardown (after an interrupt a native library's static destructors can
    find a thread of theirs still running and abort: ``terminate called without an active
    exception``, status 134). Only for the program itself, never under a caller."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):
            stream.flush()
    os._exit(status)


def is_terminal(stream: object) -> bool:
    """Whether ``stream`` is a terminal (False for files, pipes and closed streams): progress
    bars are drawn on a terminal only (SPEC section 5)."""
    try:
        return bool(stream.isatty())  # type: ignore[attr-defined]
    except (AttributeError, ValueError, OSError):
        return False


def say(message: str, stream: TextIO | None = None) -> None:
    """Print ``message`` (to stderr by default) and flush; a broken pipe, a closed or gone
    terminal (``OSError``, ``ValueError`` on a closed file) is ignored, and the stream is
    pointed at ``os.devnull`` so that nothing else trips on it (nor Python at exit)."""
    stream = sys.stderr if stream is None else stream
    try:
        print(message, file=stream, flush=True)
    except (OSError, ValueError):
        silence(stream)


def silence(stream: TextIO) -> None:
    """Point the console ``stream`` (sys.stdout or sys.stderr) at ``os.devnull``."""
    with contextlib.suppress(OSError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, stream.fileno())
        os.close(devnull)


__all__ = ["exit_now", "interrupts", "say", "settle", "silence"]
