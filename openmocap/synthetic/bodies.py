"""Synthetic rigid bodies: similar 4-marker bodies (drones, tools) flying through a volume.

:func:`body_flight` makes the motion (a :class:`~openmocap.motion.sources.Motion` of every
body's markers), the bodies' definitions and their true poses; :func:`render_body_take`
films it with a synthetic rig as a SPEC section 1 take, with the truth beside it
(``ground_truth.npz`` as for any take, plus ``ground_truth_bodies.npz`` and the true
``true_bodies.toml``). Seeded and deterministic.
"""

from __future__ import annotations

import itertools
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from openmocap.bodies.model import RigidBody, write_bodies
from openmocap.errors import InputError
from openmocap.motion.sources import Motion
from openmocap.types import MarkerTable

VOLUME_MM = (3000.0, 3000.0, 2000.0)
"""The flight volume, mm: x and y centred on 0, z from the floor (0) up."""
BODY_GROUND_TRUTH = "ground_truth_bodies.npz"
TRUE_BODIES = "true_bodies.toml"
DISC_RADIUS_MM = 40.0
"""Each body's opaque plate (a drone's frame): a disc at the body's origin, in its x-y plane."""
MARKER_DIAMETER_MM = 9.5
"""Small markers: 2-4 px across at the rig's distances."""


class BodyFlight(NamedTuple):
    """What :func:`body_flight` returns.

    motion : Motion, (F, 4 B, 3) mm, Z up, markers named as in ``bodies`` (body after body).
    bodies : the B true definitions (``drone1``..., ids 1...), layouts in mm about the origin.
    position : (F, B, 3) the body origin (= the pivot) in the world, mm.
    quaternion : (F, B, 4) rotation body -> world, x y z w.
    """

    motion: Motion
    bodies: list[RigidBody]
    position: np.ndarray
    quaternion: np.ndarray


def similar_layouts(n_bodies: int, rng: np.random.Generator, across: tuple[float, float] = (
        100.0, 130.0), differ: tuple[float, float] = (10.0, 20.0)) -> list[np.ndarray]:
    """``n_bodies`` (4, 3) layouts, mm, centred on 0: each ``across`` wide (largest
    distance), asymmetric (its own 6 distances at least 8 mm apart), and any two differing
    by ``differ`` mm in their most different distance (under the best marker matching)."""
    base = _layout(rng, across, None, (0.0, 0.0))
    layouts = [base]
    tries = 0
    while len(layouts) < n_bodies:
        tries += 1
        if tries > 20000:
            raise RuntimeError("could not draw similar layouts")
        candidate = _layout(rng, across, base, differ)
        if candidate is None:
            continue
        gaps = [_signature_gap(candidate, other) for other in layouts]
        if all(differ[0] <= g <= differ[1] + 5.0 for g in gaps):
            layouts.append(candidate)
    return layouts


def _layout(rng: np.random.Generator, across: tuple[float, float], base: np.ndarray | None,
            differ: tuple[float, float]) -> np.ndarray | None:
    for _ in range(1000):
        if base is None:
            angles = np.sort(rng.uniform(0, 2 * np.pi, 4))
            radius = rng.uniform(35.0, 70.0, 4)
            height = rng.uniform(-5.0, 35.0, 4)
            pts = np.stack([radius * np.cos(angles), radius * np.sin(angles), height], axis=1)
        else:
            pts = base.copy()
            moved = rng.choice(4, size=rng.integers(1, 3), replace=False)
            step = rng.normal(size=(len(moved), 3))
            step[:, 2] *= 0.3
            step /= np.linalg.norm(step, axis=1, keepdims=True)
            pts[moved] += step * rng.uniform(differ[0], differ[1], (len(moved), 1))
        pts -= pts.mean(axis=0)
        d = _distances(pts)
        if not across[0] <= d.max() <= across[1]:
            continue
        if np.diff(np.sort(d)).min() < 8.0 or d.min() < 40.0:
            continue
        return pts
    return None


def _distances(pts: np.ndarray) -> np.ndarray:
    i, j = np.triu_indices(len(pts), 1)
    return np.linalg.norm(pts[i] - pts[j], axis=1)


def _signature_gap(a: np.ndarray, b: np.ndarray) -> float:
    """The largest distance difference (mm) between two layouts under the marker matching
    that makes it smallest."""
    da = _distances(a)
    return min(float(np.abs(da - _distances(b[list(p)])).max())
               for p in itertools.permutations(range(len(b))))


