"""Every tunable parameter, in one typed place, saved and loaded as TOML.

The defaults suit markers from about 2 px to 40 px across on a 640x480
camera. The original program's values (thesis table 5.2) are kept as the
``"thesis"`` preset; its minimum area rejects the 2-3 px markers that a V100
four or five metres away sees.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from openmocap.errors import InputError
from openmocap.toml_file import read_toml


@dataclass
class DetectionSettings:
    """Threshold -> connected components -> area filter -> centroid."""

    threshold: int = 80
    """Intensity (0-255) a pixel must exceed to belong to a blob."""
    min_area_pct: float = 0.0006
    """Smallest blob, percent of the image area (0.0006 % = 2 px at 640x480)."""
    max_area_pct: float = 0.5
    """Largest blob, percent of the image area (0.5 % = 1536 px at 640x480)."""
    centroid: str = "weighted"
    """``"weighted"`` (intensity above threshold, sub-pixel) or ``"binary"`` (the original's)."""

    def area_limits(self, width: int, height: int) -> tuple[float, float]:
        """(min, max) blob area in pixels for an image of this size."""
        total = width * height
        return self.min_area_pct / 100.0 * total, self.max_area_pct / 100.0 * total


@dataclass
class TrackingSettings:
    """The per-camera alpha-beta tracker (thesis section 3.6)."""

    alpha: float = 1.0
    beta: float = 0.8
    gate_pct: float = 1.5
    """Search radius around each prediction, percent of the image diagonal. The
    original used 5 % (the "thesis" preset); with 3D feedback re-finding lost
    labels the gate need only cover a frame's motion, and a wide one lets a
    label whose marker is hidden jump to a neighbour."""
    feedback: bool = True
    """Let each frame's 3D result put back labels a camera lost or swapped. Off,
    each camera's tracker runs alone in its camera's thread, as the original's did."""
    feedback_px: float = 2.0
    """How near a marker's projection a POI must be for feedback to give it the label."""
    merge_ratio: float = 1.8
    """With feedback, a label's POI this many times its usual area is two markers
    merged into one blob: followed, but not used for reconstruction."""

    def gate_px(self, width: int, height: int) -> float:
        return self.gate_pct / 100.0 * float(width * width + height * height) ** 0.5


RECONSTRUCTION_MODES = ("tracks", "labelled")


@dataclass
class ReconstructionSettings:
    mode: str = "tracks"
    """``"tracks"``: cross-camera correspondence of every camera's POIs and 3D tracking
    (no 2D tracker; labels, if any, name the 3D tracks). ``"labelled"``: the original's
    way, each camera's 2D tracker follows the labelled POIs and those are triangulated."""
    min_cameras: int = 2
    max_residual_px: float = 2.0
    """A marker whose RMS reprojection error exceeds this is dropped for that frame (in
    ``"tracks"`` mode: a camera farther than this from the marker's projection is not used)."""
    epipolar_px: float = 1.5
    """``"tracks"`` mode: two POIs may be one marker when each lies this near the other's
    epipolar line."""
    two_camera_px: float = 0.3
    """``"tracks"`` mode: a marker seen by two cameras only is kept when its RMS reprojection
    error is at most this (chance two-camera matches, the ghosts, fit worse than true ones;
    raise it to about twice the calibration's RMS error on a real rig)."""


@dataclass
class TracksSettings:
    """The 3D tracker of ``reconstruction.mode = "tracks"``; lengths in mm."""

    gate_mm: float = 40.0
    """How far from its prediction a marker measured in the last frame may be."""
    coast_gate_mm_s: float = 300.0
    """How fast the gate of a coasting track widens, mm per second coasted."""
    max_gate_mm: float = 120.0
    coast_s: float = 0.5
    """A track missed for longer than this dies (its name can come back, see ``max_speed_mm_s``)."""
    hold_s: float = 0.1
    """A coasting track without rigid partners keeps its velocity this long, then holds."""
    beta: float = 0.8
    """Velocity gain of the alpha-beta filter (alpha is 1: the position is the measurement)."""
    birth_evidence: int = 3
    """A new track is confirmed once the cameras of its points, less one each frame (at most
    3 a frame), add up to this, and not before its third frame (``tracks3d.BIRTH_FRAMES``):
    a 2-frame glimpse never becomes a marker."""
    rigid_mm: float = 3.0
    """Two tracks whose distance varies less than this (standard deviation) are rigid partners."""
    rigid_frames: int = 25
    """Frames two tracks must be seen together before they count as rigid."""
    rigid_window_s: float = 2.0
    """The distances that make two tracks rigid partners are those of the last one to two
    windows of this length (at least ``rigid_frames``), windows counted from the take's frame
    0: the tracker forgets older ones, so a time chunk tracked from ``2 * rigid_window_s``
    earlier (``openmocap batch --chunks``) finds the same partners as the whole take's
    tracker. At least ``coast_s``, so that a track that dies keeps its partners for taking
    its name back."""
    rigid_tolerance_mm: float = 3.0
    """A point is not a track's when its distances to the track's rigid partners are off by
    more than three of their spreads plus this."""
    max_speed_mm_s: float = 5000.0
    """How fast a marker may have moved while it was lost (for taking its name back)."""
    reid_frames: int = 3
    """A new track takes a lost track's name once it has fitted the lost one's rigid partners
    this many frames in a row."""
    forget_s: float = 30.0
    """How long a lost track's name waits to be taken back."""
    merge_ratio: float = 1.8
    """A blob this many times a track's usual area in that camera is two markers merged:
    not used for that track."""

    def checks(self) -> list[tuple[bool, str]]:
        positive = ("gate_mm", "coast_gate_mm_s", "max_gate_mm", "coast_s", "rigid_mm",
                    "max_speed_mm_s", "merge_ratio", "rigid_tolerance_mm")
        out = [(getattr(self, k) > 0, f"tracks.{k} must be positive, got {getattr(self, k)}")
               for k in positive]
        out += [
            (self.hold_s >= 0 and self.forget_s >= 0,
             "tracks.hold_s and tracks.forget_s must not be negative"),
            (0 <= self.beta <= 2, f"tracks.beta must lie in [0, 2], got {self.beta}"),
            (self.birth_evidence >= 1,
             f"tracks.birth_evidence must be at least 1, got {self.birth_evidence}"),
            (self.reid_frames >= 1,
             f"tracks.reid_frames must be at least 1, got {self.reid_frames}"),
            (self.rigid_frames >= 2,
             f"tracks.rigid_frames must be at least 2, got {self.rigid_frames}"),
            (self.rigid_window_s >= self.coast_s,
             f"tracks.rigid_window_s ({self.rigid_window_s}) must be at least tracks.coast_s "
             f"({self.coast_s})"),
        ]
        return out


@dataclass
class PluginSettings:
    """Which implementation of each stage to use: a built-in name, an entry
    point name of the ``openmocap.<kind>s`` group, or ``module:Class``."""

    detector: str = "threshold"
    tracker: str = "alpha-beta"
    reconstructor: str = "auto"
    """``"auto"``: ``"tracks"`` in the tracks mode, ``"svd"`` in the labelled mode."""
    writer: str = "trc"


@dataclass
class Settings:
    detection: DetectionSettings = field(default_factory=DetectionSettings)
    tracking: TrackingSettings = field(default_factory=TrackingSettings)
    reconstruction: ReconstructionSettings = field(default_factory=ReconstructionSettings)
    tracks: TracksSettings = field(default_factory=TracksSettings)
    plugins: PluginSettings = field(default_factory=PluginSettings)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def save(self, path: str | Path) -> None:
        Path(path).write_bytes(tomli_w.dumps(self.to_dict()).encode())

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "settings") -> Settings:
        settings = cls()
        settings.update(data, where)
        return settings

    @classmethod
    def load(cls, path: str | Path) -> Settings:
        return cls.from_dict(read_toml(path, "settings file"), str(path))

    def update(self, data: dict[str, Any], where: str = "settings") -> None:
        """Overwrite fields from a nested dict, checking names and types."""
        sections = [f.name for f in dataclasses.fields(self)]
        for section_name, values in data.items():
            if section_name not in sections or not isinstance(values, dict):
                known = ", ".join(sections)
                raise InputError(where, f"unknown section [{section_name}] (known: {known})")
            section = getattr(self, section_name)
            types = {f.name: f.type for f in dataclasses.fields(section)}
            for key, value in values.items():
                if key not in types:
                    raise InputError(
                        where, f"unknown setting {section_name}.{key} (known: {', '.join(types)})"
                    )
                current = getattr(section, key)
                if isinstance(current, bool) or not isinstance(current, int | float | str):
                    ok = isinstance(value, type(current))
                elif isinstance(current, float):
                    ok = isinstance(value, int | float) and not isinstance(value, bool)
                    try:
                        value = float(value) if ok else value
                    except OverflowError:  # an int beyond any float
                        ok = False
                    if ok and not math.isfinite(value):
                        raise InputError(where, f"{section_name}.{key} must be finite, "
                                         f"got {value}")
                else:
                    ok = isinstance(value, type(current)) and not isinstance(value, bool)
                if not ok:
                    raise InputError(
                        where,
                        f"{section_name}.{key} must be {type(current).__name__}, got {value!r}",
                    )
                setattr(section, key, value)
        self.validate(where)

    def validate(self, where: str = "settings") -> None:
        d, t, r = self.detection, self.tracking, self.reconstruction
        checks = [
            (0 <= d.threshold <= 255, f"detection.threshold must be 0-255, got {d.threshold}"),
            (0 <= d.min_area_pct < d.max_area_pct <= 100,
             "detection area limits must satisfy 0 <= min_area_pct < max_area_pct <= 100, "
             f"got {d.min_area_pct} and {d.max_area_pct}"),
            (d.centroid in ("weighted", "binary"),
             f"detection.centroid must be 'weighted' or 'binary', got {d.centroid!r}"),
            (0 < t.alpha <= 2 and 0 <= t.beta <= 2,
             f"tracking.alpha and beta must lie in (0, 2], got {t.alpha} and {t.beta}"),
            (t.gate_pct > 0, f"tracking.gate_pct must be positive, got {t.gate_pct}"),
            (t.feedback_px > 0, f"tracking.feedback_px must be positive, got {t.feedback_px}"),
            (t.merge_ratio > 1, f"tracking.merge_ratio must exceed 1, got {t.merge_ratio}"),
            (r.min_cameras >= 2, f"reconstruction.min_cameras must be >= 2, got {r.min_cameras}"),
            (r.max_residual_px > 0,
             f"reconstruction.max_residual_px must be positive, got {r.max_residual_px}"),
            (r.mode in RECONSTRUCTION_MODES,
             f"reconstruction.mode must be one of {', '.join(RECONSTRUCTION_MODES)}, "
             f"got {r.mode!r}"),
            (r.two_camera_px > 0,
             f"reconstruction.two_camera_px must be positive, got {r.two_camera_px}"),
            (r.epipolar_px > 0,
             f"reconstruction.epipolar_px must be positive, got {r.epipolar_px}"),
            *self.tracks.checks(),
        ]
        for ok, message in checks:
            if not ok:
                raise InputError(where, message)


PRESETS: dict[str, dict[str, Any]] = {
    # Thesis table 5.2 and section 5.3.2: threshold 230, areas 0.005-0.4 %, alpha 1.0, beta 0.8;
    # the gate of its figure 4.8, and each camera tracked alone.
    "thesis": {
        "detection": {"threshold": 230, "min_area_pct": 0.005, "max_area_pct": 0.4,
                      "centroid": "binary"},
        "tracking": {"alpha": 1.0, "beta": 0.8, "gate_pct": 5.0, "feedback": False},
        "reconstruction": {"mode": "labelled"},
    },
}


def preset(name: str) -> Settings:
    """Settings of a named preset (``"default"`` or one of :data:`PRESETS`)."""
    if name == "default":
        return Settings()
    if name not in PRESETS:
        known = ", ".join(["default", *PRESETS])
        raise InputError("--preset", f"unknown preset {name!r} (known: {known})")
    return Settings.from_dict(PRESETS[name], f"preset {name}")
