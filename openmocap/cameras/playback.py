"""Replaying a recorded take's camera: a folder of PNGs, a video file or sparse frames."""

from __future__ import annotations

import time

import cv2
import numpy as np

from openmocap.cameras.base import Camera
from openmocap.cameras.sparse import SparseFrame, SparseReader
from openmocap.errors import InputError
from openmocap.take import Take
from openmocap.types import Frame


class PlaybackCamera(Camera):
    """One camera of a take, frame by frame, as fast as it decodes.

    ``decode_seconds`` accumulates the time spent reading and decoding, so
    that throughput can be reported with decoding counted apart.
    """

    live = False
    start = 0
    """The take's number of this camera's frame 0 (a range of a take starts later)."""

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
        self._sparse: SparseReader | None = None
        self.floor: int | None = None
        """The sparse frames' floor (pixels under it read as 0), or None for whole frames."""
        self.size = self._probe_size()

    def _probe_size(self) -> tuple[int, int]:
        if self.take.is_sparse(self.name):
            reader = self.take.sparse_reader(self.name)
            reader.close()
            self.floor = reader.floor
            return reader.size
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
        if self.floor is not None:
            self._reader()
        elif self._files is None:
            self._video = cv2.VideoCapture(str(self.source))
            if not self._video.isOpened():
                raise InputError(self.source, "OpenCV cannot open this video")

    def close(self) -> None:
        if self._sparse is not None:
            self._sparse.close()
            self._sparse = None
        if self._video is not None:
            self._video.release()
            self._video = None

    def grab(self) -> Frame | None:
        if self._index >= self.n_frames:
            return None
        start = time.perf_counter()
        if self.floor is not None:
            frame = self._read_sparse(self._index)
            self.decode_seconds += time.perf_counter() - start
            self._index += 1
            return frame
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

    def delivered(self, index: int) -> bool:
        """The camera delivered its frame ``index`` (a PNG folder or a sparse file may lack
        frames; a video holds every frame)."""
        if self.floor is not None:
            return self._reader().read(self.start + index) is not None
        if self._files is not None:
            return self._files[index] is not None
        return True

    def _reader(self) -> SparseReader:
        """The sparse file's reader, opened on first use (closed by :meth:`close`)."""
        if self._sparse is None:
            self._sparse = self.take.sparse_reader(self.name)
        return self._sparse

    def _read_sparse(self, index: int) -> SparseFrame:
        found = self._reader().read(self.start + index)
        if found is None:  # a frame the camera did not deliver: it saw nothing
            found = (np.zeros((0, 3), np.int32), np.zeros(0, np.uint8))
        return SparseFrame(self.name, index, index / self.rate, found[0], found[1], self.size,
                           self.floor)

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
