"""Every output format fails cleanly on an unwritable or full location (tests run as root, so
"unwritable" is a path under a regular file or in /proc, and "full" is a file-size limit)."""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from openmocap.errors import InputError
from openmocap.labels.bvh import read_bvh
from openmocap.processing import make_writer

FORMATS = ["trc", "c3d", "csv", "bvh"]
NAMES = ["Hips", "LeftHip", "LeftKnee", "Head"]


def packaged_skeleton() -> Path:
    with resources.as_file(resources.files("openmocap.synthetic") / "data"
                           / "cmu_131_01_walk.bvh") as path:
        return Path(path)


@pytest.mark.parametrize("fmt", FORMATS)
def test_a_path_under_a_file_is_refused_before_any_frame(fmt: str, tmp_path: Path) -> None:
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")
    skeleton = read_bvh(packaged_skeleton()).skeleton
    with pytest.raises(InputError, match="cannot write"):
        make_writer(fmt, blocker / f"out.{fmt}", NAMES, 100.0, "mm", skeleton)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["not_a_folder"]


def run_cli(args: list[str], file_limit: int | None = None) -> subprocess.CompletedProcess:
    def limit() -> None:
        if file_limit is not None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a too-big write then fails (EFBIG)
            resource.setrlimit(resource.RLIMIT_FSIZE, (file_limit, file_limit))

    return subprocess.run([sys.executable, "-m", "openmocap", *args], capture_output=True,
                          text=True, preexec_fn=limit, timeout=300,
                          env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"})


def skeleton_args(fmt: str) -> list[str]:
    return ["--skeleton", str(packaged_skeleton())] if fmt == "bvh" else []


@pytest.mark.parametrize("fmt", ["trc", "c3d", "csv", "bvh"])
def test_a_full_disk_leaves_nothing_under_the_final_name(fmt: str, small_take: Path,
                                                         tmp_path: Path) -> None:
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    output = out_dir / f"walk.{fmt}"
    done = run_cli(["process", str(small_take), "--format", fmt, "-o", str(output), "--quiet",
                    *skeleton_args(fmt)], file_limit=4096)
    assert done.returncode == 2, done.stderr
    message = done.stderr.strip()
    assert message.startswith("openmocap: error:") and "\n" not in message, message
    assert "too large" in message.lower() and str(output) in message, message
    assert list(out_dir.iterdir()) == []  # no final file, no partial, no temporary file


def test_proc_is_unwritable_even_for_root(small_take: Path) -> None:
    done = run_cli(["process", str(small_take), "--format", "c3d", "-o", "/proc/walk.c3d",
                    "--quiet"])
    assert done.returncode == 2
    message = done.stderr.strip()
    assert "\n" not in message and "/proc/walk.c3d" in message and "cannot write" in message
    assert not Path("/proc/walk.c3d").exists()


@pytest.mark.parametrize("fmt", FORMATS)
def test_publishing_over_a_folder_fails_without_a_trace(fmt: str, tmp_path: Path) -> None:
    """A final name that cannot be replaced (a folder): close fails naming it (not the
    temporary or partial file), and neither the partial nor a temporary file is left."""
    from openmocap.types import Markers3D

    output = tmp_path / f"taken.{fmt}"
    output.mkdir()
    (output / "keep").write_text("")
    writer = make_writer(fmt, output, NAMES, 100.0, "mm", read_bvh(packaged_skeleton()).skeleton)
    rng = np.random.default_rng(0)
    for _ in range(5):
        writer.write(Markers3D(NAMES, rng.uniform(0, 1000, (4, 3)), np.zeros(4),
                               np.ones((4, 3), bool)))
    with pytest.raises(InputError) as caught:
        writer.close()
    assert str(caught.value) == f"{output}: cannot write: it is a folder"
    assert [p.name for p in tmp_path.iterdir()] == [f"taken.{fmt}"]
    assert [p.name for p in output.iterdir()] == ["keep"]
