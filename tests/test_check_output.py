"""Output paths checked before the work (``check_output``), and writers' errors that name the
user's path, never a temporary or partial file (issue 16). Tests run as root, for whom
permission bits do not stop writes: a folder as the target, a path under a regular file,
and, for what root cannot see, the checks' view of the system (``os.access``, the user)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from openmocap.errors import InputError
from openmocap.output import atomic
from openmocap.output.atomic import atomic_output, check_output, write_atomic


def files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_a_writable_place_is_returned_and_nothing_is_created(tmp_path: Path) -> None:
    assert check_output(str(tmp_path / "out.trc")) == tmp_path / "out.trc"
    existing = tmp_path / "old.trc"
    existing.write_text("an older take\n")
    assert check_output(existing) == existing
    assert existing.read_text() == "an older take\n"
    assert files(tmp_path) == ["old.trc"]


@pytest.mark.parametrize(("target", "problem"), [
    ("folder", "is a folder: give the output file's name"),
    ("missing/out.trc", "output folder does not exist"),
    ("a_file/out.trc", "cannot write: {tmp}/a_file is not a folder"),
    ("a_file/deeper/out.trc", "output folder does not exist"),
])
def test_bad_places_are_refused_naming_the_path(target: str, problem: str,
                                                tmp_path: Path) -> None:
    (tmp_path / "folder").mkdir()
    (tmp_path / "a_file").write_text("")
    path = tmp_path / target
    with pytest.raises(InputError) as caught:
        check_output(path)
    assert str(caught.value) == f"{path}: {problem.format(tmp=tmp_path)}"
    assert files(tmp_path) == ["a_file", "folder"] and files(tmp_path / "folder") == []


def test_a_read_only_file_or_folder_is_refused(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """Root may write anywhere: what os.access says for another user is simulated."""
    existing = tmp_path / "old.trc"
    existing.write_text("")
    real = os.access
    monkeypatch.setattr(atomic.os, "access",
                        lambda p, mode: False if Path(p) == existing else real(p, mode))
    with pytest.raises(InputError, match="read-only: not replacing it"):
        check_output(existing)
    monkeypatch.setattr(atomic.os, "access",
                        lambda p, mode: False if Path(p) == tmp_path else real(p, mode))
    with pytest.raises(InputError, match=r"old.trc: cannot write: the output folder is not"):
        check_output(existing)


def test_another_users_file_in_a_sticky_folder_is_refused(tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o1777)
    theirs = shared / "out.c3d"
    theirs.write_text("")
    assert check_output(theirs) == theirs  # as root (the files' owner)
    monkeypatch.setattr(atomic.os, "geteuid", lambda: os.stat(theirs).st_uid + 4242)
    with pytest.raises(InputError, match="another user's in a sticky folder"):
        check_output(theirs)
    assert check_output(shared / "new.c3d") == shared / "new.c3d"


@pytest.mark.parametrize("target", ["folder", "a_file/out.trc", "missing/out.trc"])
def test_write_atomic_names_the_final_path(target: str, tmp_path: Path) -> None:
    (tmp_path / "folder").mkdir()
    (tmp_path / "a_file").write_text("")
    path = tmp_path / target
    with pytest.raises(InputError) as caught:
        write_atomic(path, b"data")
    message = str(caught.value)
    assert message.startswith(f"{path}: cannot write: ") and ".tmp" not in message, message
    assert files(tmp_path) == ["a_file", "folder"] and files(tmp_path / "folder") == []


def test_an_error_in_the_block_leaves_no_temporary_file(tmp_path: Path) -> None:
    path = tmp_path / "out.bin"
    with pytest.raises(InputError, match=f"^{path}: cannot write: No space left"):
        with atomic_output(path) as out:
            out.write(b"half")
            raise OSError(28, "No space left on device", str(tmp_path / ".out.bin.x.tmp"))
    with pytest.raises(RuntimeError), atomic_output(path) as out:
        raise RuntimeError("not a file error: raised as it is")
    assert files(tmp_path) == []


@pytest.mark.parametrize("fmt", ["trc", "csv", "c3d"])
def test_process_into_a_folder_names_it_and_leaves_nothing(fmt: str, small_take: Path,
                                                          tmp_path: Path) -> None:
    """``-o`` naming a folder: one line naming it (not a temporary file), exit 2, no
    partial file."""
    out = tmp_path / "out"
    out.mkdir()
    done = subprocess.run([sys.executable, "-m", "openmocap", "process", str(small_take),
                           "-o", str(out), "--format", fmt, "--quiet", "--frames", "5"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    message = done.stderr.strip()
    assert message.startswith(f"openmocap: error: {out}: ") and "\n" not in message, message
    assert ".tmp" not in message and ".partial" not in message, message
    assert files(tmp_path) == ["out", "walk"] and files(out) == []


def test_the_output_is_checked_before_any_frame_is_processed(small_take: Path) -> None:
    """A folder as ``-o`` was found only after the whole take had been processed."""
    from openmocap.processing import process_take

    folder = small_take.with_name("a_folder")
    folder.mkdir()
    frames = []
    with pytest.raises(InputError, match="is a folder"):
        process_take(small_take, folder, on_frame=lambda done, total: frames.append(done))
    assert frames == []
    assert sorted(p.name for p in small_take.parent.iterdir()) == ["a_folder", "walk"]


def test_batch_checks_every_output_before_any_take(small_take: Path) -> None:
    from openmocap.cli import main

    out = small_take.with_name("out")
    (out / "walk.trc").mkdir(parents=True)  # where the take's output would go
    assert main(["batch", str(small_take), "-o", str(out), "--quiet"]) == 2
    assert [p.name for p in out.iterdir()] == ["walk.trc"]
