"""A live capture session: what the desktop application does, without Qt.

The window is a thin view over a :class:`Session`; a headless test drives
the same object. The session owns the cameras and runs the :class:`~openmocap.
core.Core` in a worker thread, one *segment* after another: a segment is one
``Core.run`` with one set of labels, settings and writers. Anything that the
core fixes for a run (new labels, the tracker's gate, starting or stopping a
recording, a new calibration) ends the segment and starts the next, and the
cameras make that seamless:

- each camera is wrapped in a :class:`LiveCamera`, opened once for the whole
  session, whose frames are numbered on across segments and whose last
  :data:`KEEP_FRAMES` frames are kept; a new segment starts from the frame
  after the last one the core processed (replaying the frames grabbed but not
  yet processed), so every camera stays in step and no frame is written twice;
- the labels of a new segment are where the previous segment last measured
  them (SPEC section 3: a label is a click in the run's first frame, bound
  to the POI nearest it).

Labelling follows the original (thesis section 4.3): the operator pauses
(or clicks, which pauses), picks a POI on the frozen frame and names it with
one of the loaded skeleton's joint names; tracking starts at once. A
recording is one segment with a writer; an error (a camera lost, a disk that
fills) ends it with every frame so far saved under its final name, and is
reported as a :class:`Message`, never raised into the caller's thread.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from openmocap.bodies.live import LiveBodies
from openmocap.bodies.model import BodyPoses, RigidBody
from openmocap.calibration.camera import Calibration
from openmocap.cameras.base import Camera
from openmocap.errors import InputError
from openmocap.labels.model import MarkerModel, load_model
from openmocap.labels.names import is_unnamed
from openmocap.output.base import MarkerSink, MarkerWriter
from openmocap.output.natnet.live import LiveNatNet, NatNetStatus
from openmocap.plugins import load_class
from openmocap.settings import Settings
from openmocap.skeleton import Skeleton
from openmocap.types import MM_PER_UNIT, CameraView, Frame, Markers3D, POIs

# The capture pipeline (openmocap.core, with numba and scipy) is imported by the worker thread
# when it starts, so that the window can show before it is loaded.
if TYPE_CHECKING:
    from openmocap.core import Core
    from openmocap.labels.labels_file import Labels

KEEP_FRAMES = 64
"""Frames each :class:`LiveCamera` keeps: more than a core's queue holds (32) plus those in hand."""
PLACEHOLDER = "(unlabelled)"
"""The label the core runs with while nothing is labelled (it never binds)."""
PICK_PX = 15.0
"""How far from a POI (px) a click may be and still pick it."""
LIVE_SETTINGS = {("detection", "threshold"), ("detection", "min_area_pct"),
                 ("detection", "max_area_pct"), ("detection", "centroid"),
                 ("tracking", "alpha"), ("tracking", "beta")}
"""Settings the detector and tracker read every frame; the others need a new core run."""
WAIT_S = 10.0
"""Longest a request waits for the worker before giving up."""
LEARN_EVERY = 5
"""The session's marker model learns from every this many frames (see :meth:`Session.
marker_model`)."""


@dataclass
class Message:
    """Something to tell the operator: ``level`` is ``"error"``, ``"warning"`` or ``"info"``."""

    level: str
    text: str
    time: float = field(default_factory=time.time)


class LiveCamera(Camera):
    """A session's view of one camera (see the module docstring).

    ``paced``: the source renders frames on demand (a synthetic camera with
    ``realtime=False``); this wrapper then delivers them at ``rate``, from
    the start of each segment, so a pause costs no catching up.
    """

    def __init__(self, camera: Camera, paced: bool = False, keep: int = KEEP_FRAMES) -> None:
        self.camera = camera
        self.name = camera.name
        self.size = tuple(camera.size)
        self.rate = float(camera.rate)
        self.paced = paced
        self.lost: BaseException | None = None
        self.ended = False
        self._ring: deque[Frame] = deque(maxlen=keep)
        self._replay: deque[Frame] = deque()
        self._next = 0
        self._clock: tuple[float, int] | None = None
        self._grabs: deque[float] = deque(maxlen=512)

    def open(self) -> None:
        """Nothing: the session opens the device once (:meth:`open_device`)."""

    def close(self) -> None:
        """Nothing: the session closes the device at its end (:meth:`close_device`)."""

    def open_device(self) -> None:
        self.camera.open()

    def close_device(self) -> None:
        self.camera.close()

    @property
    def next_index(self) -> int:
        """Index of the frame :meth:`grab` returns next."""
        return self._replay[0].index if self._replay else self._next

    def begin(self, index: int) -> None:
        """Make frame ``index`` the next one (replaying kept frames), and restart the pacing."""
        kept = [f for f in self._ring if f.index >= index]
        self._replay = deque(kept)
        self._clock = None

    def grab(self) -> Frame | None:
        if self.paced:
            index = self.next_index
            now = time.perf_counter()
            if self._clock is None:
                self._clock = (now, index)
            wait = self._clock[0] + (index - self._clock[1]) / self.rate - now
            if wait > 0:
                time.sleep(wait)
        if self._replay:
            frame = self._replay.popleft()
        else:
            try:
                source = self.camera.grab()
            except BaseException as err:
                self.lost = err
                raise
            if source is None:
                self.ended = True
                return None
            frame = Frame(self.name, self._next, self._next / self.rate, source.image)
            self._next += 1
            self._ring.append(frame)
        self._grabs.append(time.perf_counter())
        return frame

    def image(self, index: int) -> np.ndarray | None:
        """The kept image of frame ``index``, else the newest kept (None before any)."""
        ring = list(self._ring)
        if not ring:
            return None
        k = index - ring[0].index
        if 0 <= k < len(ring) and ring[k].index == index:
            return ring[k].image
        return ring[-1].image

    def fps(self, window: float = 1.0) -> float:
        """Frames delivered per second over the last ``window`` seconds (0 when idle)."""
        now = time.perf_counter()
        grabs = self._grabs.copy()
        count, first = 0, now
        for t in reversed(grabs):
            if now - t > window:
                break
            count, first = count + 1, t
        if count < 2:
            return 0.0
        span = max(grabs[-1] - first, now - first)
        return (count - 1) / span if span > 0 else 0.0


class _Recording(MarkerSink):
    """The session's recording, frames handed to its writer: the core's ``close`` and
    ``abort`` are ignored until the session finishes the recording itself (it may span
    segments)."""

    def __init__(self, inner: MarkerWriter) -> None:
        self.inner = inner
        self.path, self.rate = inner.path, inner.rate
        self.frames = 0
        self.first_index: int | None = None
        self.stopping = False
        self.done = False

    def write(self, markers: Markers3D) -> None:
        self.inner.write(markers)
        self.frames += 1

    def close(self) -> None:
        """Nothing: the session finishes the file after the segment (see :meth:`finish`)."""

    def abort(self, keep_partial: bool = False) -> None:
        """Nothing: the session finishes the file after an error too (see :meth:`finish`)."""

    def finish(self) -> None:
        """Close the file under its final name (every frame written so far)."""
        if not self.done:
            self.inner.close()
            self.done = True


@dataclass
class RecordingStatus:
    """A recording: its file, frames written, seconds of capture (frames / rate), the
    session's index of its first frame; ``done`` once the file is complete."""

    path: Path
    frames: int
    seconds: float
    first_index: int | None = None
    done: bool = False
    error: str | None = None


