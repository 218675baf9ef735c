"""Calibration takes on the synthetic rig: a wand waved through the volume, an L-frame on the floor.

Both are SPEC section 1 takes like any rendered take (``calibration.toml``
holds the rig's true calibration, ``ground_truth.npz`` the true marker
positions), filmed by a rig that is given, so that a wand take, an L-frame
take and a walking take can share one rig: the one
:func:`walking_rig` returns, which is the rig ``render_take(n_cameras=N,
seed=S)`` places around the packaged walk.

The objects are those of SPEC section 6:

- the wand: three collinear markers at 0, 180 and 500 mm along a stick
  (:data:`WAND_MARKERS`);
- the L-frame: three markers lying on the floor, the corner at the world
  origin, one 400 mm along +X, one 200 mm along +Y, their centres one marker
  radius above the floor (z = 7 mm for 14 mm markers).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from openmocap.calibration.camera import Calibration
from openmocap.motion.sources import Motion
from openmocap.synthetic.render import RenderStyle
from openmocap.synthetic.scene import Scene, build_scene, prepare_motion
from openmocap.synthetic.take import render_take
from openmocap.types import MarkerTable

WAND_MARKERS = ("Wand0", "Wand180", "Wand500")
"""Marker names of the wand, from the end nearer the middle marker."""
WAND_OFFSETS = (0.0, 180.0, 500.0)
"""Positions of the wand's markers along the stick, mm."""
LFRAME_MARKERS = ("FloorOrigin", "FloorX", "FloorY")
"""Marker names of the L-frame: the corner, the +X marker, the +Y marker."""

WALK_VOLUME = (np.array([-780.0, -1720.0, 120.0]), np.array([1130.0, 2130.0, 1900.0]))
"""Where the wand's centre is waved by default, mm: the packaged walk's floor area grown by
300 mm each way, from just above the floor to above head height (the volume the walking rig
films, and a little beyond, so that the wand reaches the image edges)."""


def walking_rig(n_cameras: int = 6, seed: int = 0) -> Calibration:
    """The rig ``render_take(out, n_cameras=n_cameras, seed=seed)`` films the packaged walk with."""
    from openmocap.synthetic.rig import make_rig

    walk = prepare_motion(None, 100.0)
    return make_rig(n_cameras, walk.xyz, seed, marker_diameter=RenderStyle().marker_diameter)


def wand_motion(
    duration: float = 20.0,
    rate: float = 100.0,
    *,
    volume: tuple[np.ndarray, np.ndarray] = WALK_VOLUME,
    offsets: tuple[float, float, float] = WAND_OFFSETS,
    seed: int = 0,
) -> Motion:
    """A wand waved by hand through ``volume`` for ``duration`` seconds.

    The wand's centre (midway between its end markers) follows a Lissajous
    path with incommensurate periods of 6 to 15 s per axis, plus a small
    faster wobble, so that it sweeps the whole box ``volume = (low, high)``
    (mm, each (3,)) and lingers near its faces, where the image edges are.
    The stick turns about the vertical once every 3 to 5 s while tilting up
    to 65 degrees up and down, so it is seen at every angle; the ends move at
    about 0.5 to 1.5 m/s.

    Returns
    -------
    Motion
        Markers :data:`WAND_MARKERS` at ``offsets`` (mm) along the stick,
        ``(F, 3, 3)`` mm, F = round(duration * rate); no bones.
    """
    rng = np.random.default_rng(seed)
    n = int(round(duration * rate))
    t = np.arange(n) / rate
    low, high = (np.asarray(v, dtype=np.float64) for v in volume)
    mid, half = (low + high) / 2, (high - low) / 2
    periods = rng.uniform(6.0, 15.0, 3)
    phase = rng.uniform(0, 2 * np.pi, (3, 2))
    wobble = 0.06 * np.sin(2 * np.pi * rng.uniform(0.6, 1.0, 3) * t[:, None] + phase[:, 1])
    sweep = np.sin(2 * np.pi * t[:, None] / periods + phase[:, 0])
    centre = mid + half * np.clip(0.94 * sweep + wobble, -1.0, 1.0)

    turn = 2 * np.pi / rng.uniform(3.0, 5.0) * t + rng.uniform(0, 2 * np.pi)
    turn += 0.4 * np.sin(2 * np.pi * 0.37 * t + rng.uniform(0, 2 * np.pi))
    tilt = np.radians(65.0) * np.sin(2 * np.pi * t / rng.uniform(4.0, 7.0) + rng.uniform(0, 6.3))
    direction = np.column_stack(
        [np.cos(tilt) * np.cos(turn), np.cos(tilt) * np.sin(turn), np.sin(tilt)]
    )
    offsets_arr = np.asarray(offsets, dtype=np.float64)
    start = centre - 0.5 * (offsets_arr[0] + offsets_arr[-1]) * direction
    xyz = start[:, None, :] + offsets_arr[None, :, None] * direction[:, None, :]
    return Motion(MarkerTable(list(WAND_MARKERS), xyz, float(rate)), None, "synthetic wand")


