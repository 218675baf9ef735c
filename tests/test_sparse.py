"""Sparse frames (SPARSE-FRAMES.md): the store, detection on runs, and takes stored so."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from openmocap.cameras.playback import PlaybackCamera
from openmocap.cameras.sparse import CHUNK_FRAMES, SparseFrame, SparseReader, SparseWriter
from openmocap.cli import main
from openmocap.errors import InputError
from openmocap.take import open_take
from openmocap.take_command import convert_take
from openmocap.tracking.threshold import detect_blobs, detect_sparse

REPO = Path(__file__).resolve().parents[1]
FLOOR = 40


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A rendered 3-camera PNG take (clutter and sensor noise on) and its sparse copy."""
    folder = tmp_path_factory.mktemp("sparse")
    assert main(["render", str(folder / "png"), "--cameras", "3", "--frames", "60", "--seed",
                 "4", "--speed", "2", "--quiet"]) == 0
    convert_take(folder / "png", folder / "sparse", "sparse", floor=FLOOR)
    return folder


def images(take: Path) -> dict[str, list[np.ndarray]]:
    opened = open_take(take)
    out = {}
    for name in opened.cameras:
        with PlaybackCamera(opened, name) as camera:
            out[name] = [np.asarray(camera.grab().image) for _ in range(len(camera))]
    return out


def test_png_to_sparse_to_png_keeps_every_pixel_at_or_above_the_floor(rendered: Path) -> None:
    convert_take(rendered / "sparse", rendered / "back", "png")
    before, after = images(rendered / "png"), images(rendered / "back")
    assert list(before) == list(after) == ["cam0", "cam1", "cam2"]
    kept = 0
    for name in before:
        for a, b in zip(before[name], after[name], strict=True):
            np.testing.assert_array_equal(b, np.where(a >= FLOOR, a, 0))
            kept += int((a >= FLOOR).sum())
    assert kept > 0
    assert (rendered / "back" / "calibration.toml").read_bytes() == \
        (rendered / "png" / "calibration.toml").read_bytes()
    sparse = sum(p.stat().st_size for p in (rendered / "sparse").glob("*.runs"))
    pngs = sum(p.stat().st_size for p in (rendered / "png").rglob("*.png"))
    assert sparse < pngs / 20


@pytest.mark.parametrize("threshold", [FLOOR - 1, FLOOR, 80, 150])
def test_process_writes_the_same_trc_from_the_png_and_the_sparse_take(
        rendered: Path, tmp_path: Path, threshold: int) -> None:
    outputs = []
    for storage in ("png", "sparse"):
        out = tmp_path / f"{storage}.trc"
        assert main(["process", str(rendered / storage), "-o", str(out), "--threshold",
                     str(threshold), "--quiet"]) == 0
        outputs.append(out.read_bytes().split(b"\n", 1)[1])  # line 1 names the file
    assert outputs[0] == outputs[1]
    assert outputs[0].count(b"\n") > 60


def test_a_threshold_under_the_floor_is_refused_in_one_line(
        rendered: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "low.trc"
    assert main(["process", str(rendered / "sparse"), "-o", str(out), "--threshold",
                 str(FLOOR - 2), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"floor of cam0's sparse frames ({FLOOR})" in err
    assert not out.exists() and not list(tmp_path.iterdir())


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), floor=st.integers(1, 200),
       above=st.integers(-1, 55), binary=st.booleans())
def test_detection_on_runs_is_detection_on_the_painted_image(
        seed: int, floor: int, above: int, binary: bool) -> None:
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (37, 70)).astype(np.uint8)
    image[rng.random(image.shape) < 0.6] = 0  # blobs of every shape, touching the borders
    threshold = min(floor + above, 255)
    frame = SparseFrame.from_image("cam0", 0, 0.0, image, floor)
    np.testing.assert_array_equal(frame.image, np.where(image >= floor, image, 0))
    centroid = "binary" if binary else "weighted"
    expected = detect_blobs(image, threshold, 2, 300, centroid)
    found = detect_sparse(frame, threshold, 2, 300, centroid)
    np.testing.assert_array_equal(found.xy, expected.xy)
    np.testing.assert_array_equal(found.area, expected.area)