@dataclass
class CameraState:
    """One camera in a :class:`Snapshot`.

    ``labels``, ``xy`` (k, 2) px and ``measured`` (k,) bool are the labelled
    tracks (a track not measured in this frame is coasting on its
    prediction); ``gates`` (k,) px is the tracker's search radius around each.
    In the ``"tracks"`` reconstruction mode the tracks are the 3D markers this
    camera saw, at their projections, and the gates the 3D gate at their depth.
    """

    name: str
    size: tuple[int, int]
    index: int
    image: np.ndarray | None
    pois: POIs
    labels: list[str]
    xy: np.ndarray
    measured: np.ndarray
    gates: np.ndarray
    fps: float


@dataclass
class Snapshot:
    """The newest processed frame, for a preview (frames may be skipped between two);
    ``bodies``: the rigid bodies' newest poses (None with no body defined)."""

    index: int
    cameras: list[CameraState]
    markers: Markers3D | None
    bones: list[tuple[int, int]]
    paused: bool
    recording: RecordingStatus | None
    bodies: BodyPoses | None = None


class Job:
    """Work on a background thread that a GUI polls: ``progress`` (0-1), :meth:`cancel`,
    then ``result`` or ``error``.

    ``work(progress)`` receives ``progress(fraction) -> cancel`` (the
    calibration modules' callback) and returns the result.
    """

    def __init__(self, name: str, work: Callable[[Callable[[float], bool]], Any]) -> None:
        self.name = name
        self.progress = 0.0
        self.result: Any = None
        self.error: BaseException | None = None
        self._cancel = threading.Event()
        self._done = threading.Event()
        self._work = work
        self._thread = threading.Thread(target=self._run, name=f"job-{name}", daemon=True)
        self._thread.start()

    def _report(self, fraction: float) -> bool:
        self.progress = float(min(max(fraction, 0.0), 1.0))
        return self._cancel.is_set()

    def _run(self) -> None:
        try:
            self.result = self._work(self._report)
            self.progress = 1.0
        except BaseException as err:  # shown to the user by whoever polls
            self.error = err
        finally:
            self._done.set()

    def cancel(self) -> None:
        self._cancel.set()

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._done.wait(timeout)


def epipolar_inliers(obs: np.ndarray, threshold_px: float = 1.5) -> np.ndarray:
    """The pairs of ``obs`` (2, n, 2) px that one fundamental matrix explains (RANSAC, within
    ``threshold_px`` of their epipolar lines): wrong correspondences are dropped without
    knowing the calibration. Fewer than 15 pairs are returned as they are."""
    import cv2

    if obs.shape[0] != 2 or obs.shape[1] < 15:
        return obs
    _, mask = cv2.findFundamentalMat(obs[0], obs[1], cv2.FM_RANSAC, threshold_px, 0.999)
    if mask is None:
        return obs
    return obs[:, mask.ravel().astype(bool)]


def bones_between(skeleton: Skeleton | None, names: list[str]) -> list[tuple[int, int]]:
    """Bones to draw between markers ``names``: (child, parent) rows of ``names``.

    A marker's bone goes to its nearest ancestor joint in ``skeleton`` that is
    also a marker (joints without a marker, such as a BVH's hip joints, are
    skipped); names that are not joints have no bones.
    """
    if skeleton is None:
        return []
    row = {name: i for i, name in enumerate(names)}
    joints = skeleton.joints
    index = {j.name: k for k, j in enumerate(joints)}
    bones = []
    for name, i in row.items():
        k = index.get(name)
        if k is None:
            continue
        parent = joints[k].parent
        while parent >= 0 and joints[parent].name not in row:
            parent = joints[parent].parent
        if parent >= 0:
            bones.append((i, row[joints[parent].name]))
    return bones


def read_names_source(path: str | Path) -> tuple[list[str], Skeleton | None]:
    """Joint names from a BVH (with its skeleton) or a names file (one per line)."""
    path = Path(path)
    if path.suffix.lower() == ".bvh":
        from openmocap.labels.bvh import read_bvh

        skeleton = read_bvh(path).skeleton
        return skeleton.names, skeleton
    from openmocap.labels.names import read_names

    return read_names(path), None