def body_flight(n_bodies: int = 3, n_frames: int = 1000, rate: float = 100.0, seed: int = 0,
                speed: float = 1.0, max_turn_deg: float = 300.0, max_tilt_deg: float = 25.0,
                min_gap_mm: float = 300.0) -> BodyFlight:
    """``n_bodies`` similar 4-marker bodies flying smooth random paths through
    :data:`VOLUME_MM` (3 x 3 x 2 m).

    Parameters
    ----------
    n_bodies : how many bodies (named ``drone1``..., ids 1...).
    n_frames, rate : length of the motion, frames at Hz.
    seed : everything random comes from it.
    speed : 2 flies the same kind of paths twice as fast (waypoints half as far apart in time).
    max_turn_deg : the largest turn about the vertical axis between two waypoints (1.2 s
        apart at speed 1), degrees.
    max_tilt_deg : the largest roll and pitch, degrees.
    min_gap_mm : bodies' origins stay this far apart.

    Returns
    -------
    BodyFlight (motion, bodies, position, quaternion).
    """
    if n_bodies < 1 or n_frames < 2 or not rate > 0 or not speed > 0:
        raise InputError("body_flight", "needs n_bodies >= 1, n_frames >= 2, rate > 0, "
                         "speed > 0")
    rng = np.random.default_rng([seed, 18])
    layouts = similar_layouts(n_bodies, rng)
    bodies = [RigidBody(f"drone{b + 1}", b + 1, layouts[b],
                        tuple(f"drone{b + 1}_{k + 1}" for k in range(4)), np.zeros(3))
              for b in range(n_bodies)]
    t = np.arange(n_frames) / rate
    step = 1.2 / speed
    knots = np.arange(-step, t[-1] + 2 * step, step)
    low = np.array([-VOLUME_MM[0] / 2, -VOLUME_MM[1] / 2, 0.0]) + 250.0
    high = np.array([VOLUME_MM[0] / 2, VOLUME_MM[1] / 2, VOLUME_MM[2]]) - 250.0
    position = np.zeros((n_frames, n_bodies, 3))
    for _ in range(500):
        for b in range(n_bodies):
            way = rng.uniform(low, high, (len(knots), 3))
            # Neighbouring waypoints not too far apart: about 1 m/s at speed 1.
            for k in range(1, len(way)):
                jump = way[k] - way[k - 1]
                norm = np.linalg.norm(jump)
                if norm > 1300.0:
                    way[k] = way[k - 1] + jump * 1300.0 / norm
            position[:, b] = np.clip(CubicSpline(knots, way)(t), low - 150, high + 150)
        gaps = [np.linalg.norm(position[:, a] - position[:, b], axis=1).min()
                for a, b in itertools.combinations(range(n_bodies), 2)]
        if not gaps or min(gaps) >= min_gap_mm:
            break
    else:
        raise RuntimeError("could not keep the bodies apart")
    quaternion = np.zeros((n_frames, n_bodies, 4))
    xyz = np.zeros((n_frames, 4 * n_bodies, 3))
    for b in range(n_bodies):
        yaw = np.cumsum(rng.uniform(-max_turn_deg, max_turn_deg, len(knots)))
        tilt = rng.uniform(-max_tilt_deg, max_tilt_deg, (len(knots), 2))
        angles = np.stack([CubicSpline(knots, yaw)(t), CubicSpline(knots, tilt[:, 0])(t),
                           CubicSpline(knots, tilt[:, 1])(t)], axis=1)
        rot = Rotation.from_euler("ZYX", angles, degrees=True)
        quaternion[:, b] = rot.as_quat()
        xyz[:, 4 * b:4 * b + 4] = (np.einsum("fij,mj->fmi", rot.as_matrix(), layouts[b])
                                   + position[:, b, None])
    names = [m for body in bodies for m in body.markers]
    motion = Motion(MarkerTable(names, xyz, float(rate), "mm"), None,
                    f"{n_bodies} synthetic bodies, seed {seed}")
    return BodyFlight(motion, bodies, position, quaternion)


