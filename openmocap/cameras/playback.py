"""Replaying a recorded take's camera: a folder of PNGs or a video file."""

from __future__ import annotations

import time

import cv2
import numpy as np

from openmocap.cameras.base import Camera
from openmocap.errors import InputError
from openmocap.take import Take
from openmocap.types import Frame


class PlaybackCamera(Camera):
    """One camera of a take, frame by frame, as fast as it decodes.

    ``decode_seconds`` accumulates the time spent reading and decoding, so
    that throughput can be reported with decoding counted apart.
    """

    live = False

    def __init__(self, take: Take, name: str, n_frames: int | None = None) -> None:
        self.take = take
        self.name = name
        self.rate = take.rate
        self.n_frames = take.n_frames if n_frames is None else min(n_frames, take.n_frames)
        self.source = take.sources[name]
        self.decode_seconds = 0.0
        self._index = 0
        self._files = take.frame_files(name) if self.source.is_dir() else None
        self._video: cv2.VideoCapture | None = None
        self.size = self._probe_size()

    def _probe_size(self) -> tuple[int, int]:
        if self._files is not None:
            first = next(i for i, f in enumerate(self._files) if f is not None)
            image = self._read_png(first)
        else:
            self.open()
            image = self._read_video()
            self.close()
        return int(image.shape[1]), int(image.shape[0])

    def __len__(self) -> int:
        return self.n_frames

    def open(self) -> None:
        self._index = 0
        if self._files is None:
            self._video = cv2.VideoCapture(str(self.source))
            if not self._video.isOpened():
                raise InputError(self.source, "OpenCV cannot open this video")

    def close(self) -> None:
        if self._video is not None:
            self._video.release()
            self._video = None

    def grab(self) -> Frame | None:
        if self._index >= self.n_frames:
            return None
        start = time.perf_counter()
        if self._files is not None:
            image = self._read_png(self._index)
        else:
            if self._video is None:
                self.open()
            image = self._read_video()
        self.decode_seconds += time.perf_counter() - start
        frame = Frame(self.name, self._index, self._index / self.rate, image)
        self._index += 1
        return frame

    def _read_png(self, index: int) -> np.ndarray:
        path = self._files[index]  # type: ignore[index]
        if path is None:  # a frame the camera did not deliver: it saw nothing
            return np.zeros(self.size[::-1], np.uint8)
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise InputError(path, "cannot decode this PNG (corrupt or not an image)")
        return self._checked(_to_gray8(image, path), path)

    def _checked(self, image: np.ndarray, where: object) -> np.ndarray:
        """``image``, if it has the camera's size (SPEC section 1: every frame has it)."""
        size = getattr(self, "size", None)
        if size is not None and (image.shape[1], image.shape[0]) != size:
            raise InputError(str(where), f"frame is {image.shape[1]}x{image.shape[0]} px, the "
                             f"camera's frames are {size[0]}x{size[1]}")
        return image

    def _read_video(self) -> np.ndarray:
        assert self._video is not None
        ok, image = self._video.read()
        if not ok or image is None:
            raise InputError(self.source, f"cannot decode video frame {self._index}")
        return self._checked(_to_gray8(image, self.source), self.source)


def _to_gray8(image: np.ndarray, where: object) -> np.ndarray:
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code)
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    if image.dtype != np.uint8:
        raise InputError(str(where), f"unsupported pixel type {image.dtype}")
    return image