class Session:
    """Cameras, calibration, labels and settings, live (see the module docstring).

    Parameters
    ----------
    cameras : the rig's cameras, unopened; the session opens them.
    calibration : must hold every camera (by name).
    settings : shared with the running core: threshold, areas, alpha and
        beta changes apply to the next frame.
    paced : the cameras render on demand and the session paces them at
        their rate (see :class:`LiveCamera`).
    names, skeleton : the joint names offered for labels, and the hierarchy
        the preview draws bones from (see :meth:`load_names`).
    labels : first-frame labels to start with.
    rig : the synthetic rig the cameras film (lets the calibration dialog
        swap in a waved wand); None for real cameras.
    warm_up : before the first live frame, run the pipeline offline on a few
        synthetic frames (see :meth:`_warm_up`; the application does).

    Every public method is safe to call from any one thread (the GUI's) while
    the worker runs; errors in the worker become :meth:`messages`.
    """

    def __init__(
        self,
        cameras: list[Camera],
        calibration: Calibration,
        settings: Settings | None = None,
        *,
        paced: bool = False,
        names: list[str] | None = None,
        skeleton: Skeleton | None = None,
        labels: Labels | None = None,
        rig: Any = None,
        output_folder: str | Path | None = None,
        warm_up: bool = False,
    ) -> None:
        if not cameras:
            raise InputError("cameras", "the session needs at least one camera")
        missing = [c.name for c in cameras if c.name not in calibration.names]
        if missing:
            raise InputError("calibration", f"has no camera {missing[0]!r}")
        self.settings = settings or Settings()
        self.calibration = calibration
        self.calibration_source = "calibration"
        self.rig = rig
        self.names: list[str] = list(names or [])
        self.names_source = ""
        self.skeleton = skeleton
        self.output_folder = Path(output_folder) if output_folder else Path.cwd()
        self._paced = paced
        self._cameras = [LiveCamera(c, paced) for c in cameras]
        self._order: list[str] = []
        self._clicks: Labels = {c.name: {} for c in cameras}
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._messages: deque[Message] = deque(maxlen=200)
        self._core: Core | None = None
        self._restart = False
        self._paused = False
        self._idle = False
        self._closing = False
        self._closed = False
        self._worker: threading.Thread | None = None
        self._segments = 0
        self._frozen: tuple[Markers3D, list[CameraView]] | None = None
        self._last: tuple[Markers3D, list[CameraView]] | None = None
        self._last_index = -1
        self._recording: _Recording | None = None
        self._record_done: RecordingStatus | None = None
        self._pending_cameras: list[Camera] | None = None
        self._pending_labels: Labels | None = None
        self._correspondences: deque[np.ndarray] = deque(maxlen=3000)
        self._correspondence_names: list[str] = []
        self._wand_pois: list[list[np.ndarray]] | None = None
        self._wand_found: tuple[list[np.ndarray], list[np.ndarray]] | None = None
        self._wand_collecting = False
        self._bones_cache: tuple[tuple[int, tuple[str, ...]], list[tuple[int, int]]] | None = None
        self._preparing: str | None = None
        self.warm_up = warm_up
        self._model_lock = threading.Lock()
        self._marker_model = MarkerModel([])
        self._model_source = "learned live"
        self._learn_count = 0
        self.bodies = LiveBodies(MM_PER_UNIT.get(calibration.units, 1.0), self.rate, self._say)
        self._natnet = LiveNatNet(self._say, PLACEHOLDER)
        if labels:
            self._set_labels(labels)

    # ----------------------------------------------------------------------------------------
    # Life

    def start(self) -> None:
        """Open the cameras and start capturing (in a worker thread)."""
        if self._worker is not None:
            return
        self._preparing = "opening the cameras"
        self._worker = threading.Thread(target=self._work, name="session", daemon=True)
        self._worker.start()

    def close(self) -> None:
        """Finish any recording (saved), stop capturing, close the cameras, stop serving
        NatNet. Idempotent."""
        self._natnet.stop()
        if self._worker is None or self._closed:
            self._closed = True
            return
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._stop_core()
        self._worker.join(timeout=WAIT_S)
        self._closed = True

    def __enter__(self) -> Session:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def running(self) -> bool:
        """The worker is alive (capturing or paused)."""
        return self._worker is not None and self._worker.is_alive()

    @property
    def preparing(self) -> str | None:
        """What the worker is doing before the first frame (e.g. compiling the detectors on
        a first start), None once frames flow."""
        return self._preparing if self.running and not self._paused else None

    @property
    def cameras(self) -> list[LiveCamera]:
        return list(self._cameras)

    @property
    def rate(self) -> float:
        return self._cameras[0].rate

    @property
    def segments(self) -> int:
        """Core runs started so far."""
        return self._segments

    @property
    def tracks_mode(self) -> bool:
        """Markers found by cross-camera correspondence and 3D tracking (labels only name
        them), rather than by a 2D tracker per camera following the labels."""
        return getattr(self.settings.reconstruction, "mode", "labelled") == "tracks"

    @property
    def algorithms(self) -> dict[str, str]:
        """The stages in use: detector, tracker, reconstructor, writer, and the calibration."""
        plugins = self.settings.plugins
        method = str(self.calibration.metadata.get("method", self.calibration_source))
        tracker = "3D tracks" if self.tracks_mode else plugins.tracker
        reconstructor = plugins.reconstructor
        if reconstructor == "auto":
            reconstructor = "tracks" if self.tracks_mode else "svd"
        return {"detector": plugins.detector, "tracker": tracker,
                "reconstructor": reconstructor, "writer": plugins.writer,
                "calibration": method}

    def messages(self) -> list[Message]:
        """The messages since the last call, oldest first."""
        out = []
        while self._messages:
            out.append(self._messages.popleft())
        return out

    def _say(self, level: str, text: str) -> None:
        self._messages.append(Message(level, text))

    # ----------------------------------------------------------------------------------------
    # Pause, labels, names

    @property
    def paused(self) -> bool:
        return self._paused

    def pause(self) -> None:
        """Freeze on the last processed frame (waits until capture has stopped)."""
        if self._recording is not None:
            raise InputError("pause", "stop the recording first")
        with self._cond:
            self._paused = True
        self._stop_core()
        self._wait(lambda: self._idle or not self.running)

    def resume(self) -> None:
        """Capture again, from the frame after the frozen one, with the labels as they are."""
        with self._cond:
            self._paused = False
            self._cond.notify_all()

    @property
    def label_order(self) -> list[str]:
        """The labelled names, in marker (output column) order."""
        return list(self._order)

    def labels(self) -> Labels:
        """Where each label is in each camera: in the frozen frame when paused, else in the
        newest frame (measured labels only)."""
        with self._lock:
            if self._paused or self._last is None:
                return {cam: {n: xy for n, xy in table.items() if np.isfinite(xy).all()}
                        for cam, table in self._clicks.items()}
            return self._current_labels(self._last)

    def unused_names(self, camera: str) -> list[str]:
        """The joint names not yet given to a POI of ``camera`` (names used by other cameras
        first: they are the likely ones)."""
        used = set(self.labels().get(camera, {}))
        elsewhere = set(self._order)
        free = [n for n in self.names if n not in used]
        return [n for n in free if n in elsewhere] + [n for n in free if n not in elsewhere]

    def load_names(self, path: str | Path) -> list[str]:
        """Offer the joint names of a BVH skeleton (and draw its bones) or of a names file."""
        names, skeleton = read_names_source(path)
        self.names, self.skeleton, self.names_source = names, skeleton, str(path)
        return names

    def pick_poi(self, camera: str, xy: tuple[float, float], radius: float = PICK_PX
                 ) -> tuple[int, np.ndarray] | None:
        """(row, (2,) px) of the POI of ``camera`` nearest ``xy`` in the shown frame, within
        ``radius`` px; None if there is none."""
        snap = self.snapshot(images=False)
        if snap is None:
            return None
        state = next((c for c in snap.cameras if c.name == camera), None)
        if state is None or len(state.pois) == 0:
            return None
        distance = np.linalg.norm(state.pois.xy - np.asarray(xy, dtype=np.float64), axis=1)
        row = int(np.argmin(distance))
        if distance[row] > radius:
            return None
        return row, state.pois.xy[row].copy()

    def assign_label(self, camera: str, xy: tuple[float, float], name: str) -> None:
        """Name the POI of ``camera`` nearest ``xy`` (px, in the shown frame) ``name``.

        A name labels one POI per camera: given to another POI it moves. The
        POI's previous label in this camera is cleared. Tracking starts at once.
        """
        if not name.strip() or any(c in name for c in "\t\r\n") or name == PLACEHOLDER:
            raise InputError("label", f"{name!r} is not a usable marker name")
        self._edit_labels(lambda: self._assign(camera, xy, name))

    def clear_label(self, camera: str, name: str) -> None:
        """Take label ``name`` off its POI in ``camera`` (a name no camera uses is dropped)."""
        self._edit_labels(lambda: self._clear(camera, name))

    def clear_labels(self) -> None:
        """Every label of every camera."""
        def clear() -> None:
            self._order = []
            self._clicks = {c.name: {} for c in self._cameras}
        self._edit_labels(clear)

    def save_labels(self, path: str | Path) -> Labels:
        """Write the current labels (see :meth:`labels`) as a SPEC section 3 file."""
        labels = {cam: table for cam, table in self.labels().items() if table}
        if not labels:
            raise InputError(path, "nothing is labelled yet")
        ordered = {cam: {n: labels[cam][n] for n in self._order if n in labels[cam]}
                   for cam in labels}
        from openmocap.labels.labels_file import write_labels

        try:
            write_labels(path, ordered)
        except OSError as err:
            raise InputError(path, f"cannot write: {err.strerror or err}") from None
        return ordered

    def load_labels(self, path: str | Path) -> Labels:
        """Use a labels file's clicks, bound to the POIs of the frame capture resumes with."""
        from openmocap.labels.labels_file import read_labels

        labels = read_labels(path)
        unknown = [cam for cam in labels if cam not in [c.name for c in self._cameras]]
        if unknown:
            raise InputError(path, f"labels camera {unknown[0]!r}, which the rig lacks")
        self._edit_labels(lambda: self._set_labels(labels))
        return labels

    def _edit_labels(self, edit: Callable[[], None]) -> None:
        if self._recording is not None:
            raise InputError("labels", "labels are fixed while recording: stop it first")
        was_paused = self._paused
        if not was_paused:
            self.pause()
        try:
            with self._lock:
                edit()
                self._correspondences.clear()
        finally:
            if not was_paused:
                self.resume()

    def _assign(self, camera: str, xy: tuple[float, float], name: str) -> None:
        picked = self.pick_poi(camera, xy)
        if picked is None:
            raise InputError(camera, f"no POI within {PICK_PX:g} px of ({xy[0]:.1f}, {xy[1]:.1f})")
        _, where = picked
        table = self._clicks.setdefault(camera, {})
        for other, other_xy in list(table.items()):
            if other == name or (np.isfinite(other_xy).all()
                                 and np.hypot(*(np.asarray(other_xy) - where)) < 1e-6):
                del table[other]
        table[name] = (float(where[0]), float(where[1]))
        if name not in self._order:
            self._order.append(name)
        self._drop_unused()

    def _clear(self, camera: str, name: str) -> None:
        self._clicks.get(camera, {}).pop(name, None)
        self._drop_unused()

    def _drop_unused(self) -> None:
        used = {n for table in self._clicks.values() for n, xy in table.items()
                if np.isfinite(xy).all()}
        self._order = [n for n in self._order if n in used]
        for table in self._clicks.values():
            for n in [n for n in table if n not in used]:
                del table[n]

    def _set_labels(self, labels: Labels) -> None:
        self._clicks = {c.name: dict(labels.get(c.name, {})) for c in self._cameras}
        order: dict[str, None] = {}
        for table in labels.values():
            order.update(dict.fromkeys(table))
        self._order = [n for n in order if n != PLACEHOLDER]

    # ----------------------------------------------------------------------------------------
    # The marker model

    @property
    def marker_model(self) -> MarkerModel:
        """The distances between the named markers (:class:`~openmocap.labels.model.
        MarkerModel`): learned live from every :data:`LEARN_EVERY`-th frame's named markers,
        or loaded (and learning on). The reconstructor is given it, to name tracks by."""
        return self._marker_model

    @marker_model.setter
    def marker_model(self, model: MarkerModel) -> None:
        self.set_marker_model(model)

    @property
    def marker_model_source(self) -> str:
        """Where :attr:`marker_model` came from: a file, or ``"learned live"``."""
        return self._model_source

    @property
    def reconstructor(self) -> Any:
        """The running core's reconstructor (None between core runs)."""
        core = self._core
        return None if core is None else core.reconstructor

    def set_marker_model(self, model: MarkerModel, source: str = "learned live") -> None:
        """Use ``model`` from now on (it learns on from the live frames), and give it to the
        reconstructor, now and at every core run."""
        with self._model_lock:
            self._marker_model = model
            self._model_source = source
        core = self._core
        if core is not None:
            core.marker_model = model
            if core.reconstructor is not None:
                core.reconstructor.marker_model = model

    def save_marker_model(self, path: str | Path) -> MarkerModel:
        """Write what the marker model knows (a TOML file, see
        :meth:`~openmocap.labels.model.MarkerModel.save`); returns the copy written."""
        with self._model_lock:
            model = self._marker_model
            copy = model.reindexed(model.names)
        if copy.frames == 0:
            raise InputError(path, "the marker model has learned nothing yet (it learns from "
                             "the named markers of the live frames)")
        try:
            copy.save(path)
        except OSError as err:
            raise InputError(path, f"cannot write: {err.strerror or err}") from None
        return copy

    def load_marker_model(self, path: str | Path) -> MarkerModel:
        """Replace the marker model with a file's (see :meth:`set_marker_model`)."""
        try:
            model = load_model(path)
        except OSError as err:
            raise InputError(path, f"cannot read: {err.strerror or err}") from None
        except (AttributeError, TypeError, ValueError, KeyError) as err:
            raise InputError(path, f"not a marker model ({err})") from None
        self.set_marker_model(model, str(path))
        return model

    def _learn(self, markers: Markers3D) -> None:
        """Teach the marker model the distances between the named markers of a frame."""
        ok = np.isfinite(markers.xyz).all(axis=1)
        rows = [i for i, (n, k) in enumerate(zip(markers.names, ok, strict=True))
                if k and self.is_named(n)]
        if len(rows) < 2:
            return
        names = [markers.names[i] for i in rows]
        xyz = markers.xyz[rows] * MM_PER_UNIT.get(self.calibration.units, 1.0)
        with self._model_lock:
            self._marker_model.update(names, xyz)

    # ----------------------------------------------------------------------------------------
    # Rigid bodies (the definitions and their poses: :attr:`bodies`, a LiveBodies)

    def select_marker(self, camera: str, xy: tuple[float, float], radius: float = PICK_PX
                      ) -> tuple[str, bool] | None:
        """Select (or unselect) the 3D marker whose projection in ``camera`` is nearest ``xy``
        (px, in the shown frame), within ``radius`` px: (its name, now selected), or None."""
        snap = self.snapshot(images=False, cameras=[])
        if snap is None or snap.markers is None:
            return None
        names, where, _, _ = self._projected(camera, snap.markers)
        if not names:
            return None
        distance = np.linalg.norm(where - np.asarray(xy, np.float64), axis=1)
        row = int(np.argmin(distance))
        if distance[row] > radius:
            return None
        return names[row], self.bodies.toggle(names[row])

    def select_marker_named(self, name: str) -> bool:
        """Select (or unselect) marker ``name`` (the 3D view's pick); True when now selected."""
        return self.bodies.toggle(name)

    def selection_in(self, camera: str) -> np.ndarray:
        """(k, 2) px: where the selected markers of the shown frame project in ``camera``."""
        selected = set(self.bodies.selected)
        snap = self.snapshot(images=False, cameras=[]) if selected else None
        if snap is None or snap.markers is None:
            return np.empty((0, 2))
        names, where, _, _ = self._projected(camera, snap.markers)
        return where[[n in selected for n in names]].reshape(-1, 2)

    def create_body(self, name: str | None = None) -> RigidBody:
        """A rigid body from the selected markers where the shown frame has them (see
        :meth:`~openmocap.bodies.live.LiveBodies.create`); poses from the next frame."""
        snap = self.snapshot(images=False, cameras=[])
        self.bodies.mm_per_unit = MM_PER_UNIT.get(self.calibration.units, 1.0)
        return self.bodies.create(None if snap is None else snap.markers, name)

    def rename_body(self, old: str, new: str) -> RigidBody:
        return self.bodies.rename(old, new)

    def delete_body(self, name: str) -> None:
        self.bodies.delete(name)

    def save_bodies(self, path: str | Path) -> list[RigidBody]:
        """Write the bodies as a ``bodies.toml`` (SPEC section 7)."""
        self.bodies.save(path)
        return self.bodies.bodies

    def load_bodies(self, path: str | Path) -> list[RigidBody]:
        """Track a ``bodies.toml``'s bodies instead of the current ones."""
        return self.bodies.load(path)

    # ----------------------------------------------------------------------------------------
    # NatNet: every processed frame to NatNet clients, as capture --natnet (a LiveNatNet)

    def start_natnet(self, host: str = "127.0.0.1", command_port: int = 1510,
                     data_port: int = 1511, multicast: str | None = None) -> NatNetStatus:
        """Serve the live markers (named as here), the unlabelled ones and the bodies'
        poses to NatNet clients on ``host``'s UDP ports, by unicast to each client or to
        the ``multicast`` group; the model follows the labels and bodies. An
        :class:`InputError` (one line: a port in use, a bad address) starts nothing."""
        shown = _without_placeholder(self._last[0] if self._last is not None else None)
        return self._natnet.start(
            host=host, command_port=command_port, data_port=data_port, multicast=multicast,
            m_per_unit=MM_PER_UNIT.get(self.calibration.units, 1.0) / 1000.0,
            bodies=self.bodies.bodies, names=[] if shown is None else shown.names)

    def stop_natnet(self) -> NatNetStatus | None:
        """Stop serving NatNet (the ports are free again); the final status, or None."""
        return self._natnet.stop()

    @property
    def natnet(self) -> NatNetStatus:
        """Serving or not, where, the clients connected, the frames sent and dropped."""
        return self._natnet.status

    # ----------------------------------------------------------------------------------------
    # Settings and calibration

    def set_setting(self, section: str, key: str, value: Any) -> None:
        """Change one setting (checked); threshold, areas, alpha and beta apply to the next
        frame, the others restart the core (the recording, if any, goes on)."""
        trial = Settings.from_dict(self.settings.to_dict())
        trial.update({section: {key: value}}, "parameters")
        setattr(getattr(self.settings, section), key, getattr(getattr(trial, section), key))
        if (section, key) not in LIVE_SETTINGS:
            self._request_restart()

    def load_settings(self, path: str | Path) -> Settings:
        """Replace every setting with a TOML file's (restarts the core)."""
        loaded = Settings.load(path)
        if self._recording is not None and loaded.plugins != self.settings.plugins:
            raise InputError(path, "changes the algorithms: stop the recording first")
        for part in dataclasses.fields(loaded):
            section = getattr(self.settings, part.name)
            for key, value in vars(getattr(loaded, part.name)).items():
                setattr(section, key, value)
        self._request_restart()
        return self.settings

    def save_settings(self, path: str | Path) -> None:
        try:
            self.settings.save(path)
        except OSError as err:
            raise InputError(path, f"cannot write: {err.strerror or err}") from None

    def set_calibration(self, calibration: Calibration, source: str = "calibration") -> None:
        """Reconstruct with ``calibration`` from now on. Cameras it lacks are set aside."""
        if self._recording is not None:
            raise InputError(source, "stop the recording before changing the calibration")
        keep = [c for c in self._cameras if c.name in calibration.names]
        if not keep:
            raise InputError(source, "holds none of the rig's cameras")
        dropped = [c.name for c in self._cameras if c.name not in calibration.names]
        with self._lock:
            self.calibration = calibration
            self.calibration_source = source
            if dropped:
                self._say("warning", f"{source} lacks {', '.join(dropped)}: "
                          "those cameras are left out")
                self._pending_cameras = [c.camera for c in keep]
        self._request_restart()

    def load_calibration(self, path: str | Path) -> Calibration:
        from openmocap.calibration.io import load_calibration

        calibration = load_calibration(path)
        self.set_calibration(calibration, str(path))
        return calibration

    def save_calibration(self, path: str | Path) -> None:
        from openmocap.calibration.io import save_calibration

        try:
            save_calibration(self.calibration, path)
        except OSError as err:
            raise InputError(path, f"cannot write: {err.strerror or err}") from None

    def replace_cameras(self, cameras: list[Camera], labels: Labels | None = None,
                        paced: bool | None = None) -> None:
        """Film with other cameras from now on (the calibration must hold them); ``labels``
        are their first frame's."""
        if self._recording is not None:
            raise InputError("cameras", "stop the recording first")
        missing = [c.name for c in cameras if c.name not in self.calibration.names]
        if missing:
            raise InputError("calibration", f"has no camera {missing[0]!r}")
        with self._lock:
            if paced is not None:
                self._paced = paced
            self._pending_cameras = list(cameras)
            self._pending_labels = labels or {}
        self._request_restart()
        self._wait(lambda: self._pending_cameras is None or not self.running)

    # ----------------------------------------------------------------------------------------
    # Recording

    @property
    def recording(self) -> RecordingStatus | None:
        rec = self._recording
        if rec is None:
            return None
        return RecordingStatus(rec.path, rec.frames, rec.frames / rec.rate, rec.first_index)

    @property
    def last_recording(self) -> RecordingStatus | None:
        """The recording that ended last (its file is complete)."""
        return self._record_done

    def default_output(self) -> Path:
        writer = load_class("writer", self.settings.plugins.writer, "plugins.writer")
        stamp = time.strftime("%Y%m%d_%H%M%S")
        path = self.output_folder / f"take_{stamp}{writer.suffix}"
        k = 1
        while path.exists():
            k += 1
            path = self.output_folder / f"take_{stamp}_{k}{writer.suffix}"
        return path

    def start_recording(self, path: str | Path | None = None) -> Path:
        """Write every frame from the next one to ``path`` (default: a dated file in
        :attr:`output_folder`). Raises :class:`InputError` when nothing is labelled or the
        file cannot be written; the live capture goes on either way."""
        if self._recording is not None:
            raise InputError("record", "already recording")
        if not self.running:
            raise InputError("record", "the cameras are not running")
        if not self._order and not self.tracks_mode:
            raise InputError("record", "label at least one marker first (or use the tracks "
                             "reconstruction mode, which needs no labels)")
        path = Path(path) if path is not None else self.default_output()
        if not path.parent.is_dir():
            raise InputError(path.parent, "output folder does not exist or is not a folder")
        writer_class = load_class("writer", self.settings.plugins.writer, "plugins.writer")
        try:
            inner = writer_class(path, list(self._order), self.rate, self.calibration.units)
        except OSError as err:
            raise InputError(path, f"cannot write: {err.strerror or err}") from None
        with self._cond:
            self._recording = _Recording(inner)
            self._record_done = None
            self._paused = False
            self._cond.notify_all()
        self._request_restart()
        return path

    def stop_recording(self) -> RecordingStatus | None:
        """End the recording; returns once its file is complete (None if none ran)."""
        rec = self._recording
        if rec is None:
            return self._record_done
        rec.stopping = True
        self._request_restart()
        if not self._wait(lambda: self._recording is None or not self.running):
            self._say("error", f"the recording to {rec.path} did not stop in time")
        return self._record_done

    def _finish_recording(self, error: str | None = None) -> None:
        """Close the recording's file (the worker's thread), reporting where it went."""
        rec = self._recording
        if rec is None:
            return
        status = RecordingStatus(rec.path, rec.frames, rec.frames / rec.rate, rec.first_index,
                                 True, error)
        try:
            rec.finish()
        except BaseException as err:
            partial = getattr(rec.inner, "partial_path", rec.path)
            try:
                rec.inner.abort(keep_partial=True)
            except BaseException:
                pass
            status.done = False
            status.error = f"{error + '; ' if error else ''}could not finish {rec.path}: {err}"
            self._say("error", f"{status.error}. The {rec.frames} frames recorded are in "
                      f"{partial}")
        else:
            if error:
                self._say("error", f"Recording stopped: {error}. {rec.frames} frames saved to "
                          f"{rec.path}")
            else:
                self._say("info", f"Saved {rec.frames} frames to {rec.path}")
        with self._cond:
            self._recording = None
            self._record_done = status
            self._cond.notify_all()

    # ----------------------------------------------------------------------------------------
    # What the preview shows

    def snapshot(self, images: bool = True, cameras: list[str] | None = None
                 ) -> Snapshot | None:
        """The newest processed frame (the frozen one when paused); None before the first.

        ``cameras``: the cameras to describe (default: all; ``[]`` for the markers alone).
        """
        with self._lock:
            paused = self._paused
            latest = self._frozen if paused else None
            if latest is None:
                core = self._core
                latest = (core.latest if core is not None else None) or self._last
            clicks = {cam: dict(t) for cam, t in self._clicks.items()} if paused else None
            described = [c for c in self._cameras if cameras is None or c.name in cameras]
            order = list(self._order)
        if latest is None:
            return None
        markers, views = latest
        shown = _without_placeholder(markers)
        by_name = {v.camera: v for v in views}
        tracking = self.settings.tracking
        states = []
        for cam in described:
            view = by_name.get(cam.name)
            if view is None:
                continue
            if clicks is not None:
                table = {n: xy for n, xy in clicks.get(cam.name, {}).items()
                         if np.isfinite(xy).all()}
                names = [n for n in order if n in table]
                xy = np.array([table[n] for n in names], dtype=np.float64).reshape(-1, 2)
                measured = np.ones(len(names), dtype=bool)
                gates = np.full(len(names), tracking.gate_px(*cam.size))
            elif view.tracked is not None:
                names, xy, measured = _tracks(view)
                gates = np.full(len(names), tracking.gate_px(*cam.size))
            else:
                names, xy, measured, gates = self._projected(cam.name, shown)
            states.append(CameraState(
                cam.name, cam.size, view.index, cam.image(view.index) if images else None,
                view.pois, names, xy, measured, gates, cam.fps(),
            ))
        bones = self._bones(shown.names) if shown is not None else []
        return Snapshot(views[0].index if views else -1, states, shown, bones, paused,
                        self.recording, self.bodies.poses)

    def is_named(self, name: str) -> bool:
        """``name`` is a marker's name, not one the 3D tracker made up for an unnamed track
        (``M001``...; a label or joint name of that form still counts as a name)."""
        if name == PLACEHOLDER:
            return False
        return not is_unnamed(name) or name in self._order or name in self.names

    def name_counts(self) -> tuple[int, int]:
        """(named, shown): of the markers the newest frame shows (those with a position), how
        many carry a name (see :meth:`is_named`); (0, 0) before the first frame."""
        snap = self.snapshot(images=False, cameras=[])
        if snap is None or snap.markers is None:
            return 0, 0
        markers = snap.markers
        shown = [n for n, ok in zip(markers.names, np.isfinite(markers.xyz).all(axis=1),
                                    strict=True) if ok]
        return sum(self.is_named(n) for n in shown), len(shown)

    def _bones(self, names: list[str]) -> list[tuple[int, int]]:
        """:func:`bones_between` the skeleton's joints, for the markers ``names`` (kept for
        the next frame, whose names are nearly always the same)."""
        key = (id(self.skeleton), tuple(names))
        cached = self._bones_cache
        if cached is None or cached[0] != key:
            cached = self._bones_cache = (key, bones_between(self.skeleton, names))
        return list(cached[1])

    def _projected(self, camera: str, markers: Markers3D | None
                   ) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
        """The 3D markers ``camera`` saw, as tracks: names, projections (k, 2) px, all
        measured, and the 3D tracker's gate at each marker's depth (k,) px."""
        empty = ([], np.empty((0, 2)), np.empty(0, dtype=bool), np.empty(0))
        if markers is None or camera not in self.calibration.names:
            return empty
        c = self.calibration.names.index(camera)
        used = np.isfinite(markers.xyz).all(axis=1)
        if markers.cameras.ndim == 2 and markers.cameras.shape[1] > c:
            used &= markers.cameras[:, c]
        if not used.any():
            return empty
        model = self.calibration.cameras[c]
        xyz = markers.xyz[used]
        xy = model.project(xyz)
        depth = model.depth(xyz) * MM_PER_UNIT.get(self.calibration.units, 1.0)
        tracks = getattr(self.settings, "tracks", None)
        gate_mm = getattr(tracks, "gate_mm", 0.0)
        gates = np.where(depth > 0, model.K[0, 0] * gate_mm / np.maximum(depth, 1e-9), 0.0)
        names = [n for n, u in zip(markers.names, used, strict=True) if u]
        return names, xy, np.ones(len(names), dtype=bool), gates

    def fps(self) -> dict[str, float]:
        """Frames per second each camera delivers (over the last second)."""
        return {c.name: c.fps() for c in self._cameras}

    # ----------------------------------------------------------------------------------------
    # Calibration input

    def correspondences(self, cameras: list[str] | None = None, max_points: int | None = None
                        ) -> tuple[np.ndarray, list[str], list[tuple[int, int]]]:
        """Labelled points measured in every one of ``cameras`` (default: all), over the recent
        frames: ``(len(cameras), n, 2)`` px observations, the camera names and their sizes.

        This is what the differential-evolution calibration takes: the same
        label seen by each camera in the same frame is one 3D point.
        """
        with self._lock:
            frames = list(self._correspondences)
            names = [c.name for c in self._cameras]
            sizes = {c.name: c.size for c in self._cameras}
        cameras = cameras or names
        rows = [names.index(c) for c in cameras]
        if not frames:
            return np.empty((len(rows), 0, 2)), cameras, [sizes[c] for c in cameras]
        width = max(f.shape[1] for f in frames)
        stack = np.full((len(frames), len(names), width, 2), np.nan)
        for i, f in enumerate(frames):
            stack[i, : f.shape[0], : f.shape[1]] = f
        obs = stack[:, rows].transpose(1, 0, 2, 3).reshape(len(rows), -1, 2)
        ok = np.isfinite(obs).all(axis=(0, 2))
        obs = obs[:, ok]
        if max_points is not None and obs.shape[1] > max_points:
            pick = np.round(np.linspace(0, obs.shape[1] - 1, max_points)).astype(int)
            obs = obs[:, pick]
        return obs, cameras, [sizes[c] for c in cameras]

    def start_wand_collection(self) -> None:
        """Keep every frame's POIs from now on (afresh), to find the wand in (see
        :meth:`wand_samples`)."""
        with self._lock:
            self._wand_pois = [[] for _ in self._cameras]
            self._wand_found = None
            self._wand_collecting = True

    def stop_wand_collection(self, discard: bool = False) -> None:
        """Stop keeping POIs; the samples so far stay for :meth:`calibrate_wand` unless
        ``discard``."""
        with self._lock:
            self._wand_collecting = False
            if discard:
                self._wand_pois = None
                self._wand_found = None

    @property
    def collecting_wand(self) -> bool:
        return self._wand_collecting

    def wand_samples(self):  # -> WandSamples | None
        """The wand as each camera saw it in the frames collected so far (None when not
        collecting). Frames are searched once: calling this often costs only the new ones."""
        from openmocap.calibration.wand import WandSamples, find_wand, pad_pois

        with self._lock:
            if self._wand_pois is None:
                return None
            pois = [list(per_camera) for per_camera in self._wand_pois]
            cameras = [c.name for c in self._cameras]
            sizes = [c.size for c in self._cameras]
            found = self._wand_found
        n = min((len(p) for p in pois), default=0)
        if found is None or len(found[0]) != len(cameras):
            found = ([np.empty((0, 3, 2)) for _ in cameras], [np.empty(0) for _ in cameras])
        done = len(found[0][0])
        if n > done:
            chunks, fractions = [], []
            for c in range(len(cameras)):
                wand, fraction = find_wand(pad_pois(pois[c][done:n]))
                chunks.append(np.concatenate([found[0][c], wand]))
                fractions.append(np.concatenate([found[1][c], fraction]))
            found = (chunks, fractions)
            with self._lock:
                if self._wand_pois is not None:
                    self._wand_found = found
        pixels = np.stack(found[0]) if cameras else np.empty((0, 0, 3, 2))
        ratios = np.array([float(np.nanmedian(f)) if np.isfinite(f).any() else np.nan
                           for f in found[1]])
        return WandSamples(cameras, sizes, pixels, np.arange(pixels.shape[1]), ratios)

    def calibrate_wand(self, options=None) -> Job:  # options: WandOptions | None
        """Calibrate every camera from the wand samples collected, in the background; the
        job's result is ``(Calibration, CalibrationReport)``."""
        from openmocap.calibration.bundle import calibrate_wand
        from openmocap.calibration.wand import check_wand_samples

        samples = self.wand_samples()
        if samples is None:
            raise InputError("wand", "collect wand samples first")
        check_wand_samples(samples, "wand samples")

        def work(progress: Callable[[float], bool]):
            calibration, report = calibrate_wand(samples, options, progress)
            calibration.metadata["method"] = "wand"
            return calibration, report
        return Job("wand", work)

    def calibrate_de(self, cameras: tuple[str, str], parameters=None,
                     max_points: int = 300) -> Job:  # parameters: DEParameters | None
        """The original's two-camera calibration by differential evolution, from the labelled
        markers both cameras measured in the recent frames (less the pairs that no single
        epipolar geometry explains: labels a tracker swapped); in the background, the job's
        result is ``(Calibration, CalibrationReport)``."""
        from openmocap.calibration.differential_evolution import calibrate_two_cameras

        if len(cameras) != 2 or cameras[0] == cameras[1]:
            raise InputError("cameras", "differential evolution calibrates two different cameras")
        obs, names, sizes = self.correspondences(list(cameras))
        obs = epipolar_inliers(obs)
        if max_points is not None and obs.shape[1] > max_points:
            obs = obs[:, np.round(np.linspace(0, obs.shape[1] - 1, max_points)).astype(int)]
        if obs.shape[1] < 6:
            hint = (" (it needs the labelled reconstruction mode, whose 2D trackers follow the "
                    "labels without a calibration)" if self.tracks_mode else "")
            raise InputError("differential evolution", f"{obs.shape[1]} labelled points seen "
                             f"by both {cameras[0]} and {cameras[1]}, at least 6 needed{hint}")
        if parameters is not None:
            parameters.check()

        def work(progress: Callable[[float], bool]):
            return calibrate_two_cameras(obs[0], obs[1], (sizes[0], sizes[1]),
                                         (names[0], names[1]), parameters, progress)
        return Job("differential-evolution", work)

    def process_take(self, take: str | Path, output: str | Path | None = None,
                     labels: str | Path | None = None) -> Job:
        """Reprocess a recorded take with the current settings, in the background."""
        from openmocap.processing import process_take

        settings = Settings.from_dict(self.settings.to_dict())

        def work(progress: Callable[[float], bool]):
            def on_frame(done: int, total: int) -> None:
                if progress(done / max(total, 1)):
                    raise InputError(take, "processing cancelled")
            return process_take(take, output, labels=labels, settings=settings,
                                on_frame=on_frame)
        return Job("process", work)

    # ----------------------------------------------------------------------------------------
    # The worker

    def _request_restart(self) -> None:
        with self._cond:
            self._restart = True
            self._cond.notify_all()
        self._stop_core()

    def _stop_core(self) -> None:
        core = self._core
        if core is not None:
            core.stop()

    def _wait(self, done: Callable[[], bool], timeout: float = WAIT_S) -> bool:
        end = time.monotonic() + timeout
        with self._cond:
            while not done():
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.1))
                if not done():
                    self._stop_core()  # a stop asked before the run began is re-sent
        return True

    def _work(self) -> None:
        opened = []
        try:
            for cam in self._cameras:
                try:
                    cam.open_device()
                    opened.append(cam)
                except BaseException as err:
                    cam.lost = err
            self._drop_lost("could not be opened")
            if self.warm_up:
                self._warm_up()
            while True:
                with self._cond:
                    self._adopt_pending(opened)
                    while (self._paused or not self._cameras) and not self._closing:
                        self._idle = True
                        self._cond.notify_all()
                        self._cond.wait(0.5)
                        self._adopt_pending(opened)
                    self._idle = False
                    if self._closing:
                        break
                    self._restart = False
                self._segment()
        except BaseException as err:  # never silent: the window shows it
            self._say("error", f"capture stopped: {type(err).__name__}: {err}")
        finally:
            if self._recording is not None:
                self._recording.stopping = True
                self._finish_recording()
            for cam in opened:
                try:
                    cam.close_device()
                except BaseException as err:
                    self._say("warning", f"{cam.name}: could not close: {err}")
            with self._cond:
                self._idle = True
                self._core = None
                self._cond.notify_all()

    def _warm_up(self) -> None:
        """:func:`~openmocap.core.warm_up` before the first live frame."""
        self._preparing = "preparing the detectors and trackers (compiled on the first start)"
        from openmocap.core import warm_up

        warm_up(self.settings, [c.camera for c in self._cameras], lambda: self._closing)

    def _adopt_pending(self, opened: list[LiveCamera]) -> None:
        """Switch to cameras asked for by :meth:`replace_cameras` or :meth:`set_calibration`."""
        if self._pending_cameras is None:
            return
        old = {id(c.camera): c for c in self._cameras}
        new = []
        for camera in self._pending_cameras:
            if id(camera) in old:
                new.append(old.pop(id(camera)))
                continue
            live = LiveCamera(camera, self._paced)
            try:
                live.open_device()
            except BaseException as err:
                self._say("error", f"{camera.name} could not be opened: {err}")
                continue
            opened.append(live)
            new.append(live)
        for cam in old.values():
            if cam in opened:
                opened.remove(cam)
                try:
                    cam.close_device()
                except BaseException as err:
                    self._say("warning", f"{cam.name}: could not close: {err}")
        fresh = self._pending_labels is not None
        renamed = [c.name for c in new] != [c.name for c in self._cameras]
        self._cameras = new
        if fresh:
            self._set_labels(self._pending_labels or {})
            self._last = self._frozen = None
            self._last_index = -1
        else:
            self._clicks = {c.name: self._clicks.get(c.name, {}) for c in new}
            self._drop_unused()
        self._pending_cameras = self._pending_labels = None
        if self._wand_pois is not None and renamed:
            self._wand_pois = [[] for _ in self._cameras] if self._wand_collecting else None
            self._wand_found = None
        self._cond.notify_all()

    def _core_labels(self) -> Labels:
        """The core's labels: the first camera names every label (NaN where it has no click)
        so that the markers keep their order and a label no camera sees is kept."""
        names = self._order or ([] if self.tracks_mode else [PLACEHOLDER])
        cams = [c.name for c in self._cameras]
        labels: Labels = {}
        for k, cam in enumerate(cams):
            table = self._clicks.get(cam, {})
            if k == 0:
                labels[cam] = {n: table.get(n, (math.nan, math.nan)) for n in names}
            else:
                labels[cam] = {n: table[n] for n in names if n in table}
        return labels

    def _segment(self) -> None:
        """One core run, from the frame after the last processed, until a restart or an error."""
        if self._last is None:
            self._preparing = "starting the cameras"
        from openmocap.core import Core

        with self._lock:
            start = self._last_index + 1
            for cam in self._cameras:
                cam.begin(start)
            rec = self._recording
            try:
                core = Core(list(self._cameras), self.calibration, self._core_labels(),
                            self.settings, self.calibration_source, "labels")
            except InputError as err:
                self._say("error", str(err))
                self._paused = True
                return
            core.marker_model = self._marker_model
            self._core = core
            self._segments += 1
            restart_now = self._restart or self._paused or self._closing
        if restart_now:
            core.stop()
        error: BaseException | None = None
        processed = [0]

        def on_frame(i: int, markers: Markers3D, views: list[CameraView]) -> None:
            processed[0] += 1
            self._on_frame(markers, views)
            if self._restart or self._paused or self._closing:
                core.stop()

        try:
            core.run([rec] if rec is not None else [], on_frame, keep_partial=True)
        except BaseException as err:
            error = err
        with self._cond:
            self._core = None
            if self._last is not None:
                self._frozen = self._last
                self._clicks = self._current_labels(self._last, coast=True)
        lost = [c for c in self._cameras if c.lost is not None]
        ended = [c for c in self._cameras if c.ended]
        if error is not None or lost or (ended and not self._restart):
            reason = self._failure(error, lost, ended)
            self._finish_recording(reason)
            self._drop_lost("lost")
            if processed[0] == 0 or len(self._cameras) < 1 or ended:
                with self._cond:
                    self._paused = True
        elif rec is not None and (rec.stopping or self._closing):
            self._finish_recording()

    def _failure(self, error: BaseException | None, lost: list[LiveCamera],
                 ended: list[LiveCamera]) -> str:
        if lost:
            return "; ".join(f"camera {c.name} lost ({_describe(c.lost)})" for c in lost)
        if error is not None:
            return _describe(error)
        return f"camera {', '.join(c.name for c in ended)} has no more frames"

    def _drop_lost(self, how: str) -> None:
        lost = [c for c in self._cameras if c.lost is not None]
        if not lost:
            return
        with self._cond:
            self._cameras = [c for c in self._cameras if c.lost is None]
            for cam in lost:
                self._clicks.pop(cam.name, None)
            self._drop_unused()
        what = "; ".join(f"camera {c.name} {how} ({_describe(c.lost)})" for c in lost)
        left = len(self._cameras)
        self._say("error", f"{what}; "
                  + (f"going on with {left} camera{'s' * (left != 1)}" if left else
                     "no camera left"))

    def _on_frame(self, markers: Markers3D, views: list[CameraView]) -> None:
        """In the capture thread, after each frame: keep what the preview and the
        calibration need (cheap: references and small copies)."""
        self.bodies.mm_per_unit = MM_PER_UNIT.get(self.calibration.units, 1.0)
        bodies, poses, assigned = self.bodies.solve_frame(views[0].index, markers)
        if self._natnet.serving:  # sends at once or queues: never waits for a client
            self._natnet.submit(views[0].index, markers, self.rate,
                                self.bodies.mm_per_unit / 1000.0, bodies, poses, assigned)
        self._last = (markers, views)
        self._preparing = None
        self._last_index = views[0].index
        self._learn_count += 1
        if self._learn_count % LEARN_EVERY == 0:
            self._learn(markers)
        rec = self._recording
        if rec is not None and rec.first_index is None and rec.frames:
            rec.first_index = views[0].index - rec.frames + 1
        if self._order and all(v.tracked is not None for v in views):
            obs = np.stack([np.where(v.tracked.measured[:, None], v.tracked.xy, np.nan)
                            for v in views])  # type: ignore[union-attr]
            self._correspondences.append(obs[:, : len(self._order)])
        wand = self._wand_pois
        if self._wand_collecting and wand is not None and len(wand) == len(views):
            for per_camera, view in zip(wand, views, strict=True):
                per_camera.append(view.pois.xy.copy())

    def _current_labels(self, last: tuple[Markers3D, list[CameraView]], coast: bool = False
                        ) -> Labels:
        """Where each label is in each camera in frame ``last`` (the labels it measured).
        With ``coast``, a label that no camera measures keeps its predicted positions (to be
        found again). In the tracks mode, a label is where its marker projects in the
        cameras that saw it."""
        markers, views = last
        out: Labels = {c.name: {} for c in self._cameras}
        if all(v.tracked is None for v in views):
            shown = _without_placeholder(markers)
            for cam in out:
                names, xy, _, _ = self._projected(cam, shown)
                out[cam] = {n: (float(p[0]), float(p[1]))
                            for n, p in zip(names, xy, strict=True) if n in self._order}
            return out
        tracks = {v.camera: _tracks(v) for v in views if v.camera in out}
        for cam, (names, xy, measured) in tracks.items():
            out[cam] = {n: (float(p[0]), float(p[1]))
                        for n, p, m in zip(names, xy, measured, strict=True) if m}
        if coast:
            seen = {n for table in out.values() for n in table}
            for cam, (names, xy, _) in tracks.items():
                for n, p in zip(names, xy, strict=True):
                    if n not in seen and n in self._order:
                        out[cam][n] = (float(p[0]), float(p[1]))
        return out


