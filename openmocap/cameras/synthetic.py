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
    loop : start the motion again after its last frame; otherwise
        :meth:`grab` returns None after ``n_frames`` (default: the motion's length).
    clutter : static clutter for this camera (see :class:`Clutter`), or None.
    seed : seeds the sensor noise.

    Frame ``index`` counts from 0 since :meth:`open` and its ``timestamp`` is
    ``index / rate``; frame ``index`` shows motion frame ``index % n_frames``.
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
        self._start: float | None = None
        self._rng = np.random.default_rng([seed, scene_index, 2])
        self._light: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._light_bytes = 0

    @property
    def scene_index(self) -> int:
        """This camera's index in :attr:`scene`."""
        return self._k

    def open(self) -> None:
        self._index = 0
        self._start = time.perf_counter()
        self._rng = np.random.default_rng([self._seed, self._k, 2])

    def close(self) -> None:
        self._start = None

    def __len__(self) -> int:
        if self.loop:
            raise TypeError("a looping SyntheticCamera is a live source with no length")
        return self.n_frames

    def grab(self) -> Frame | None:
        if self._start is None:
            self.open()
        i = self._index
        if not self.loop and i >= self.n_frames:
            return None
        if self.realtime:
            wait = self._start + i / self.rate - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        image = self._render(i % self.n_frames)
        self._index += 1
        return Frame(self.name, i, i / self.rate, image)

    def _render(self, frame: int) -> np.ndarray:
        """(height, width) uint8 image of motion frame ``frame``: ``Scene.render``'s, from
        the frame's marker light kept since the last loop."""
        scene = self.scene
        light = self._light.get(frame)
        if light is None:
            views = scene.views
            drawn = views.drawn[self._k, frame]
            light = pixel_light(self.size, views.pixels[self._k, frame, drawn],
                                views.radius[self._k, frame, drawn], scene.style)
            light = (light[0].astype(np.int32), light[1])
            size = light[0].nbytes + light[1].nbytes
            if self._light_bytes + size <= LIGHT_CACHE_BYTES:
                self._light[frame] = light
                self._light_bytes += size
        clutter = None if scene.clutter is None else scene.clutter[self._k]
        return render_light(self.size, light[0], light[1], self._rng, scene.style, clutter)


def synthetic_rig_cameras(
    n: int = 4,
    motion: str | Path | Motion | MarkerTable | None = None,
    rate: float = 100.0,
    *,
    seed: int = 0,
    realtime: bool = True,
    loop: bool = True,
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
        SyntheticCamera(model, rate=rate, realtime=realtime, loop=loop, style=style, seed=seed,
                        scene=scene, scene_index=k)
        for k, model in enumerate(scene.calibration.cameras)
    ]
    return cameras, scene.calibration
