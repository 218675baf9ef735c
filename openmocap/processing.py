"""Processing a recorded take: the code path behind ``openmocap process``.

:func:`process_take` is what the command line, a batch job and the GUI's
"Open take" all call.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from openmocap.calibration.io import load_calibration
from openmocap.cameras.playback import PlaybackCamera
from openmocap.core import Core, RunSummary
from openmocap.errors import InputError
from openmocap.labels.labels_file import label_names, read_labels
from openmocap.plugins import load_class
from openmocap.settings import Settings
from openmocap.take import open_take


@dataclass
class ProcessResult:
    output: Path
    summary: RunSummary
    cameras: int
    decode_seconds: float

    @property
    def camera_frames_per_second(self) -> float:
        return self.summary.frames * self.cameras / max(self.summary.seconds, 1e-9)


def default_output(take_path: str | Path, suffix: str) -> Path:
    """``TAKE.trc`` (or the format's suffix) beside the take folder."""
    take_path = Path(take_path).resolve()
    return take_path.with_name(take_path.name + suffix)


def process_take(
    take_path: str | Path,
    output: str | Path | None = None,
    *,
    calibration: str | Path | None = None,
    labels: str | Path | None = None,
    settings: Settings | None = None,
    fmt: str = "trc",
    n_frames: int | None = None,
    rate: float | None = None,
    allowed_names: tuple[list[str], str] | None = None,
    on_frame: Callable[[int, int], None] | None = None,
) -> ProcessResult:
    """Detect, track and reconstruct a take; write its markers.

    ``calibration`` and ``labels`` default to the take's own files;
    ``allowed_names`` is ``(names, source)``: every label must be one of
    ``names`` (a skeleton's joints or a names file). ``on_frame(done, total)``
    reports progress. Bad input raises :class:`InputError` and leaves no
    output file.
    """
    settings = settings or Settings()
    take = open_take(take_path, rate)
    if n_frames is not None and n_frames < 1:
        raise InputError("--frames", f"must be at least 1, got {n_frames}")
    calibration_path = Path(calibration) if calibration else take.calibration_path
    if not calibration_path.exists():
        raise InputError(calibration_path, "calibration file not found (give --calibration)")
    rig = load_calibration(calibration_path)
    labels_path = Path(labels) if labels else take.labels_path
    if not labels_path.exists():
        raise InputError(
            labels_path,
            "no labels: reconstructing unlabelled markers needs cross-camera correspondence, "
            "which this version lacks (give --labels)",
        )
    clicks = read_labels(labels_path)
    if allowed_names is not None:
        names, source = allowed_names
        unknown = [n for n in label_names(clicks) if n not in names]
        if unknown:
            raise InputError(labels_path, f"label {unknown[0]!r} is not a name in {source}")
    writer_class = load_class("writer", fmt, "--format")
    output = Path(output) if output else default_output(take.path, writer_class.suffix)
    if not output.parent.is_dir():
        raise InputError(output, "output folder does not exist")
    cameras = [PlaybackCamera(take, name, n_frames) for name in take.cameras]
    core = Core(cameras, rig, clicks, settings, str(calibration_path), str(labels_path))
    writer = writer_class(output, core.names, take.rate, rig.units)
    total = len(cameras[0])
    callback = None if on_frame is None else (lambda i, markers, views: on_frame(i + 1, total))
    summary = core.run([writer], callback)
    decode = sum(c.decode_seconds for c in cameras)
    return ProcessResult(output, summary, len(cameras), decode)