def lframe_motion(
    n_frames: int = 20,
    rate: float = 100.0,
    *,
    long_arm: float = 400.0,
    short_arm: float = 200.0,
    marker_diameter: float = 14.0,
) -> Motion:
    """An L-frame lying still on the floor: corner at the origin, arms along +X and +Y.

    Returns
    -------
    Motion
        Markers :data:`LFRAME_MARKERS` at ``(0, 0, r)``, ``(long_arm, 0, r)``
        and ``(0, short_arm, r)`` mm with r the marker radius, for every frame.
    """
    r = marker_diameter / 2.0
    points = np.array([[0.0, 0.0, r], [long_arm, 0.0, r], [0.0, short_arm, r]])
    xyz = np.repeat(points[None], n_frames, axis=0)
    return Motion(MarkerTable(list(LFRAME_MARKERS), xyz, float(rate)), None, "synthetic L-frame")


def wand_scene(
    calibration: Calibration,
    duration: float = 20.0,
    rate: float = 100.0,
    *,
    seed: int = 0,
    volume: tuple[np.ndarray, np.ndarray] = WALK_VOLUME,
    style: RenderStyle = RenderStyle(),  # noqa: B008 - frozen dataclass
    clutter: bool = True,
) -> Scene:
    """The wand of :func:`wand_motion` filmed by ``calibration`` (render it in memory)."""
    motion = wand_motion(duration, rate, volume=volume, seed=seed)
    return build_scene(motion, len(calibration), None, rate, seed, style, clutter, False,
                       calibration)


def lframe_scene(
    calibration: Calibration,
    n_frames: int = 20,
    rate: float = 100.0,
    *,
    seed: int = 0,
    style: RenderStyle = RenderStyle(),  # noqa: B008 - frozen dataclass
    clutter: bool = True,
    motion: Motion | None = None,
) -> Scene:
    """The L-frame of :func:`lframe_motion` (or another static ``motion``) filmed by
    ``calibration``."""
    motion = motion or lframe_motion(n_frames, rate, marker_diameter=style.marker_diameter)
    return build_scene(motion, len(calibration), None, rate, seed, style, clutter, False,
                       calibration)


def render_wand_take(
    out_dir: str | Path,
    calibration: Calibration,
    duration: float = 20.0,
    rate: float = 100.0,
    *,
    seed: int = 0,
    volume: tuple[np.ndarray, np.ndarray] = WALK_VOLUME,
    offsets: tuple[float, float, float] = WAND_OFFSETS,
    clutter: bool = True,
    progress: Callable[[int, int], None] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a wand take (SPEC section 1) filmed by ``calibration``; see :func:`wand_motion`.

    ``offsets`` other than 0, 180, 500 make a wrong wand, for testing.
    """
    motion = wand_motion(duration, rate, volume=volume, offsets=offsets, seed=seed)
    return render_take(out_dir, motion, rate=rate, seed=seed, clutter=clutter, occlusion=False,
                       progress=progress, overwrite=overwrite, calibration=calibration)


def render_lframe_take(
    out_dir: str | Path,
    calibration: Calibration,
    n_frames: int = 20,
    rate: float = 100.0,
    *,
    seed: int = 0,
    long_arm: float = 400.0,
    short_arm: float = 200.0,
    clutter: bool = True,
    overwrite: bool = False,
) -> Path:
    """Write an L-frame take filmed by ``calibration``; see :func:`lframe_motion`.

    Other arm lengths make a frame that is not the SPEC's L, for testing.
    """
    motion = lframe_motion(n_frames, rate, long_arm=long_arm, short_arm=short_arm)
    return render_take(out_dir, motion, rate=rate, seed=seed, clutter=clutter, occlusion=False,
                       overwrite=overwrite, calibration=calibration)
