"""A motion in front of a rig: what every camera sees of every marker, frame by frame."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from openmocap.calibration.camera import Calibration
from openmocap.errors import InputError
from openmocap.motion.sources import (
    Motion,
    default_motion,
    load_motion,
    resample,
    to_millimetres,
    trim_missing,
)
from openmocap.synthetic.occlusion import hidden_by_capsules, hidden_by_cylinder
from openmocap.synthetic.render import Clutter, RenderStyle, render_markers
from openmocap.synthetic.rig import make_rig
from openmocap.tracking.base import Detector
from openmocap.types import MarkerTable

CAPSULE_RADIUS = 60.0
"""Body capsule radius around each bone, mm."""
ISOLATION_PX = 2.0
"""Two marker images whose disk edges come closer than this (px) count as overlapping."""


@dataclass
class Views:
    """Every camera's view of every marker.

    Attributes
    ----------
    pixels : (C, F, M, 2) float64
        True distorted projections of the marker centres, px (NaN where missing).
    radius : (C, F, M) float64
        Marker image radius, px (NaN where missing or behind the camera).
    drawn : (C, F, M) bool
        The marker exists, is in front of the camera, is not hidden by the
        body and touches the image: it is rendered.
    visible : (C, F, M) bool
        Drawn, wholly inside the image, and isolated: no other drawn marker's
        disk (or the camera's clutter) within ``ISOLATION_PX`` of its disk.
    hidden : (C, F, M) bool
        Hidden by the body.
    """

    pixels: np.ndarray
    radius: np.ndarray
    drawn: np.ndarray
    visible: np.ndarray
    hidden: np.ndarray


def as_motion(motion: str | Path | Motion | MarkerTable | None) -> Motion:
    """A Motion from a path (``.bvh``, ``.c3d``, ``.trc``), a Motion, a MarkerTable (Z up, in
    its ``units``) or None (the packaged walk)."""
    if motion is None:
        return default_motion()
    if isinstance(motion, Motion):
        return motion
    if isinstance(motion, MarkerTable):
        return Motion(to_millimetres(motion, "motion", None), None, "MarkerTable")
    if isinstance(motion, str | Path):
        return load_motion(motion)
    raise TypeError(f"motion must be a path, Motion, MarkerTable or None, got {type(motion)}")


def prepare_motion(
    motion: str | Path | Motion | MarkerTable | None, rate: float, n_frames: int | None = None,
    speed: float = 1.0,
) -> Motion:
    """The motion played ``speed`` times as fast, resampled to ``rate`` Hz, without its nearly
    empty ends, cut to ``n_frames``."""
    source = as_motion(motion)
    if not (np.isfinite(rate) and rate > 0):
        raise InputError("rate", f"must be positive, got {rate}")
    if not (np.isfinite(speed) and speed > 0):
        raise InputError("speed", f"must be positive, got {speed}")
    if speed != 1.0:
        source = replace(source, table=replace(source.table, rate=source.rate * speed))
    if n_frames is not None and n_frames < 1:
        raise InputError("n_frames", f"must be at least 1, got {n_frames}")
    prepared = resample(trim_missing(source), rate)
    if n_frames is not None:
        prepared = prepared.frames(0, n_frames)
    return prepared


def observe(
    motion: Motion,
    calibration: Calibration,
    style: RenderStyle = RenderStyle(),  # noqa: B008 - frozen dataclass
    occlusion: bool = True,
    capsule_radius: float = CAPSULE_RADIUS,
    isolation_px: float = ISOLATION_PX,
) -> Views:
    """Project every marker into every camera and decide what is drawn and what is visible.

    ``visible`` here ignores clutter; :func:`mark_clutter` adds it.
    """
    xyz = motion.xyz
    n_frames, n_markers, _ = xyz.shape
    shape = (len(calibration), n_frames, n_markers)
    pixels = np.full(shape + (2,), np.nan)
    radius = np.full(shape, np.nan)
    drawn = np.zeros(shape, bool)
    visible = np.zeros(shape, bool)
    hidden = np.zeros(shape, bool)
    exists = np.isfinite(xyz).all(axis=-1)
    flat = np.where(exists[..., None], xyz, 0.0).reshape(-1, 3)
    for k, camera in enumerate(calibration.cameras):
        depth = camera.depth(flat).reshape(n_frames, n_markers)
        front = exists & (depth > 100.0)
        px = camera.project(flat).reshape(n_frames, n_markers, 2)
        r = style.radius_px(camera.K[0, 0], np.where(front, depth, np.nan))
        if occlusion:
            if motion.bones is not None and len(motion.bones):
                hide = hidden_by_capsules(camera.center, xyz, motion.bones, capsule_radius)
            else:
                hide = hidden_by_cylinder(camera.center, xyz)
            hidden[k] = hide & front
        w, h = camera.size
        x, y = px[..., 0], px[..., 1]
        rr = np.where(front, r, 0.0)
        touches = (x + rr > -0.5) & (x - rr < w - 0.5) & (y + rr > -0.5) & (y - rr < h - 0.5)
        drawn[k] = front & ~hidden[k] & touches
        inside = (x - rr >= 1.5) & (x + rr <= w - 2.5) & (y - rr >= 1.5) & (y + rr <= h - 2.5)
        visible[k] = drawn[k] & inside & _isolated(px, rr, drawn[k], isolation_px)
        pixels[k] = np.where(exists[..., None], px, np.nan)
        radius[k] = r
    return Views(pixels, radius, drawn, visible, hidden)


def _isolated(px: np.ndarray, radius: np.ndarray, drawn: np.ndarray, gap_px: float,
              chunk: int = 64) -> np.ndarray:
    """(F, M) bool: no other drawn disk within ``gap_px`` of each marker's disk."""
    out = np.ones(drawn.shape, bool)
    others = ~np.eye(drawn.shape[1], dtype=bool)
    for start in range(0, len(px), chunk):
        p, r, d = (v[start : start + chunk] for v in (px, radius, drawn))
        gap = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1) - r[:, :, None] - r[:, None]
        crowded = (gap < gap_px) & d[:, None, :] & others
        out[start : start + chunk] = ~crowded.any(axis=-1)
    return out