def _tracks(view: CameraView) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(names, (k, 2) px, (k,) measured) of a view's labelled tracks with a position."""
    tracked = view.tracked
    if tracked is None:
        return [], np.empty((0, 2)), np.empty(0, dtype=bool)
    ok = np.array([n != PLACEHOLDER for n in tracked.labels], dtype=bool)
    ok &= np.isfinite(tracked.xy).all(axis=1)
    names = [n for n, k in zip(tracked.labels, ok, strict=True) if k]
    return names, tracked.xy[ok], tracked.measured[ok]


def _without_placeholder(markers: Markers3D | None) -> Markers3D | None:
    if markers is None or PLACEHOLDER not in markers.names:
        return markers
    keep = [i for i, n in enumerate(markers.names) if n != PLACEHOLDER]
    return Markers3D([markers.names[i] for i in keep], markers.xyz[keep],
                     markers.residual[keep], markers.cameras[keep])


def _describe(err: BaseException | None) -> str:
    if err is None:
        return "no frames"
    if isinstance(err, InputError):
        return str(err)
    if isinstance(err, OSError) and err.strerror:
        where = f"{err.filename}: " if err.filename else ""
        return f"{where}{err.strerror}"
    text = str(err)
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


# --------------------------------------------------------------------------------------------
# The synthetic rig: what the application runs on when no camera is attached


