"""What a marker writer provides."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path

import numpy as np

from openmocap.errors import InputError
from openmocap.output.atomic import write_problem
from openmocap.types import Markers3D


def camera_use(cameras: np.ndarray | None, n_markers: int) -> np.ndarray:
    """``cameras`` as ``(n_markers, c)`` bool: which cameras each marker was triangulated from.

    A frame without markers, or without a camera array (None, or ``(m, 0)``: the cameras
    are not known), gives ``c = 0`` columns rather than failing to reshape.
    """
    if cameras is None:
        return np.zeros((n_markers, 0), bool)
    used = np.asarray(cameras, dtype=bool)
    if used.size == 0:
        return np.zeros((n_markers, used.shape[-1] if used.ndim == 2 else 0), bool)
    return used.reshape(n_markers, -1)


def publish_partial(path: Path, partial: Path, publish: Callable[[], None]) -> None:
    """Run ``publish`` (which makes ``path`` from ``partial``), then remove ``partial``.

    On an error neither is left: an ``OSError`` is raised as :class:`InputError` naming
    ``path`` (never the partial or temporary file). An interrupt (``KeyboardInterrupt``)
    keeps ``partial``, for ``openmocap repair``.
    """
    try:
        publish()
    except Exception as err:
        partial.unlink(missing_ok=True)
        if isinstance(err, OSError):
            raise InputError(path, write_problem(err)) from None
        raise
    partial.unlink(missing_ok=True)


class MarkerSink(ABC):
    """Receives each frame's markers as a run makes them: a preview, a streamer, a
    collector of the take for a step after the run. A sink that writes a file is a
    :class:`MarkerWriter`."""

    @abstractmethod
    def write(self, markers: Markers3D) -> None:
        """One frame's markers (names may grow from frame to frame, never change)."""

    def close(self) -> None:  # noqa: B027 - nothing to finish, by default
        """The run ended: every frame was handed over."""

    def abort(self, keep_partial: bool = False) -> None:  # noqa: B027 - as close
        """The run failed or was stopped (see :meth:`MarkerWriter.abort`)."""


class MarkerWriter(MarkerSink):
    """Writes reconstructed markers to a file, frame by frame.

    The contract: :meth:`write` hands the frame to the operating system
    before it returns (a crash of the program keeps every frame written so
    far, in a partial file beside ``path``), and the file appears under
    ``path`` only on :meth:`close`, complete. ``write`` is told which samples are gap
    fills (a format with no place for the flag ignores it); a format that needs the
    subject's skeleton (BVH) says so with ``needs_skeleton`` and takes it as
    ``skeleton=`` when constructed.
    """

    suffix = ""
    needs_skeleton = False

    def __init__(self, path: str | Path, names: list[str], rate: float, units: str = "mm") -> None:
        self.path = Path(path)
        self.names = list(names)
        self.rate = float(rate)
        self.units = units

    @abstractmethod
    def write(self, markers: Markers3D, filled: np.ndarray | None = None) -> None:
        """Append one frame (``markers.names`` equals ``self.names``, or extends them);
        ``filled`` (m,) bool: the samples that are gap fills, not measured (None: none)."""

    @abstractmethod
    def close(self) -> None:
        """Finish the file and move it to its final name."""

    @abstractmethod
    def abort(self, keep_partial: bool = False) -> None:
        """Stop without producing the final file.

        ``keep_partial`` keeps the frames already written, beside the final
        name, for recovery: a live capture wants that; offline processing,
        which can simply run again, does not.
        """

    def __enter__(self) -> MarkerWriter:
        return self

    def __exit__(self, exc_type: object, *rest: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort(keep_partial=True)


class PartialFileWriter(MarkerWriter):
    """A writer that streams its frames to ``<path>.partial``, opened by the subclass as
    ``self._file``, counting them in ``n_frames``; what aborting means is shared here."""

    def __init__(self, path: str | Path, names: list[str], rate: float, units: str = "mm") -> None:
        super().__init__(path, names, rate, units)
        self.n_frames = 0
        self.partial_path = self.path.with_name(self.path.name + ".partial")
        self._file = None

    def abort(self, keep_partial: bool = False) -> None:
        if self._file is None:
            return
        try:
            self._file.close()
        except OSError:  # the flush of what a full disk refused fails again: drop it
            pass
        self._file = None
        if self.n_frames == 0 or not keep_partial:
            self.partial_path.unlink(missing_ok=True)

    def __del__(self) -> None:
        file = getattr(self, "_file", None)
        if file is not None:
            file.close()