def mark_clutter(views: Views, clutter: list[Clutter], isolation_px: float = ISOLATION_PX
                 ) -> None:
    """Clear ``views.visible`` where a marker's disk comes within ``isolation_px`` of clutter."""
    for k, c in enumerate(clutter):
        reach = np.nan_to_num(views.radius[k]) + isolation_px
        views.visible[k] &= ~_touches_clutter(c, views.pixels[k], reach, views.drawn[k])


def _touches_clutter(clutter: Clutter, px: np.ndarray, reach: np.ndarray, drawn: np.ndarray
                     ) -> np.ndarray:
    """(F, M) bool: a drawn marker's disk, grown by ``reach``, meets a clutter pixel."""
    import cv2

    mask = clutter.mask.astype(np.uint8)
    if not mask.any():
        return np.zeros(drawn.shape, bool)
    dist = cv2.distanceTransform(1 - mask, cv2.DIST_L2, 5)
    h, w = mask.shape
    c = np.clip(np.round(np.nan_to_num(px[..., 0])), 0, w - 1).astype(np.int64)
    r = np.clip(np.round(np.nan_to_num(px[..., 1])), 0, h - 1).astype(np.int64)
    return drawn & (dist[r, c] <= reach + 1.0)


@dataclass
class Scene:
    """A prepared motion, the rig around it, and what each camera sees."""

    motion: Motion
    calibration: Calibration
    views: Views
    clutter: list[Clutter] | None
    style: RenderStyle
    seed: int

    @property
    def n_frames(self) -> int:
        return self.motion.n_frames

    def render(self, camera: int, frame: int, rng: np.random.Generator) -> np.ndarray:
        """(height, width) uint8 image of camera index ``camera`` at ``frame``."""
        drawn = self.views.drawn[camera, frame]
        return render_markers(
            self.calibration.cameras[camera].size,
            self.views.pixels[camera, frame, drawn],
            self.views.radius[camera, frame, drawn],
            rng,
            self.style,
            None if self.clutter is None else self.clutter[camera],
        )

    def detect(self, detector: Detector, stream: int = 1) -> list[list[np.ndarray]]:
        """Every frame of every camera rendered and detected: per camera, per frame, the
        POIs' (n, 2) px. Camera k's noise comes from ``default_rng([seed, k, stream])``."""
        pois = []
        for k in range(len(self.calibration)):
            rng = np.random.default_rng([self.seed, k, stream])
            pois.append([detector.detect(self.render(k, f, rng)).xy
                         for f in range(self.n_frames)])
        return pois


def build_scene(
    motion: str | Path | Motion | MarkerTable | None = None,
    n_cameras: int = 4,
    n_frames: int | None = None,
    rate: float = 100.0,
    seed: int = 0,
    style: RenderStyle = RenderStyle(),  # noqa: B008 - frozen dataclass
    clutter: bool = True,
    occlusion: bool = True,
    calibration: Calibration | None = None,
    speed: float = 1.0,
) -> Scene:
    """Resample the motion, place a rig around it, add clutter, and work out every view.

    ``calibration`` films the motion with this rig instead of placing one
    around it (``n_cameras`` is then ignored).
    """
    if calibration is None and (not isinstance(n_cameras, int | np.integer) or n_cameras < 1):
        raise InputError("n_cameras", f"must be a whole number of at least 1, got {n_cameras!r}")
    prepared = prepare_motion(motion, rate, n_frames, speed)
    if calibration is None:
        calibration = make_rig(int(n_cameras), prepared.xyz, seed,
                               marker_diameter=style.marker_diameter)
    views = observe(prepared, calibration, style, occlusion)
    clutters = add_clutter(views, calibration, seed, style) if clutter else None
    return Scene(prepared, calibration, views, clutters, style, seed)


def add_clutter(views: Views, calibration: Calibration, seed: int, style: RenderStyle
                ) -> list[Clutter]:
    """Each camera's clutter (reflections, hot pixels) away from where its markers pass,
    marked in ``views`` (:func:`mark_clutter`)."""
    clutters = []
    for k, camera in enumerate(calibration.cameras):
        trail = views.pixels[k][views.drawn[k]]
        clutters.append(Clutter.random(camera.size, _seed(seed, k), trail, style=style))
    mark_clutter(views, clutters)
    return clutters


def _seed(seed: int, camera: int) -> int:
    return int(np.random.SeedSequence([seed, camera]).generate_state(1)[0])