class SyntheticRig:
    """The synthetic rig the default session films (the packaged walk, played forward and
    back again without a jump: see :func:`~openmocap.cameras.synthetic.looped_position`),
    and a wand for it."""

    def __init__(self, n_cameras: int = 4, rate: float = 100.0, seed: int = 0) -> None:
        self.n_cameras, self.rate, self.seed = n_cameras, rate, seed
        self.calibration: Calibration | None = None
        self.scene = "walk"
        self._walk = None

    def walk(self) -> tuple[list[Camera], Calibration, Labels]:
        """New cameras filming the walk from its start, their true calibration, and the
        walk's first-frame labels (the scene is built once)."""
        from openmocap.cameras.synthetic import SyntheticCamera, synthetic_rig_cameras
        from openmocap.synthetic.take import first_frame_labels

        if self._walk is None:
            cameras, calibration = synthetic_rig_cameras(self.n_cameras, rate=self.rate,
                                                         seed=self.seed, realtime=False)
            self._walk = cameras[0].scene
            self.calibration = calibration
        else:
            scene = self._walk
            cameras = [SyntheticCamera(model, rate=self.rate, realtime=False, seed=self.seed,
                                       scene=scene, scene_index=k)
                       for k, model in enumerate(scene.calibration.cameras)]
        assert self.calibration is not None
        self.scene = "walk"
        labels = {cam: {n: (xy[0], xy[1]) for n, xy in table.items()}
                  for cam, table in first_frame_labels(self._walk).items()}
        return list(cameras), self.calibration, labels

    def wand(self, duration: float = 30.0) -> list[Camera]:
        """Cameras of the same rig filming a wand waved through the walk's volume."""
        from openmocap.cameras.synthetic import SyntheticCamera
        from openmocap.synthetic.wand import wand_scene

        if self.calibration is None:
            self.walk()
        assert self.calibration is not None
        scene = wand_scene(self.calibration, duration, self.rate, seed=self.seed)
        self.scene = "wand"
        return [SyntheticCamera(model, rate=self.rate, realtime=False, seed=self.seed,
                                scene=scene, scene_index=k)
                for k, model in enumerate(self.calibration.cameras)]