def write_store(path: Path, frames: dict[int, np.ndarray], floor: int = FLOOR) -> None:
    store = SparseWriter(path, (64, 48), floor)
    for index, image in frames.items():
        sparse = SparseFrame.from_image("cam0", index, 0.0, image, floor)
        store.add(index, sparse.runs, sparse.values)
    store.close()


def blob_frames(n: int, skip: set[int] = frozenset()) -> dict[int, np.ndarray]:
    out = {}
    for i in range(n):
        if i in skip:
            continue
        image = np.zeros((48, 64), np.uint8)
        cv2.circle(image, (5 + i % 50, 20), 3, 200, -1)
        image[0, : 1 + i % 7] = 90  # a run at the row's start, of every length
        out[i] = image
    return out


def test_a_frame_the_camera_did_not_deliver_is_missing_and_counted(tmp_path: Path) -> None:
    path = tmp_path / "cam0.runs"
    frames = blob_frames(130, skip={7, 60, 61})
    write_store(path, frames)
    reader = SparseReader(path)
    assert reader.n_frames == 130 and reader.missing == 3 and reader.missing_frames() == [7, 60, 61]
    for i in range(130):
        found = reader.read(i)
        assert (found is None) == (i not in frames)
    reader.close()
    (tmp_path / "take.toml").write_text('rate = 100.0\ncameras = ["cam0"]\n')
    take = open_take(tmp_path)
    assert take.n_frames == 130
    assert any("cam0 3 (frame 7, 60, 61)" in w for w in take.warnings)


def test_a_torn_last_chunk_loses_only_itself(tmp_path: Path) -> None:
    path = tmp_path / "cam0.runs"
    write_store(path, blob_frames(2 * CHUNK_FRAMES + 10))
    data = path.read_bytes()
    path.write_bytes(data[:-7])  # a crash while the last chunk was written
    reader = SparseReader(path)
    assert reader.n_frames == 2 * CHUNK_FRAMES and "cut short" in reader.torn
    reader.close()
    broken = bytearray(data)
    broken[-3] ^= 0xFF  # whole, but not what was written
    path.write_bytes(bytes(broken))
    reader = SparseReader(path)
    assert reader.n_frames == 2 * CHUNK_FRAMES and "checksum" in reader.torn
    reader.close()
    (tmp_path / "take.toml").write_text('rate = 100.0\ncameras = ["cam0"]\n')
    take = open_take(tmp_path)
    assert take.n_frames == 2 * CHUNK_FRAMES
    assert any("fails its checksum" in w for w in take.warnings)


def test_a_corrupt_chunk_inside_the_file_is_an_error_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "cam0.runs"
    write_store(path, blob_frames(3 * CHUNK_FRAMES))
    data = bytearray(path.read_bytes())
    data[16 + 40] ^= 0xFF  # inside the first chunk's payload
    path.write_bytes(bytes(data))
    reader = SparseReader(path)
    assert reader.read(2 * CHUNK_FRAMES) is not None  # the others read
    with pytest.raises(InputError, match=r"cam0.runs: the chunk of frames 0-49 is corrupt"):
        reader.read(3)
    reader.close()
    path.write_bytes(b"PNG not this")
    with pytest.raises(InputError, match="not a sparse frame file"):
        SparseReader(path)