def hidden_by_plates(camera_center: np.ndarray, flight: BodyFlight) -> np.ndarray:
    """(F, M) bool: markers whose line of sight to the camera crosses a body's plate
    (a disc of :data:`DISC_RADIUS_MM` at the body origin, in its x-y plane), its own or
    another's."""
    c = np.asarray(camera_center, np.float64)
    xyz = flight.motion.xyz
    hidden = np.zeros(xyz.shape[:2], bool)
    for b in range(len(flight.bodies)):
        normal = Rotation.from_quat(flight.quaternion[:, b]).as_matrix()[:, :, 2]  # (F, 3)
        centre = flight.position[:, b]
        ray = xyz - c  # (F, M, 3), camera -> marker
        denom = np.einsum("fmi,fi->fm", ray, normal)
        s = np.einsum("fi,fi->f", centre - c, normal)[:, None] / np.where(
            np.abs(denom) > 1e-9, denom, np.nan)
        hit = c + s[..., None] * ray
        inside = np.linalg.norm(hit - centre[:, None], axis=-1) < DISC_RADIUS_MM
        # The plate must lie strictly between the camera and the marker (5 mm clear of it).
        length = np.linalg.norm(ray, axis=-1)
        before = (s > 0) & (s * length < length - 5.0)
        hidden |= inside & before
    return hidden


def render_body_take(
    out_dir: str | Path,
    n_bodies: int = 3,
    n_frames: int = 1000,
    n_cameras: int = 6,
    rate: float = 100.0,
    seed: int = 0,
    speed: float = 1.0,
    clutter: bool = True,
    occlusion: bool = True,
    progress: Callable[[int, int], None] | None = None,
    overwrite: bool = False,
    marker_diameter: float = MARKER_DIAMETER_MM,
) -> tuple[Path, BodyFlight]:
    """Film :func:`body_flight` with ``n_cameras`` (a ring around the volume), markers of
    ``marker_diameter`` mm (the default: 2-4 px across), the plates hiding markers
    (``occlusion``).

    Writes the take (no ``labels.toml``: bodies are found unlabelled), its
    ``ground_truth.npz``, ``ground_truth_bodies.npz`` (``names``, ``ids``, ``layouts``
    (B, 4, 3) mm, ``position`` (F, B, 3) mm, ``quaternion`` (F, B, 4) xyzw, ``rate``) and
    ``true_bodies.toml``. Returns the take's path and the flight.
    """
    from dataclasses import replace

    from openmocap.synthetic.render import RenderStyle
    from openmocap.synthetic.rig import make_rig
    from openmocap.synthetic.scene import Scene, add_clutter, observe
    from openmocap.synthetic.take import _move_into_place, write_scene

    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise InputError(out_dir, "already exists and is not empty")
    if n_cameras < 2:
        raise InputError("n_cameras", f"must be at least 2, got {n_cameras}")
    flight = body_flight(n_bodies, n_frames, rate, seed, speed)
    if not (np.isfinite(marker_diameter) and marker_diameter > 0):
        raise InputError("marker_diameter", f"must be positive, got {marker_diameter}")
    style = replace(RenderStyle(), marker_diameter=float(marker_diameter))
    # The rig sees the whole volume, not only where this take's bodies went.
    corners = np.array(list(itertools.product(*[(0.0, 1.0)] * 3)))
    box = (corners - [0.5, 0.5, 0.0]) * VOLUME_MM
    calibration = make_rig(int(n_cameras), box[None], seed, marker_diameter=style.marker_diameter)
    views = observe(flight.motion, calibration, style, occlusion=False)
    if occlusion:
        for k, camera in enumerate(calibration.cameras):
            hide = hidden_by_plates(camera.center, flight)
            views.hidden[k] = hide & views.drawn[k]
            views.drawn[k] &= ~hide
            views.visible[k] &= ~hide
    clutters = add_clutter(views, calibration, seed, style) if clutter else None
    scene = Scene(flight.motion, calibration, views, clutters, style, seed)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".partial", dir=out_dir.parent))
    try:
        write_scene(scene, tmp, progress)
        (tmp / "labels.toml").unlink(missing_ok=True)
        np.savez_compressed(
            tmp / BODY_GROUND_TRUTH, names=np.array([b.name for b in flight.bodies], dtype=str),
            ids=np.array([b.id for b in flight.bodies], np.int64),
            layouts=np.stack([b.layout for b in flight.bodies]), position=flight.position,
            quaternion=flight.quaternion, rate=np.float64(rate))
        write_bodies(tmp / TRUE_BODIES, flight.bodies)
        _move_into_place(tmp, out_dir, overwrite)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir, flight


def load_body_truth(take: str | Path) -> dict[str, np.ndarray]:
    """``ground_truth_bodies.npz`` of a take rendered by :func:`render_body_take`."""
    path = Path(take)
    if path.is_dir():
        path = path / BODY_GROUND_TRUTH
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (FileNotFoundError, ValueError, OSError) as err:
        raise InputError(path, f"not a body ground truth file: {err}") from None
