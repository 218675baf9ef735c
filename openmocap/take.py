"""A take folder (SPEC section 1): which cameras, which files, what rate."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import cv2

from openmocap.errors import InputError
from openmocap.toml_file import read_toml

if TYPE_CHECKING:
    from openmocap.cameras.sparse import SparseReader

DEFAULT_RATE = 100.0
VIDEO_SUFFIXES = (".avi", ".mkv", ".mp4", ".mov")
SPARSE_SUFFIX = ".runs"
"""A camera stored as sparse frames (``camN.runs``, SPARSE-FRAMES.md)."""
FRAME_GLOB = "frame_*.png"
FRAME_NAME = re.compile(r"frame_(\d+)\.png")


@dataclass
class Take:
    """A take on disk.

    ``sources[name]`` is the camera's PNG folder, video file or sparse frame file
    (``camN.runs``); ``n_frames`` is
    the shortest camera's length (the take ends there). ``warnings`` are what a
    reader should tell the user (frames missing, cameras of uneven length).
    """

    path: Path
    rate: float
    cameras: list[str]
    sources: dict[str, Path]
    n_frames: int
    warnings: list[str] = field(default_factory=list)
    _frames: dict[str, list[Path | None]] = field(default_factory=dict, repr=False)

    @property
    def calibration_path(self) -> Path:
        return self.path / "calibration.toml"

    @property
    def labels_path(self) -> Path:
        return self.path / "labels.toml"

    def frame_files(self, camera: str) -> list[Path | None]:
        """The PNG files of a camera stored as a folder: item i is frame i's, by the number in
        its name (SPEC section 1), None where that camera did not deliver frame i."""
        if camera not in self._frames:
            self._frames[camera] = _numbered(self.sources[camera])
        return self._frames[camera]

    def is_sparse(self, camera: str) -> bool:
        """The camera is stored as sparse frames."""
        return self.sources[camera].suffix == SPARSE_SUFFIX

    def sparse_reader(self, camera: str) -> SparseReader:
        """A reader of a sparse camera's file (the caller closes it)."""
        from openmocap.cameras.sparse import SparseReader

        return SparseReader(self.sources[camera])


def open_take(path: str | Path, rate: float | None = None) -> Take:
    """Read a take's layout; raises :class:`InputError` when it is missing or empty."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "take folder not found")
    if not path.is_dir():
        raise InputError(path, "a take is a folder (SPEC section 1), this is a file")
    take_rate, names = DEFAULT_RATE, None
    manifest = path / "take.toml"
    if manifest.exists():
        data = read_toml(manifest, "take.toml")
        take_rate = data.get("rate", DEFAULT_RATE)
        names = data.get("cameras")
        if (not isinstance(take_rate, int | float) or isinstance(take_rate, bool)
                or not math.isfinite(take_rate) or take_rate <= 0):
            raise InputError(manifest, f"rate must be a positive number, got {take_rate!r}")
        if names is not None and (
            not isinstance(names, list) or not all(isinstance(n, str) for n in names)
        ):
            raise InputError(manifest, "cameras must be a list of names")
        if names is not None and len(set(names)) < len(names):
            twice = next(n for n in names if names.count(n) > 1)
            raise InputError(manifest, f"camera {twice!r} is listed twice")
    if rate is not None:
        if not math.isfinite(rate) or rate <= 0:
            raise InputError("--rate", f"must be positive, got {rate}")
        take_rate = rate
    found = _discover(path)
    if names is None:
        names = sorted(found, key=_natural_key)
    if not names:
        raise InputError(path, "take has no cameras (no camN/ folders or camN.* videos)")
    sources = {}
    for name in names:
        if name not in found:
            raise InputError(path, f"camera {name!r} listed in take.toml has no folder or video")
        sources[name] = found[name]
    take = Take(path, float(take_rate), list(names), sources, 0)
    lengths = {name: _count_frames(take, name) for name in names}
    take.n_frames = min(lengths.values())
    if take.n_frames == 0:
        empty = [n for n in names if lengths[n] == 0]
        raise InputError(path, f"take has no frames (camera {empty[0]!r} is empty)")
    take.warnings = _warnings(take, lengths)
    return take


def _numbered(folder: Path) -> list[Path | None]:
    files = {}
    for file in folder.glob(FRAME_GLOB):
        match = FRAME_NAME.fullmatch(file.name)
        if match is None:
            raise InputError(file, "a frame file is named frame_NNNNNN.png (its frame number)")
        number = int(match.group(1))
        if number in files:
            raise InputError(file, f"frame {number} again (also {files[number].name})")
        files[number] = file
    frames: list[Path | None] = [None] * (max(files) + 1 if files else 0)
    for number, file in files.items():
        frames[number] = file
    return frames


def _warnings(take: Take, lengths: dict[str, int]) -> list[str]:
    """One line for the frames missing inside the take, one for uneven camera lengths."""
    warnings = []
    missing = []
    for name in take.cameras:
        if take.sources[name].is_dir():
            gaps = [i for i, f in enumerate(take.frame_files(name)[: take.n_frames]) if f is None]
            count = len(gaps)
        elif take.is_sparse(name):
            reader = take.sparse_reader(name)
            try:
                gaps = [i for i in reader.missing_frames(6) if i < take.n_frames]
                count = reader.missing if len(gaps) > 5 else len(gaps)
                if reader.torn is not None:
                    warnings.append(f"{take.sources[name]}: {reader.torn} (a capture that "
                                    f"stopped while writing it?): read up to frame "
                                    f"{reader.n_frames - 1}")
            finally:
                reader.close()
        else:
            continue
        if gaps:
            shown = ", ".join(str(i) for i in gaps[:5]) + (", ..." if count > 5 else "")
            missing.append(f"{name} {count} (frame {shown})")
    if missing:
        warnings.append("frame files missing, taken as frames the camera did not deliver "
                        f"(it saw nothing): {'; '.join(missing)}")
    if len(set(lengths.values())) > 1:
        each = ", ".join(f"{n} {k}" for n, k in lengths.items())
        warnings.append(f"cameras have different lengths ({each} frames): the take ends at "
                        f"{take.n_frames}")
    return warnings


def _discover(path: Path) -> dict[str, Path]:
    found: dict[str, Path] = {}
    for entry in path.iterdir():
        if entry.name.startswith("."):
            continue
        if entry.is_dir() and any(entry.glob(FRAME_GLOB)):
            found[entry.name] = entry
        elif entry.is_dir() and re.fullmatch(r"cam\w*", entry.name):
            found[entry.name] = entry  # an empty camera folder still names a camera
        elif entry.is_file() and (entry.suffix.lower() in VIDEO_SUFFIXES
                                  or entry.suffix == SPARSE_SUFFIX):
            found.setdefault(entry.stem, entry)
    return found


def _count_frames(take: Take, name: str) -> int:
    source = take.sources[name]
    if source.is_dir():
        return len(take.frame_files(name))
    if take.is_sparse(name):
        reader = take.sparse_reader(name)
        try:
            return reader.n_frames
        finally:
            reader.close()
    capture = cv2.VideoCapture(str(source))
    try:
        if not capture.isOpened():
            raise InputError(source, "OpenCV cannot open this video")
        return max(int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), 0)
    finally:
        capture.release()


def _natural_key(name: str) -> list[object]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]
