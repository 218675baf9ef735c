"""What a reconstructor provides, and what a run tells it before the first frame."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from openmocap.calibration.camera import Calibration
from openmocap.settings import ReconstructionSettings, Settings
from openmocap.types import CameraView, Markers3D

if TYPE_CHECKING:
    from openmocap.labels.model import MarkerModel


@dataclass
class RunContext:
    """What a run (:class:`~openmocap.core.Core`) tells its reconstructor before the first
    frame, through :meth:`Reconstructor.start`."""

    rate: float
    """Frames per second."""
    names: list[str] = field(default_factory=list)
    """The labels' names, in the order of the output's first columns."""
    labels: dict[str, dict[str, tuple[float, float]]] = field(default_factory=dict)
    """The first frame's clicks: camera -> name -> (x, y) px (SPEC section 3)."""
    settings: Settings = field(default_factory=Settings)
    """The run's settings, every section (``reconstruction`` is also the constructor's)."""
    image_size: tuple[int, int] = (640, 480)
    """(width, height) px of the cameras' images."""
    calibration_source: str = "calibration"
    """Where the calibration came from, for the messages that blame it."""
    first_frame: int = 0
    """The take's index of the first frame to come (a time chunk's, in a batch)."""
    marker_model: MarkerModel | None = None
    """A marker-set model to name markers by (learned live, or loaded)."""
    name_online: bool = True
    """Name markers as frames come (live). ``process`` names the whole take afterwards."""
    keep_tentative: bool = False
    """Offline: keep what a tracks reconstructor needs to backfill its tracks' first frames."""


class Reconstructor(ABC):
    """Turns one frame's 2D observations from every camera into 3D markers."""

    def __init__(
        self, calibration: Calibration, settings: ReconstructionSettings | None = None
    ) -> None:
        self.calibration = calibration
        self.settings = settings or ReconstructionSettings()
        self.context: RunContext | None = None

    def start(self, context: RunContext) -> None:
        """Called once before a run's first frame. The default keeps ``context``
        (:attr:`context`); a subclass that overrides it calls this one too."""
        self.context = context

    @property
    def names(self) -> list[str]:
        """The names of the output's columns so far; by default the labels' names."""
        return [] if self.context is None else list(self.context.names)

    @abstractmethod
    def reconstruct(self, views: list[CameraView]) -> Markers3D:
        """``views[i]`` is camera ``i`` of the calibration, all of one frame.

        A labelled reconstructor reads ``view.tracked`` (every view tracks the
        same labels in the same order) and returns one marker per label, NaN
        where dropped; an unlabelled one works from ``view.pois``.
        """
