"""What a marker writer provides."""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path

from openmocap.types import Markers3D


class MarkerWriter(ABC):
    """Writes reconstructed markers frame by frame.

    The contract: :meth:`write` makes the frame durable before it returns
    (an interrupted capture keeps every frame written so far), and the file
    appears under ``path`` only on :meth:`close`, complete. :meth:`abort`
    removes everything but the frames already made durable.
    """

    suffix = ""

    def __init__(self, path: str | Path, names: list[str], rate: float, units: str = "mm") -> None:
        self.path = Path(path)
        self.names = list(names)
        self.rate = float(rate)
        self.units = units

    @abstractmethod
    def write(self, markers: Markers3D) -> None:
        """Append one frame (``markers.names`` equals ``self.names``)."""

    @abstractmethod
    def close(self) -> None:
        """Finish the file and move it to its final name."""

    @abstractmethod
    def abort(self) -> None:
        """Stop without producing the final file."""

    def __enter__(self) -> MarkerWriter:
        return self

    def __exit__(self, exc_type: object, *rest: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
