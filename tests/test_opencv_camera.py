"""Generic cameras through OpenCV: conversion to 8-bit gray, timestamps, no camera."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from openmocap.cameras.opencv import OpenCVCamera, parse_index, to_gray8
from openmocap.cli import main
from openmocap.errors import InputError


def colour_video(path: Path, n: int = 12, size: tuple[int, int] = (64, 48)) -> list[np.ndarray]:
    """A lossless (FFV1) colour video; returns its BGR frames."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 25.0, size, True)
    assert writer.isOpened(), "this OpenCV cannot write FFV1"
    rng = np.random.default_rng(0)
    frames = []
    for k in range(n):
        image = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
        image[:, :, 1] = k * 20  # green carries the frame number
        writer.write(image)
        frames.append(image)
    writer.release()
    return frames


def test_a_video_source_gives_gray_frames_stamped_on_arrival(tmp_path: Path) -> None:
    path = tmp_path / "colour.mkv"
    sent = colour_video(path)
    camera = OpenCVCamera(str(path), name="cam3", size=(320, 240), rate=50.0, exposure=10.0)
    with camera:
        assert camera.size == (64, 48) and camera.rate == pytest.approx(25.0)
        assert camera.applied == {"size": False, "rate": False, "exposure": False}
        frames = list(iter(camera.grab, None))
    assert len(frames) == len(sent)
    for k, (got, bgr) in enumerate(zip(frames, sent, strict=True)):
        assert got.camera == "cam3" and got.index == k
        assert got.image.dtype == np.uint8 and got.image.shape == (48, 64)
        expected = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(int)
        assert np.abs(got.image.astype(int) - expected).max() <= 2
    stamps = [f.timestamp for f in frames]
    assert stamps == sorted(stamps) and stamps[0] >= 0.0


def test_a_shared_epoch_dates_frames_on_the_rig_clock(tmp_path: Path) -> None:
    path = tmp_path / "colour.mkv"
    colour_video(path, n=2)
    epoch = time.perf_counter() - 100.0
    camera = OpenCVCamera(str(path), epoch=epoch)
    first = camera.grab()  # opens on first grab
    assert first.timestamp > 100.0
    camera.close()
    camera.close()


def test_to_gray8_converts_what_backends_deliver() -> None:
    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 2] = 255  # pure red
    assert to_gray8(bgr).tolist() == cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).tolist()
    bgra = np.dstack([bgr, np.full((4, 5), 7, np.uint8)])
    assert to_gray8(bgra).tolist() == to_gray8(bgr).tolist()
    deep = np.full((4, 5), 0xABCD, np.uint16)
    assert to_gray8(deep).max() == 0xAB and to_gray8(deep).dtype == np.uint8
    single = np.full((4, 5, 1), 9, np.uint8)
    assert to_gray8(single).shape == (4, 5)
    with pytest.raises(ValueError, match="2-channel"):
        to_gray8(np.zeros((4, 5, 2), np.uint8))
    with pytest.raises(ValueError, match="unsupported"):
        to_gray8(np.zeros((4, 5), np.float32))


def test_source_specs() -> None:
    assert parse_index("opencv:2") == 2
    for bad in ("opencv:", "opencv:x", "webcam:0"):
        with pytest.raises(InputError, match="expected opencv:N"):
            parse_index(bad)


def _free_index() -> int:
    """A camera index that does not open here (0 on a machine without a camera)."""
    for index in range(64):
        capture = cv2.VideoCapture(index)
        opened = capture.isOpened()
        capture.release()
        if not opened:
            return index
    pytest.fail("every camera index 0-63 opens: cannot test the no-camera error")


def test_no_camera_is_one_line_and_status_2(tmp_path: Path,
                                            capsys: pytest.CaptureFixture) -> None:
    index = _free_index()
    take = tmp_path / "take"
    assert main(["capture", "--source", f"opencv:{index}", "--duration", "1",
                 "-o", str(take)]) == 2
    err = capsys.readouterr().err
    assert err == f"openmocap: error: opencv:{index}: no camera at this index (OpenCV cannot " \
                  "open it)\n"
    assert not take.exists()  # nothing left behind
    with pytest.raises(InputError, match="cannot open this source"):
        OpenCVCamera(str(tmp_path / "none.avi")).open()
