"""What every camera driver provides."""

from __future__ import annotations

from abc import ABC, abstractmethod

from openmocap.types import Frame


class Camera(ABC):
    """A source of frames from one camera.

    Subclasses set ``name``, ``size`` (width, height in pixels) and ``rate``
    (frames per second) and implement :meth:`grab`. Use as a context manager
    or call :meth:`open` / :meth:`close`.
    """

    name: str
    size: tuple[int, int]
    rate: float
    live: bool = True
    """Frames come in real time. False for a source read as fast as it decodes (a take):
    its video thread then reads a few frames ahead and detects them in one call."""

    @classmethod
    def from_source(cls, name: str, *, rate: float | None = None,
                    size: tuple[int, int] | None = None, epoch: float | None = None
                    ) -> Camera:
        """A camera of this class for ``openmocap capture --source module:Class``, named
        ``name``, at the ``rate`` (Hz) and ``size`` ((width, height) px) asked for (None: its
        own), its frames' timestamps counted from ``epoch`` (a ``time.perf_counter()`` value
        the rig shares; None: from its first frame). The default calls
        ``cls(name=name, rate=rate, size=size)``; the capture then opens it."""
        return cls(name=name, rate=rate, size=size)

    def open(self) -> None:  # noqa: B027 - optional hook
        """Acquire the device or file."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the device or file."""

    @abstractmethod
    def grab(self) -> Frame | None:
        """The next frame, blocking until it exists; ``None`` when the source has ended."""

    def __len__(self) -> int:
        """Frames available, for finite sources; live sources raise TypeError."""
        raise TypeError(f"{type(self).__name__} is a live source with no length")

    def __enter__(self) -> Camera:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