def doc_reader():
    """The reader SPARSE-FRAMES.md prints, run as it is written there."""
    text = (REPO / "SPARSE-FRAMES.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    assert len(code.splitlines()) < 50
    scope: dict = {}
    exec(code, scope)  # noqa: S102 - the documentation's own example
    return scope["read_frame"]


def test_the_documented_reader_reads_what_the_project_writes(tmp_path: Path) -> None:
    read_frame = doc_reader()
    path = tmp_path / "cam0.runs"
    frames = blob_frames(120, skip={3, 77})
    write_store(path, frames)
    for i in (0, 3, 49, 50, 77, 119, 500):
        got = read_frame(path, i)
        if i in frames:
            np.testing.assert_array_equal(got, np.where(frames[i] >= FLOOR, frames[i], 0))
        else:
            assert got is None


def test_take_convert_refuses_what_it_cannot_do(rendered: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture) -> None:
    cases = [
        (["--to", "sparse", "--floor", str(FLOOR - 5)], f"under the source's floor ({FLOOR})"),
        (["--to", "png", "--floor", "50"], "--floor: is for --to sparse"),
        (["--to", "sparse", "--floor", "0"], "--floor: must be 1-255"),
    ]
    for extra, message in cases:
        out = tmp_path / "out"
        assert main(["take", "convert", str(rendered / "sparse"), "-o", str(out), *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
        assert not out.exists() and not (tmp_path / "out.partial").exists()
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    assert main(["take", "convert", str(rendered / "png"), "-o", str(tmp_path / "full"),
                 "--to", "sparse"]) == 2
    assert "already exists" in capsys.readouterr().err


def test_capture_writes_sparse_by_default_and_png_on_request(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture
                                                            ) -> None:
    assert main(["capture", "--cameras", "2", "--frames", "30", "-o", str(tmp_path / "a"),
                 "--no-live", "--quiet"]) == 0
    assert sorted(p.name for p in (tmp_path / "a").glob("*.runs")) == ["cam0.runs", "cam1.runs"]
    with SparseReader(tmp_path / "a" / "cam0.runs") as reader:
        assert reader.floor == 40  # half the detection threshold, 80
    assert main(["capture", "--cameras", "2", "--frames", "30", "-o", str(tmp_path / "b"),
                 "--no-live", "--format", "png", "--quiet"]) == 0
    assert len(list((tmp_path / "b" / "cam1").glob("frame_*.png"))) == 30
    assert main(["capture", "--cameras", "2", "--frames", "30", "-o", str(tmp_path / "c"),
                 "--format", "png", "--floor", "30", "--quiet"]) == 2
    assert "--floor: is for --format sparse" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def stored(path: Path) -> int:
    with SparseReader(path) as reader:
        return reader.n_frames


def test_a_capture_killed_mid_take_leaves_a_take_that_processes(tmp_path: Path) -> None:
    take = tmp_path / "killed"
    process = subprocess.Popen([sys.executable, "-m", "openmocap", "capture", "--cameras", "2",
                                "-o", str(take), "--quiet"], stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        runs = take / "cam1.runs"
        while not (runs.is_file() and runs.stat().st_size > 16
                   and stored(runs) >= 3 * CHUNK_FRAMES):
            assert process.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    opened = open_take(take)
    assert opened.n_frames >= 3 * CHUNK_FRAMES and opened.n_frames % CHUNK_FRAMES == 0
    out = tmp_path / "killed.trc"
    assert main(["process", str(take), "-o", str(out), "--quiet"]) == 0
    assert out.read_text().count("\n") >= opened.n_frames


def test_a_chunk_of_a_sparse_take_is_that_chunk_of_the_png_take(rendered: Path) -> None:
    """What ``batch --chunks`` runs on each worker reads a sparse take from the chunk's
    first frame, as it reads PNG folders."""
    from openmocap.processing import process_chunk

    chunks = [process_chunk(rendered / storage, 23, 51) for storage in ("png", "sparse")]
    assert chunks[0].names == chunks[1].names and chunks[0].xyz.shape[0] == 28
    np.testing.assert_array_equal(chunks[0].xyz, chunks[1].xyz)
    assert np.isfinite(chunks[1].xyz).any()
