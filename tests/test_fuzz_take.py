"""Property-based: a take folder (SPEC section 1) of random shape and content either reads, every
frame of it, or raises the project's one-line InputError naming the path -- nothing else."""

from __future__ import annotations

import math
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from openmocap.cameras.playback import PlaybackCamera
from openmocap.errors import InputError
from openmocap.take import open_take

PNG = cv2.imencode(".png", np.full((24, 32), 7, np.uint8))[1].tobytes()
OTHER_SIZE = cv2.imencode(".png", np.zeros((10, 10), np.uint8))[1].tobytes()
COLOUR = cv2.imencode(".png", np.zeros((24, 32, 3), np.uint8))[1].tobytes()
DEEP = cv2.imencode(".png", np.zeros((24, 32), np.uint16))[1].tobytes()

# Mostly good frames, so that most takes get as far as their frames.
contents = st.one_of(
    *[st.just(PNG)] * 5,
    st.just(OTHER_SIZE), st.just(COLOUR), st.just(DEEP), st.just(b""),
    st.binary(max_size=64), st.just(PNG[: len(PNG) // 2]),
    st.builds(lambda i, b: PNG[:i] + bytes([b]) + PNG[i + 1:],
              st.integers(0, len(PNG) - 1), st.integers(0, 255)),
)
names = st.one_of(
    *[st.integers(0, 12).map(lambda i: f"frame_{i:06d}.png")] * 3,
    st.integers(0, 12).map(lambda i: f"frame_{i}.png"),
    st.sampled_from(["frame_.png", "frame_x.png", "frame_-1.png", "notes.txt", ".hidden.png",
                     "frame_000001.PNG", "frame_1e3.png"]),
)
camera = st.dictionaries(names, contents, min_size=1, max_size=8)
toml_values = st.one_of(
    st.just(""), st.just("rate = 100.0\n"), st.just("rate = 0\n"), st.just("rate = nan\n"),
    st.just("rate = inf\n"), st.just('rate = "fast"\n'), st.just("rate = true\n"),
    st.just('cameras = ["cam0", "cam1"]\n'), st.just('cameras = ["cam0", "cam0"]\n'),
    st.just("cameras = [1, 2]\n"), st.just('cameras = "cam0"\n'), st.just("cameras = []\n"),
    st.just("[cameras]\n"), st.text(max_size=40),
)


@st.composite
def takes(draw) -> dict:
    return {
        "manifest": draw(st.none() | st.none() | st.lists(toml_values, max_size=3).map("".join)),
        "cameras": draw(st.dictionaries(st.sampled_from(["cam0", "cam1", "cam2", "x", "cam 3"]),
                                        camera, max_size=3)),
        "video": draw(st.none() | st.none() | st.none() | st.binary(max_size=32)),
    }


def build(root: Path, spec: dict) -> Path:
    take = root / "take"
    take.mkdir()
    if spec["manifest"] is not None:
        (take / "take.toml").write_text(spec["manifest"])
    for name, files in spec["cameras"].items():
        (take / name).mkdir()
        for file, data in files.items():
            (take / name / file).write_bytes(data)
    if spec["video"] is not None:
        (take / "cam9.avi").write_bytes(spec["video"])
    return take


def read_everything(take_path: Path) -> None:
    take = open_take(take_path)
    assert take.n_frames >= 1 and take.cameras and len(set(take.cameras)) == len(take.cameras)
    assert math.isfinite(take.rate) and take.rate > 0
    for name in take.cameras:
        camera = PlaybackCamera(take, name)
        with camera:
            frames = 0
            while (frame := camera.grab()) is not None:
                assert frame.image.dtype == np.uint8 and frame.image.shape == camera.size[::-1]
                frames += 1
        assert frames == take.n_frames


@settings(max_examples=300, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(spec=takes())
def test_a_take_reads_or_says_why_in_one_line(spec: dict) -> None:
    root = Path(tempfile.mkdtemp(prefix="fuzz_take_"))
    try:
        take = build(root, spec)
        try:
            read_everything(take)
            event("read")
        except InputError as err:
            message = str(err)
            event(f"refused: {err.problem[:24]}")
            assert "\n" not in message and message.strip()
            assert str(root) in message or message.startswith("--")
        assert sorted(p.name for p in root.iterdir()) == ["take"]  # nothing written beside it
    finally:
        shutil.rmtree(root)
