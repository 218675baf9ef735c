"""Live cameras that film a motion on the synthetic rig."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from openmocap.calibration.camera import Calibration, CameraModel
from openmocap.cameras.base import Camera
from openmocap.motion.sources import Motion
from openmocap.synthetic.render import Clutter, RenderStyle, pixel_light, render_light
from openmocap.synthetic.scene import Scene, build_scene, mark_clutter, observe, prepare_motion
from openmocap.types import Frame, MarkerTable

LIGHT_CACHE_BYTES = 24_000_000
"""Most memory one camera spends keeping its frames' marker light (see :meth:`SyntheticCamera.
grab`); a motion too long for it has its later frames' light computed on every loop."""
LOOP_MODES = ("bounce", "wrap")
"""How a looping camera plays its motion again (see :func:`looped_position`)."""
EASE_S = 0.1
"""A bouncing camera slows down to a stop over this long before each end of its motion, and
speeds up again after it (see :func:`looped_position`)."""


def looped_position(index: int, n_frames: int, mode: str = "bounce", ease: float = 0.0
                    ) -> float:
    """The (fractional) frame of an ``n_frames`` motion a looping camera shows as its frame
    ``index``.

    ``"bounce"`` plays the motion forward, then backward, then forward again: every step
    between two frames shown is at most a step of the motion itself, so the markers never
    jump (a walk would jump back from where it ends to where it starts, and every 3D track
    would die there). To turn round without a jerk either (a marker's velocity reversed in
    one frame is a step twice its speed away from where a tracker predicts it), the playback
    slows to a stop over the ``ease`` frames before each end, and speeds up over the ``ease``
    frames after (a parabola in time; at most half the motion): frame ``index`` 0 shows frame
    0, and the period is ``2 * (n_frames - 1 + ease)`` frames. ``"wrap"`` starts again from
    frame 0 after frame ``n_frames - 1``.
    """
    if mode not in LOOP_MODES:
        raise ValueError(f"loop mode must be one of {', '.join(LOOP_MODES)}, got {mode!r}")
    if n_frames <= 1:
        return 0.0
    if mode == "wrap":
        return float(index % n_frames)
    last = n_frames - 1
    ease = min(max(float(ease), 0.0), last / 2)
    half = last + ease
    t = float(index) % (2 * half)
    if t > half:
        t = 2 * half - t  # on the way back
    if ease > 0 and t < ease:
        return t * t / (2 * ease)
    if ease > 0 and t > half - ease:
        return last - (half - t) ** 2 / (2 * ease)
    return t - ease / 2


class SyntheticCamera(Camera):
    """Renders frames of ``motion`` as ``model`` sees it, at ``rate`` frames per second.

    Parameters
    ----------
    model : the camera's calibration (its ``name`` and ``size`` are the camera's).
    motion : a path, Motion, MarkerTable or None (the packaged walk); it is
        resampled to ``rate``.
    rate : frames per second.
    realtime : :meth:`grab` waits until frame i's time (i / rate after
        :meth:`open`); False renders as fast as asked.
    loop : play the motion again after its last frame, as ``loop_mode`` says; otherwise
        :meth:`grab` returns None after ``n_frames`` (default: the motion's length).
    loop_mode : ``"bounce"`` (forward, then backward: no jump) or ``"wrap"`` (from frame 0
        again); see :func:`looped_position`.
    ease_s : a bouncing camera slows to a stop over this long before each end of the motion
        (and speeds up after); its frames there show the motion between two of its frames
        (the markers' pixels interpolated).
    clutter : static clutter for this camera (see :class:`Clutter`), or None.
    seed : seeds the sensor noise.

    Frame ``index`` counts from 0 since :meth:`open` and its ``timestamp`` is
    ``index / rate``; frame ``index`` shows the motion at :meth:`motion_position`
    ``(index)``.
    Each motion frame's marker light is computed once and kept (up to
    :data:`LIGHT_CACHE_BYTES`), so a looping camera renders its later loops
    several times faster; the images are the scene's (:meth:`Scene.render`) all the same.
    """

    def __init__(
        self,
        model: CameraModel,
        motion: str | Path | Motion | MarkerTable | None = None,
        rate: float = 100.0,
        *,
        realtime: bool = True,
        loop: bool = True,
        loop_mode: str = "bounce",
        ease_s: float = EASE_S,
        n_frames: int | None = None,
        style: RenderStyle = RenderStyle(),  # noqa: B008 - frozen dataclass
        clutter: Clutter | None = None,
        occlusion: bool = True,
        seed: int = 0,
        scene: Scene | None = None,
        scene_index: int = 0,
    ) -> None:
        self.name = model.name
        self.size = model.size
        self.rate = float(rate)
        self.realtime = realtime
        self.live = realtime
        self.loop = loop
        if loop_mode not in LOOP_MODES:
            raise ValueError(f"loop_mode must be one of {', '.join(LOOP_MODES)}, "
                             f"got {loop_mode!r}")
        self.loop_mode = loop_mode
        self.ease = max(float(ease_s), 0.0) * self.rate
        """Frames a bouncing camera takes to slow down to each end of the motion."""
        if scene is None:
            prepared = prepare_motion(motion, rate, n_frames)
            calibration = Calibration([model])
            views = observe(prepared, calibration, style, occlusion)
            if clutter is not None:
                mark_clutter(views, [clutter])
            scene = Scene(prepared, calibration, views, None if clutter is None else [clutter],
                          style, seed)
            scene_index = 0
        self.scene = scene
        self._k = scene_index
        self.n_frames = scene.n_frames if n_frames is None else min(n_frames, scene.n_frames)
        self._seed = seed
        self._index = 0
        self._opened = False
        self._start: float | None = None
        self._rng = np.random.default_rng([seed, scene_index, 2])
        self._light: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._light_bytes = 0

    @property
    def scene_index(self) -> int:
        """This camera's index in :attr:`scene`."""
        return self._k

    def motion_position(self, index: int) -> float:
        """The (fractional) motion frame this camera's frame ``index`` shows (see
        :func:`looped_position`)."""
        if not self.loop:
            return float(index)
        return looped_position(index, self.n_frames, self.loop_mode, self.ease)

    def open(self) -> None:
        """Ready the camera (live, its frames' marker light); its clock starts with the first
        :meth:`grab`, as a real camera's stream does, so that cameras opened one after the
        other still film in step."""
        if self.realtime and self.loop:
            self._prepare()
        self._index = 0
        self._opened = True
        self._start = None
        self._rng = np.random.default_rng([self._seed, self._k, 2])

    def close(self) -> None:
        self._opened = False
        self._start = None

    def __len__(self) -> int:
        if self.loop:
            raise TypeError("a looping SyntheticCamera is a live source with no length")
        return self.n_frames

    def grab(self) -> Frame | None:
        if not self._opened:
            self.open()
        if self._start is None:
            self._start = time.perf_counter()
        i = self._index
        if not self.loop and i >= self.n_frames:
            return None
        if self.realtime:
            wait = self._start + i / self.rate - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        image = self._render(self.motion_position(i))
        self._index += 1
        return Frame(self.name, i, i / self.rate, image)

    def _prepare(self) -> None:
        """Keep every whole frame's marker light now (as far as ``LIGHT_CACHE_BYTES`` goes),
        rather than on the first play of the motion: computing it costs ten times a frame's
        rendering from it, and live, on a few cameras at 100 Hz, the first seconds of a
        capture would take the CPU the pipeline needs."""
        for frame in range(self.n_frames):
            if self._light_bytes >= LIGHT_CACHE_BYTES:
                break
            self._light_of(float(frame))

    def _light_of(self, position: float) -> tuple[np.ndarray, np.ndarray]:
        """The marker light of motion frame ``position`` (kept while the cache has room)."""
        key = round(position, 6)
        light = self._light.get(key)
        if light is None:
            pixels, radius = self._markers_at(key)
            light = pixel_light(self.size, pixels, radius, self.scene.style)
            light = (light[0].astype(np.int32), light[1])
            size = light[0].nbytes + light[1].nbytes
            if self._light_bytes + size <= LIGHT_CACHE_BYTES:
                self._light[key] = light
                self._light_bytes += size
        return light

    def _render(self, position: float) -> np.ndarray:
        """(height, width) uint8 image of the motion at frame ``position``: at a whole frame,
        ``Scene.render``'s, from the frame's marker light kept since the last loop; between
        two frames, the markers drawn in the nearer one, at their pixels interpolated."""
        scene = self.scene
        light = self._light_of(position)
        clutter = None if scene.clutter is None else scene.clutter[self._k]
        return render_light(self.size, light[0], light[1], self._rng, scene.style, clutter)

    def _markers_at(self, position: float) -> tuple[np.ndarray, np.ndarray]:
        """(k, 2) pixels and (k,) radii of the markers drawn at motion frame ``position``."""
        views, k = self.scene.views, self._k
        whole = int(round(position))
        drawn = views.drawn[k, whole]
        if abs(position - whole) < 1e-6:
            return views.pixels[k, whole, drawn], views.radius[k, whole, drawn]
        f0 = min(int(np.floor(position)), self.n_frames - 2)
        w = position - f0
        pixels = (1 - w) * views.pixels[k, f0] + w * views.pixels[k, f0 + 1]
        radius = (1 - w) * views.radius[k, f0] + w * views.radius[k, f0 + 1]
        lacking = ~(np.isfinite(pixels).all(axis=1) & np.isfinite(radius))
        pixels[lacking] = views.pixels[k, whole, lacking]
        radius[lacking] = views.radius[k, whole, lacking]
        return pixels[drawn], radius[drawn]


def synthetic_rig_cameras(
    n: int = 4,
    motion: str | Path | Motion | MarkerTable | None = None,
    rate: float = 100.0,
    *,
    seed: int = 0,
    realtime: bool = True,
    loop: bool = True,
    loop_mode: str = "bounce",
    ease_s: float = EASE_S,
    n_frames: int | None = None,
    style: RenderStyle = RenderStyle(),  # noqa: B008 - frozen dataclass
    clutter: bool = True,
    occlusion: bool = True,
) -> tuple[list[SyntheticCamera], Calibration]:
    """``n`` live cameras around ``motion`` (default: the packaged walk) and their true calibration.

    The rig, clutter and views are the ones :func:`~openmocap.synthetic.take.render_take`
    would produce with the same arguments.
    """
    scene = build_scene(motion, n, n_frames, rate, seed, style, clutter, occlusion)
    cameras = [
        SyntheticCamera(model, rate=rate, realtime=realtime, loop=loop, loop_mode=loop_mode,
                        ease_s=ease_s, style=style, seed=seed, scene=scene, scene_index=k)
        for k, model in enumerate(scene.calibration.cameras)
    ]
    return cameras, scene.calibration
