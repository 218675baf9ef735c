"""Rendered takes: a synthetic rig filming a motion, written as a SPEC section 1 take.

``render_take`` writes::

    take/
      take.toml            rate, cameras
      calibration.toml     the rig's true calibration (SPEC section 2)
      labels.toml          frame 0: each camera's visible, isolated markers (SPEC section 3)
      ground_truth.npz     the truth, below
      cam0/frame_000000.png ...

``ground_truth.npz`` (read it with :func:`load_ground_truth`) holds, for C
cameras, F frames and M markers:

- ``names`` (M,) str: marker names, as in ``labels.toml``.
- ``cameras`` (C,) str: camera names, as in ``take.toml``.
- ``xyz`` (F, M, 3) float64: marker centres, mm, world frame of
  ``calibration.toml``; NaN where the motion has no sample.
- ``pixels`` (C, F, M, 2) float64: true distorted projections of the centres
  (``cv2.projectPoints`` of ``xyz`` through ``calibration.toml``), px.
- ``radius`` (C, F, M) float64: radius of each marker's disk in the image, px.
- ``drawn`` (C, F, M) bool: rendered (exists, in front, not hidden by the
  body, touching the image).
- ``visible`` (C, F, M) bool: drawn, wholly in the image, and isolated (no
  other marker's disk or clutter within 2 px of its disk) -- a detector
  should find it, at ``pixels``.
- ``hidden`` (C, F, M) bool: hidden by the body (self-occlusion).
- ``bones`` (B, 2) int64: marker index pairs of the body model (empty for
  C3D and TRC motion).
- ``rate`` () float64: frames per second.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import tomli_w

from openmocap.calibration.camera import Calibration
from openmocap.calibration.io import save_calibration
from openmocap.errors import InputError
from openmocap.motion.sources import Motion
from openmocap.synthetic.render import RenderStyle
from openmocap.synthetic.scene import Scene, build_scene
from openmocap.types import MarkerTable

GROUND_TRUTH = "ground_truth.npz"


@dataclass
class GroundTruth:
    """The content of ``ground_truth.npz`` (see the module docstring for every field)."""

    names: list[str]
    cameras: list[str]
    xyz: np.ndarray
    pixels: np.ndarray
    radius: np.ndarray
    drawn: np.ndarray
    visible: np.ndarray
    hidden: np.ndarray
    bones: np.ndarray
    rate: float


def render_take(
    out_dir: str | Path,
    motion: str | Path | Motion | MarkerTable | None = None,
    n_cameras: int = 4,
    n_frames: int | None = None,
    rate: float = 100.0,
    seed: int = 0,
    style: RenderStyle = RenderStyle(),  # noqa: B008 - frozen dataclass
    clutter: bool = True,
    occlusion: bool = True,
    progress: Callable[[int, int], None] | None = None,
    overwrite: bool = False,
    calibration: Calibration | None = None,
    speed: float = 1.0,
) -> Path:
    """Render a synthetic take into ``out_dir``.

    Parameters
    ----------
    out_dir : the take folder to create; it must not exist (or be empty)
        unless ``overwrite``.
    motion : a ``.bvh``/``.c3d``/``.trc`` path, a Motion or MarkerTable (mm,
        Z up), or None for the packaged walk.
    n_cameras : cameras in the ring, at least 1.
    n_frames : frames to render (None: the whole motion at ``rate``).
    rate : frames per second; the motion is resampled to it.
    seed : seeds the rig, the clutter and the sensor noise.
    clutter : add a static reflection, hot pixels and a glint per camera.
    occlusion : hide markers the body covers.
    progress : called as ``progress(frames_done, n_frames)`` after each frame.
    overwrite : replace an existing ``out_dir``.
    calibration : film with this rig instead of a ring placed around the
        motion (``n_cameras`` is then ignored); it is the take's
        ``calibration.toml``.
    speed : play the motion this many times as fast (2: faster limbs, half the frames).

    Returns
    -------
    Path of the take. It is written into a temporary folder beside
    ``out_dir`` and renamed at the end, so a failure leaves nothing behind.

    Raises
    ------
    InputError
        A missing or malformed motion file, ``n_cameras < 1``, or an
        occupied ``out_dir``.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise InputError(out_dir, "already exists and is not empty")
    scene = build_scene(motion, n_cameras, n_frames, rate, seed, style, clutter, occlusion,
                        calibration, speed)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".partial", dir=out_dir.parent))
    try:
        write_scene(scene, tmp, progress)
        _move_into_place(tmp, out_dir, overwrite)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _move_into_place(tmp: Path, out_dir: Path, overwrite: bool) -> None:
    tmp.chmod(0o755)
    if not out_dir.exists():
        os.replace(tmp, out_dir)
        return
    if out_dir.is_dir() and not any(out_dir.iterdir()):
        out_dir.rmdir()
        os.replace(tmp, out_dir)
        return
    if not overwrite:
        raise InputError(out_dir, "already exists and is not empty")
    old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
    os.replace(out_dir, old)
    os.replace(tmp, out_dir)
    if old.is_dir():
        shutil.rmtree(old, ignore_errors=True)
    else:
        old.unlink(missing_ok=True)


