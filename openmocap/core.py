"""The core object: cameras, calibration, labels, settings and algorithms, and a run.

The GUI and the command line drive the same :class:`Core`; nothing here
imports Qt.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from openmocap.calibration.camera import Calibration
from openmocap.cameras.base import Camera
from openmocap.controllers import (
    CaptureController,
    FrameCallback,
    Signals,
    StageTimes,
    VideoController,
    begin_live,
    end_live,
)
from openmocap.errors import InputError
from openmocap.labels.labels_file import Labels, label_names
from openmocap.labels.model import MarkerModel
from openmocap.output.base import MarkerSink
from openmocap.plugins import load_class
from openmocap.reconstruction.base import Reconstructor, RunContext
from openmocap.settings import Settings
from openmocap.tracking.base import Tracker2D
from openmocap.tracking.labelled import LabelTracking
from openmocap.types import CameraView, Frame, Markers3D

log = logging.getLogger(__name__)


@dataclass
class RunSummary:
    frames: int
    seconds: float
    times: StageTimes = field(default_factory=StageTimes)
    names: list[str] = field(default_factory=list)


class Core:
    """Owns the cameras and the chosen algorithms; :meth:`run` captures or processes.

    ``cameras`` must match ``calibration`` by name (any order); ``labels``
    binds names to frame 0's POIs (SPEC section 3). How the markers are found
    is ``settings.reconstruction.mode``:

    - ``"tracks"`` (the default): every camera only detects; the reconstructor
      matches POIs across cameras and tracks markers in 3D
      (:class:`~openmocap.reconstruction.tracking.TrackingReconstructor`).
      ``labels`` may be empty; a label clicked in one camera names the 3D
      track its POI belongs to. Names (``names``, and each frame's
      ``markers.names``) grow as markers appear: labels first, then
      ``M001``, ``M002``... (a template names them afterwards, see
      :func:`~openmocap.processing.process_take`).
    - ``"labelled"``: the original's way, a 2D tracker per camera follows the
      labels (which must be given) and they are triangulated.
    """

    def __init__(
        self,
        cameras: list[Camera],
        calibration: Calibration,
        labels: Labels,
        settings: Settings | None = None,
        calibration_source: str = "calibration",
        labels_source: str = "labels",
        first_frame: int = 0,
    ) -> None:
        self.settings = settings or Settings()
        self.first_frame = first_frame
        """The take's index of the cameras' first frame (a time chunk's first frame: the 3D
        tracker counts the blocks of its rigid-pair statistics from the take's frame 0)."""
        self.calibration_source = calibration_source
        missing = [c.name for c in cameras if c.name not in calibration.names]
        if missing:
            raise InputError(calibration_source, f"has no camera {missing[0]!r} of the take")
        unknown = [name for name in labels if name not in [c.name for c in cameras]]
        if unknown:
            raise InputError(labels_source, f"labels camera {unknown[0]!r}, which the take lacks")
        self.cameras = cameras
        self.calibration = calibration.subset([c.name for c in cameras])
        self.labels = labels
        self.names = label_names(labels)
        if not self.names and not self.tracks_mode:
            raise InputError(labels_source, "no labelled POI (the labelled mode needs labels)")
        plugins = self.settings.plugins
        self.detector_class = load_class("detector", plugins.detector, "plugins.detector")
        self.tracker_class = load_class("tracker", plugins.tracker, "plugins.tracker")
        reconstructor = plugins.reconstructor
        if reconstructor == "auto":
            reconstructor = "tracks" if self.tracks_mode else "svd"
        self.reconstructor_class = load_class(
            "reconstructor", reconstructor, "plugins.reconstructor"
        )
        self.reconstructor: Reconstructor | None = None
        self.marker_model: MarkerModel | None = None
        """A marker-set model each run gives its reconstructor (as ``marker_model``), to name
        the tracks by (the session's, learned live or loaded); None gives none."""
        self.keep_tentative = False
        """Offline runs: the tracks reconstructor keeps what it needs to
        :meth:`~openmocap.reconstruction.tracking.TrackingReconstructor.backfill`."""
        self.name_online = True
        """Live runs name tracks from the marker set as they come; ``process`` names the
        whole take afterwards instead."""
        self.signals = Signals()
        self.capture: CaptureController | None = None
        self.videos: list[VideoController] = []

    @property
    def tracks_mode(self) -> bool:
        """Whether markers are found by correspondence and 3D tracking (no 2D trackers)."""
        return self.settings.reconstruction.mode == "tracks"

    @property
    def feedback(self) -> bool:
        """Whether the 3D result corrects the 2D trackers (the tracker must support it)."""
        return not self.tracks_mode and self.settings.tracking.feedback and (
            self.tracker_class.correct is not Tracker2D.correct
        )

    @property
    def latest(self) -> tuple[Markers3D, list[CameraView]] | None:
        """The newest frame's markers and views, for a preview (frames may be skipped)."""
        return None if self.capture is None else self.capture.latest

    @property
    def rate(self) -> float:
        return self.cameras[0].rate

    def stop(self) -> None:
        """Ask a running :meth:`run` to end after the frames already grabbed."""
        self.signals.stop.set()

    def run(
        self,
        writers: list[MarkerSink],
        on_frame: FrameCallback | None = None,
        keep_partial: bool = False,
        on_grab: Callable[[Frame], None] | None = None,
    ) -> RunSummary:
        """Process every frame of every camera (until a source ends or :meth:`stop`).

        On success the writers are closed; on any error they are aborted
        (keeping what they wrote when ``keep_partial``, as a live capture
        should) and the error is raised here, in the calling thread.
        ``on_frame(i, markers, views)`` runs in the capture thread after each
        frame; ``on_grab(frame)`` in each camera's thread after each grab (a
        recorder hands the frame on; neither may block).
        """
        self.signals = Signals()
        settings = self.settings
        _check_floors(self.cameras, self.detector_class, settings)
        reconstructor = self.reconstructor_class(self.calibration, settings.reconstruction)
        self.reconstructor = reconstructor
        reconstructor.start(RunContext(
            self.rate, list(self.names), self.labels, settings, tuple(self.cameras[0].size),
            self.calibration_source, self.first_frame, self.marker_model, self.name_online,
            self.keep_tentative))
        tracking = None if self.tracks_mode else [self._label_tracking(camera)
                                                  for camera in self.cameras]
        feedback = self.feedback
        self.videos = [
            VideoController(camera, self.detector_class(settings.detection), self.signals,
                            None if feedback or tracking is None else tracks, on_grab)
            for camera, tracks in zip(self.cameras, tracking or [None] * len(self.cameras),
                                      strict=True)
        ]
        self.capture = CaptureController(
            self.videos, reconstructor, writers, self.signals, on_frame,
            tracking if feedback else None, settings.tracking.feedback_px,
        )
        start = time.perf_counter()
        threads = [*self.videos, self.capture]
        live = any(getattr(c, "live", True) for c in self.cameras)
        switch = begin_live() if live else None
        started: list[threading.Thread] = []
        try:  # an interrupt while the threads start stops the ones started too
            for thread in threads:
                started.append(thread)
                thread.start()
            for thread in threads:
                while thread.is_alive():
                    thread.join(timeout=0.2)
        except BaseException:
            self.signals.abort.set()
            for thread in started:  # none may run on at exit (a native one would abort)
                thread._started.wait(1.0)  # start() may have been cut short  # noqa: SLF001
                if thread.is_alive():
                    thread.join()
            for writer in writers:
                writer.abort(keep_partial)
            raise
        finally:
            end_live(switch)
        errors = [t.error for t in threads if t.error is not None]
        if errors:
            for writer in writers:
                writer.abort(keep_partial)
            raise errors[0]
        for writer in writers:
            writer.close()
        times = StageTimes()
        for thread in threads:
            times.add(thread.times)
        self.names = reconstructor.names  # tracks: the columns found, labels first
        return RunSummary(self.capture.frames, time.perf_counter() - start, times, self.names)

    def _label_tracking(self, camera: Camera) -> LabelTracking:
        settings = self.settings
        width, height = camera.size
        return LabelTracking(
            self.tracker_class(settings.tracking, (width, height)),
            self.names,
            self.labels.get(camera.name, {}),
            settings.tracking.gate_px(width, height),
            1.0 / camera.rate,
            settings.tracking.merge_ratio if self.feedback else None,
        )


WARM_UP_FRAMES = 60
"""Frames :func:`warm_up` runs the pipeline on."""


def warm_up(settings: Settings, cameras: list[Camera] | tuple[Camera, ...] = (),
            stop: Callable[[], bool] | None = None) -> None:
    """Run the pipeline offline on :data:`WARM_UP_FRAMES` frames of a synthetic rig -- the
    rig ``cameras`` film if they are synthetic, else two cameras of the packaged walk --
    and the detector once on a frame of each camera's size, before a live run's first
    frame: the kernels compiled on a first start (and loaded from numba's cache on the
    next) are then ready before the cameras' frames count, instead of stalling the capture
    on the first frames that need each one (it would fall seconds behind and skip).
    ``stop()`` true ends it early. Errors are left for the live run to report."""
    import numpy as np

    from openmocap.cameras.synthetic import SyntheticCamera, synthetic_rig_cameras
    from openmocap.synthetic.take import first_frame_labels

    try:
        if cameras and all(isinstance(c, SyntheticCamera) for c in cameras):
            rig = [SyntheticCamera(c.scene.calibration.cameras[c.scene_index], rate=c.rate,
                                   realtime=False, loop=False, n_frames=WARM_UP_FRAMES,
                                   scene=c.scene, scene_index=c.scene_index) for c in cameras]
            calibration = cameras[0].scene.calibration.subset([c.name for c in rig])
            scene = cameras[0].scene
        else:
            rig, calibration = synthetic_rig_cameras(
                2, realtime=False, loop=False, n_frames=WARM_UP_FRAMES, clutter=False)
            scene = rig[0].scene
        names = [c.name for c in rig]
        labels = {cam: table for cam, table in first_frame_labels(scene).items()
                  if cam in names}
        core = Core(rig, calibration, labels, Settings.from_dict(settings.to_dict()))
        detector = core.detector_class(settings.detection)
        for width, height in {tuple(c.size) for c in cameras}:
            image = np.zeros((height, width), np.uint8)
            image[10:14, 10:14] = 255
            detector.detect(image)

        def on_frame(i: int, markers: Markers3D, views: list[CameraView]) -> None:
            if stop is not None and stop():
                core.stop()
        core.run([], on_frame)
    except Exception as err:  # the live run meets the same problem and reports it
        log.debug("warm-up stopped: %s", err)


def _check_floors(cameras: list[Camera], detector_class: type, settings: Settings) -> None:
    """Before any frame is read: a take stored as sparse frames (a camera with a ``floor``)
    cannot be detected at a threshold under ``floor - 1`` (bad input, said once)."""
    from openmocap.tracking.threshold import ThresholdDetector, check_floor_threshold

    if not issubclass(detector_class, ThresholdDetector):
        return  # another detector gets the painted images (0 under the floor)
    for camera in cameras:
        floor = getattr(camera, "floor", None)
        if floor is not None:
            check_floor_threshold(int(settings.detection.threshold), floor, camera.name)
