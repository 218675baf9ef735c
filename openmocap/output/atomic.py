"""Files that appear under their final name complete, or not at all.

:func:`check_output` checks a final name before any work is done; every error of a
writer names that final name (never its temporary or partial file).
"""

from __future__ import annotations

import errno
import os
import stat
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

from openmocap.errors import InputError

_UMASK = os.umask(0o022)
os.umask(_UMASK)


def write_problem(err: OSError) -> str:
    """What went wrong writing a file, for ``InputError(final_path, ...)``."""
    if err.errno == errno.EISDIR:
        return "cannot write: it is a folder"
    return f"cannot write: {err.strerror or err}"


def check_output(path: str | Path) -> Path:
    """``path`` as a :class:`~pathlib.Path`, once it is known that a file can be written there.

    Creates nothing. Checks that ``path`` is not a folder, that its folder exists, is a
    folder and is writable, and that a file already there can be replaced (it is not
    read-only, nor someone else's in a sticky folder such as ``/tmp``).

    Raises
    ------
    InputError
        Naming ``path`` and what is wrong.
    """
    path = Path(path)
    folder = path.parent
    if path.is_dir():
        raise InputError(path, "is a folder: give the output file's name")
    if not folder.exists():
        raise InputError(path, "output folder does not exist")
    if not folder.is_dir():
        raise InputError(path, f"cannot write: {folder} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(path, "cannot write: the output folder is not writable")
    if path.exists():
        if not os.access(path, os.W_OK):
            raise InputError(path, "the file there is read-only: not replacing it")
        if not _may_replace(path):
            raise InputError(path, "the file there is another user's in a sticky folder: "
                                   "it cannot be replaced")
    return path


def _may_replace(path: Path) -> bool:
    """Whether this process may rename over ``path`` in a sticky folder (always elsewhere)."""
    folder = path.parent.stat()
    if not folder.st_mode & stat.S_ISVTX:
        return True
    uid = os.geteuid()
    return uid in (0, folder.st_uid, path.lstat().st_uid)


@contextmanager
def atomic_output(path: str | Path) -> Iterator[BinaryIO]:
    """A binary file to write; it replaces ``path`` only when the block ends cleanly.

    The data goes to a hidden temporary file beside ``path`` (same file
    system), is synced to disk, and is renamed over ``path``; on an exception
    the temporary file is removed and ``path`` is untouched. An ``OSError`` (in
    the block too) is raised as :class:`InputError` naming ``path``.
    """
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as err:
        raise InputError(path, write_problem(err)) from None
    try:
        with os.fdopen(fd, "wb") as out:
            yield out
            out.flush()
            os.fsync(out.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the usual mode
        os.replace(tmp, path)
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        raise InputError(path, write_problem(err)) from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_atomic(path: str | Path, payload: bytes) -> None:
    """Write ``payload`` to ``path`` atomically (:func:`atomic_output`)."""
    with atomic_output(path) as out:
        out.write(payload)