def write_scene(scene: Scene, folder: Path, progress: Callable[[int, int], None] | None = None
                ) -> None:
    """Write every file of the take for ``scene`` into the existing ``folder``."""
    names = scene.calibration.names
    (folder / "take.toml").write_text(
        tomli_w.dumps({"rate": float(scene.motion.rate), "cameras": names})
    )
    save_calibration(scene.calibration, folder / "calibration.toml")
    (folder / "labels.toml").write_text(tomli_w.dumps(first_frame_labels(scene)))
    save_ground_truth(scene, folder / GROUND_TRUTH)
    for name in names:
        (folder / name).mkdir()
    rngs = [np.random.default_rng([scene.seed, k, 1]) for k in range(len(names))]
    for frame in range(scene.n_frames):
        for k, name in enumerate(names):
            path = folder / name / f"frame_{frame:06d}.png"
            if not cv2.imwrite(str(path), scene.render(k, frame, rngs[k])):
                raise OSError(f"{path}: could not write the image")
        if progress is not None:
            progress(frame + 1, scene.n_frames)


def first_frame_labels(scene: Scene) -> dict[str, dict[str, list[float]]]:
    """SPEC section 3 labels: per camera, each marker visible in frame 0 -> its true pixel."""
    views = scene.views
    labels: dict[str, dict[str, list[float]]] = {}
    for k, camera in enumerate(scene.calibration.names):
        labels[camera] = {
            scene.motion.names[m]: [float(v) for v in views.pixels[k, 0, m]]
            for m in np.flatnonzero(views.visible[k, 0])
        }
    return labels


def save_ground_truth(scene: Scene, path: Path) -> None:
    bones = scene.motion.bones
    np.savez_compressed(
        path,
        names=np.array(scene.motion.names, dtype=str),
        cameras=np.array(scene.calibration.names, dtype=str),
        xyz=scene.motion.xyz,
        pixels=scene.views.pixels,
        radius=scene.views.radius,
        drawn=scene.views.drawn,
        visible=scene.views.visible,
        hidden=scene.views.hidden,
        bones=np.zeros((0, 2), np.int64) if bones is None else bones,
        rate=np.float64(scene.motion.rate),
    )


def load_ground_truth(take: str | Path) -> GroundTruth:
    """Read ``ground_truth.npz`` from a take folder (or the file itself)."""
    path = Path(take)
    if path.is_dir():
        path = path / GROUND_TRUTH
    try:
        with np.load(path, allow_pickle=False) as data:
            return GroundTruth(
                names=[str(n) for n in data["names"]],
                cameras=[str(c) for c in data["cameras"]],
                xyz=data["xyz"],
                pixels=data["pixels"],
                radius=data["radius"],
                drawn=data["drawn"],
                visible=data["visible"],
                hidden=data["hidden"],
                bones=data["bones"],
                rate=float(data["rate"]),
            )
    except FileNotFoundError:
        raise InputError(path, "ground truth file not found") from None
    except (KeyError, ValueError, OSError) as err:
        raise InputError(path, f"not a ground truth file: {err}") from None
