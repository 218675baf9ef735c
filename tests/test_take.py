from pathlib import Path

import cv2
import numpy as np
import pytest

from openmocap.cameras.playback import PlaybackCamera
from openmocap.errors import InputError
from openmocap.take import open_take


def write_frames(folder: Path, n: int, value: int = 0) -> None:
    folder.mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(folder / f"frame_{i:06d}.png"), np.full((48, 64), value + i, np.uint8))


def test_take_without_manifest_finds_cameras_in_natural_order(tmp_path: Path) -> None:
    for name, n in [("cam10", 3), ("cam2", 5), ("cam1", 4)]:
        write_frames(tmp_path / name, n)
    take = open_take(tmp_path)
    assert take.cameras == ["cam1", "cam2", "cam10"]
    assert take.rate == 100.0 and take.n_frames == 3  # the shortest camera
    assert open_take(tmp_path, rate=50.0).rate == 50.0


def test_playback_reads_pngs_and_video(tmp_path: Path) -> None:
    write_frames(tmp_path / "cam0", 4, value=10)
    writer = cv2.VideoWriter(str(tmp_path / "cam1.avi"), cv2.VideoWriter_fourcc(*"FFV1"),
                             100.0, (64, 48), isColor=False)
    for i in range(4):
        writer.write(np.full((48, 64), 10 + i, np.uint8))
    writer.release()
    (tmp_path / "take.toml").write_text('rate = 100.0\ncameras = ["cam0", "cam1"]\n')
    take = open_take(tmp_path)
    for name in take.cameras:
        with PlaybackCamera(take, name) as camera:
            assert camera.size == (64, 48)
            frames = []
            while (frame := camera.grab()) is not None:
                frames.append(frame)
        assert [f.index for f in frames] == [0, 1, 2, 3]
        assert frames[2].timestamp == pytest.approx(0.02)
        assert [int(f.image[0, 0]) for f in frames] == [10, 11, 12, 13]


@pytest.mark.parametrize(("setup", "message"), [
    (lambda p: None, "take folder not found"),
    (lambda p: p.mkdir(), "take has no cameras"),
    (lambda p: (p / "cam0").mkdir(parents=True), "take has no frames"),
    (lambda p: (p.mkdir(), (p / "take.toml").write_text("rate = \n")), "malformed TOML"),
    (lambda p: (p.mkdir(), (p / "take.toml").write_text('cameras = ["cam0"]\n')),
     "camera 'cam0' listed in take.toml has no folder or video"),
    (lambda p: (p.mkdir(), (p / "take.toml").write_text("rate = -5\n")),
     "rate must be a positive number"),
])
def test_bad_takes(tmp_path: Path, setup, message: str) -> None:
    take = tmp_path / "take"
    setup(take)
    with pytest.raises(InputError, match=message):
        open_take(take)


def test_corrupt_png_names_the_file(tmp_path: Path) -> None:
    write_frames(tmp_path / "cam0", 3)
    bad = tmp_path / "cam0" / "frame_000001.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    camera = PlaybackCamera(open_take(tmp_path), "cam0")
    camera.grab()
    with pytest.raises(InputError, match="frame_000001.png: cannot decode"):
        camera.grab()