def synthetic_session(n_cameras: int = 4, rate: float = 100.0, seed: int = 0,
                      settings: Settings | None = None, labelled: bool = True,
                      keep: list[int] | None = None, **kwargs: Any) -> Session:
    """A session on the synthetic rig of ``n_cameras`` filming the packaged walk (only the
    cameras ``keep``, if given), its markers labelled with their joint names
    (``labelled``), and the walk's skeleton for names and bones."""
    from importlib import resources

    from openmocap.labels.bvh import read_bvh

    rig = SyntheticRig(n_cameras, rate, seed)
    cameras, calibration, labels = rig.walk()
    if keep is not None:
        cameras = [cameras[k] for k in keep]
        calibration = calibration.subset([c.name for c in cameras])
        labels = {c.name: labels.get(c.name, {}) for c in cameras}
        rig = None  # the wand would film with every camera
    calibration.metadata.setdefault("method", "synthetic (true)")
    ref = resources.files("openmocap.synthetic") / "data" / "cmu_131_01_walk.bvh"
    with resources.as_file(ref) as path:
        skeleton = read_bvh(path).skeleton
    session = Session(cameras, calibration, settings, paced=True, names=skeleton.names,
                      skeleton=skeleton, labels=labels if labelled else None, rig=rig,
                      **kwargs)
    session.names_source = "packaged walk (CMU 131_01)"
    return session
