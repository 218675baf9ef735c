"""Processing a recorded take: the code path behind ``openmocap process``.

:func:`process_take` is what the command line, a batch job and the GUI's
"Open take" all call.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from openmocap.calibration.camera import Calibration
from openmocap.calibration.io import load_calibration
from openmocap.cameras.playback import PlaybackCamera
from openmocap.core import Core, RunSummary
from openmocap.errors import InputError, UnusableResult
from openmocap.labels.labels_file import Labels, label_names, read_labels
from openmocap.output.atomic import check_output
from openmocap.output.base import MarkerSink, MarkerWriter
from openmocap.plugins import load_class
from openmocap.reconstruction.outcome import Outcome
from openmocap.reconstruction.tracking import TrackingReconstructor
from openmocap.settings import Settings
from openmocap.skeleton import Skeleton
from openmocap.take import Take, open_take
from openmocap.types import MM_PER_UNIT, Markers3D


@dataclass
class ProcessResult:
    output: Path
    summary: RunSummary
    cameras: int
    decode_seconds: float
    warnings: list[str] = field(default_factory=list)
    """Things the user should know that did not stop the processing (printed by the CLI)."""
    filled: Path | None = None
    """The sidecar listing the filled gaps (``--fill-gaps``), if any."""
    mean_residual: float = float("nan")
    """Mean reprojection error of the written (measured) samples, px; NaN when none."""
    unusable: str | None = None
    """Why the result is not usable (SPEC section 5, exit status 3), when ``force`` wrote it
    anyway; otherwise such a run raises :class:`~openmocap.errors.UnusableResult`."""
    bodies: Path | None = None
    """``OUT.bodies.csv``, the rigid bodies' poses (``--bodies``), if any."""

    @property
    def camera_frames_per_second(self) -> float:
        return self.summary.frames * self.cameras / max(self.summary.seconds, 1e-9)


def default_output(take_path: str | Path, suffix: str) -> Path:
    """``TAKE.trc`` (or the format's suffix) beside the take folder."""
    take_path = Path(take_path).resolve()
    return take_path.with_name(take_path.name + suffix)


def make_writer(
    fmt: str,
    output: str | Path,
    names: list[str],
    rate: float,
    units: str,
    skeleton: Skeleton | None = None,
) -> MarkerWriter:
    """The writer of format ``fmt`` (see :mod:`openmocap.plugins`) for ``output``.

    ``skeleton`` goes to writers that take one (BVH output needs it; without
    it the BVH writer raises :class:`InputError`).
    """
    writer_class = load_class("writer", fmt, "--format")
    if writer_class.needs_skeleton:
        return writer_class(output, names, rate, units, skeleton=skeleton)
    return writer_class(output, names, rate, units)


def _inputs(take: Take, calibration: str | Path | None, labels: str | Path | None,
            settings: Settings, use_labels: bool,
            allowed_names: tuple[list[str], str] | None
            ) -> tuple[Calibration, Labels, Path, Path]:
    """The take's rig and first-frame labels (the given files, else the take's own), and
    the two files' paths."""
    calibration_path = Path(calibration) if calibration else take.calibration_path
    if not calibration_path.exists():
        raise InputError(calibration_path, "calibration file not found (give --calibration)")
    rig = load_calibration(calibration_path)
    labels_path = Path(labels) if labels else take.labels_path
    if labels and not use_labels:
        raise InputError("--no-labels", "cannot be given with --labels")
    if (labels_path.exists() and use_labels) or labels:
        clicks = read_labels(labels_path)
    elif settings.reconstruction.mode == "tracks":
        clicks = {}
    else:
        raise InputError(labels_path, "no labels: the labelled mode needs them (give --labels, "
                         "or use reconstruction.mode = \"tracks\")")
    if allowed_names is not None:
        names, source = allowed_names
        unknown = [n for n in label_names(clicks) if n not in names]
        if unknown:
            raise InputError(labels_path, f"label {unknown[0]!r} is not a name in {source}")
    return rig, clicks, calibration_path, labels_path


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
    skeleton: Skeleton | None = None,
    template: str | Path | None = None,
    template_frame: int | None = None,
    fill_gaps: int | None = None,
    use_labels: bool = True,
    model: str | Path | None = None,
    unnamed: str = "keep",
    force: bool = False,
    bodies: str | Path | None = None,
    body_smoothing: float | None = None,
) -> ProcessResult:
    """Detect, track and reconstruct a take; write its markers.

    ``calibration`` and ``labels`` default to the take's own files;
    ``allowed_names`` is ``(names, source)``: every label must be one of
    ``names`` (a skeleton's joints or a names file). ``on_frame(done, total)``
    reports progress. ``skeleton`` is for writers that need one (``fmt="bvh"``).
    ``template`` (``--template``, a TRC/C3D frame -- ``template_frame``, else the
    fullest -- or a BVH rest pose) names the unlabelled tracks after the take
    is tracked (:func:`~openmocap.labels.template.label_table`); ``fill_gaps``
    (``--fill-gaps N``) fills gaps of up to N frames
    (:mod:`~openmocap.reconstruction.gap_fill`) and lists them in
    ``OUTPUT.filled.csv``. Either makes processing offline: the take's
    markers are kept in memory and written at the end. ``use_labels=False``
    ignores the take's ``labels.toml`` (tracks mode: every marker unlabelled).
    In tracks mode with labels or a marker-set ``model`` (``--model``, see
    :mod:`~openmocap.labels.model`), a second pass names the tracks from the model
    (:func:`~openmocap.labels.naming.name_table`): one column per named marker over the
    whole take; ``unnamed="drop"`` leaves the markers it cannot name out.
    Bad input raises :class:`InputError` and leaves no
    output file. A run that reconstructs (almost) nothing raises
    :class:`~openmocap.errors.UnusableResult` and writes nothing, unless ``force``
    (then the result's ``unusable`` says why); an existing output is left untouched.
    ``bodies`` (``--bodies bodies.toml``, SPEC section 7) solves the rigid bodies in every
    frame: their poses go to ``OUT.bodies.csv`` and their markers into the marker file
    under the bodies' marker names (this makes processing offline too); ``body_smoothing``
    (s, default :data:`~openmocap.bodies.table.SMOOTH_S`; 0: the per-frame poses, as
    streamed live) smooths the poses (:func:`~openmocap.bodies.table.smooth_poses`).
    """
    settings = settings or Settings()
    body_defs = None
    if bodies is not None:
        from openmocap.bodies.model import read_bodies

        body_defs = read_bodies(bodies)
    if body_smoothing is not None and not (np.isfinite(body_smoothing) and body_smoothing >= 0):
        raise InputError("--body-smoothing", f"must be 0 or more seconds, got {body_smoothing}")
    take = open_take(take_path, rate)
    warnings = list(take.warnings)
    if n_frames is not None and n_frames < 1:
        raise InputError("--frames", f"must be at least 1, got {n_frames}")
    if n_frames is not None and n_frames > take.n_frames:
        warnings.append(f"--frames {n_frames} is past the take's end: it has {take.n_frames}")
    rig, clicks, calibration_path, labels_path = _inputs(
        take, calibration, labels, settings, use_labels, allowed_names)
    tracks_mode = settings.reconstruction.mode == "tracks"
    labeller_template = None
    if template is not None:
        if not tracks_mode:
            raise InputError("--template", "needs reconstruction.mode = \"tracks\"")
        from openmocap.labels.template import load_template

        labeller_template = load_template(template, template_frame)
    if fill_gaps is not None and fill_gaps < 1:
        raise InputError("--fill-gaps", f"must be at least 1 frame, got {fill_gaps}")
    if unnamed not in ("keep", "drop"):
        raise InputError("--unnamed", f"must be keep or drop, got {unnamed!r}")
    marker_model = None
    if model is not None:
        if not tracks_mode:
            raise InputError("--model", "needs reconstruction.mode = \"tracks\"")
        from openmocap.labels.model import load_model

        marker_model = load_model(model)
    naming = tracks_mode and (bool(clicks) or marker_model is not None)
    writer_class = load_class("writer", fmt, "--format")
    output = Path(output) if output else default_output(take.path, writer_class.suffix)
    check_output(output)
    cameras = [PlaybackCamera(take, name, n_frames) for name in take.cameras]
    _check_sizes(cameras, rig, calibration_path)
    warnings += _labels_outside(clicks, cameras, labels_path)
    core = Core(cameras, rig, clicks, settings, str(calibration_path), str(labels_path))
    core.name_online = False
    offline = labeller_template is not None or fill_gaps is not None or naming or bool(body_defs)
    total = len(cameras[0])
    seen_pois = _PoiRecord()  # for looking again (reconstruction/refind.py)
    outcome = Outcome(take.cameras)

    def each_frame(i: int, markers: Markers3D, views: list) -> None:
        outcome(i, markers, views)
        if naming:
            seen_pois(i, markers, views)
        if on_frame is not None:
            on_frame(i + 1, total)

    threshold = getattr(settings.detection, "threshold", None)
    usable = table_check(outcome, threshold, calibration_path)
    if not offline:
        writer = _Deferred(make_writer(fmt, output, core.names, take.rate, rig.units, skeleton))
        residuals = _ResidualMean()
        summary = core.run([writer, residuals], each_frame)
        problem = outcome.problem(threshold, str(calibration_path))
        writer.finish(problem is None or force)
        if problem is not None and not force:
            raise UnusableResult(f"{problem}; nothing written (--force writes it)")
        decode = sum(c.decode_seconds for c in cameras)
        return ProcessResult(output, summary, len(cameras), decode, warnings,
                             mean_residual=residuals.mean, unusable=problem)
    collector = _Collector(core.names)
    core.marker_model = marker_model
    # Naming and bodies use every sample of a track, those before it was confirmed too.
    core.keep_tentative = naming or bool(body_defs)
    summary = core.run([collector], each_frame)
    names, xyz, residual = collector.table()
    seen_by = collector.cameras(len(rig))
    if core.keep_tentative and isinstance(core.reconstructor, TrackingReconstructor):
        core.reconstructor.backfill(xyz, residual, seen_by)
    decode = sum(c.decode_seconds for c in cameras)
    result = write_markers(
        names, xyz, residual, output, summary, len(cameras), decode, fmt=fmt, rate=take.rate,
        units=rig.units, n_cameras=len(rig), labelled=set(label_names(clicks)),
        skeleton=skeleton, template=labeller_template, fill_gaps=fill_gaps,
        naming=(marker_model, model) if naming else None, unnamed=unnamed, seen_by=seen_by,
        measure=(seen_pois.frames, core.calibration, settings) if naming else None,
        usable=usable, force=force, bodies=body_defs, body_smoothing=body_smoothing)
    result.warnings[:0] = warnings
    return result


def write_markers(
    names: list[str],
    xyz: np.ndarray,
    residual: np.ndarray,
    output: Path,
    summary: RunSummary,
    cameras: int,
    decode_seconds: float,
    *,
    fmt: str,
    rate: float,
    units: str,
    n_cameras: int,
    labelled: set[str],
    skeleton: Skeleton | None = None,
    template=None,
    fill_gaps: int | None = None,
    naming: tuple | None = None,
    unnamed: str = "keep",
    seen_by: np.ndarray | None = None,
    measure: tuple | None = None,
    usable: Callable[[np.ndarray], str | None] | None = None,
    force: bool = False,
    bodies: list | None = None,
    body_smoothing: float | None = None,
) -> ProcessResult:
    """The offline end of :func:`process_take`: name from ``template``, fill gaps, write.

    ``names`` and ``xyz`` (F, n, 3), ``residual`` (F, n) px are a whole take's
    markers (NaN where missing), ``labelled`` the names that came from labels
    (a template leaves them alone), ``n_cameras`` the rig's cameras. ``naming`` is
    ``(model or None, its path)``: name the tracks from the labels and the model
    (``unnamed``: keep or drop what neither names). ``seen_by`` (F, n, C) bool: the
    cameras that saw each sample (None: not known). ``measure`` is ``(POIs of each
    frame, calibration, settings)``: the named markers are looked for again in their gaps
    (:func:`~openmocap.reconstruction.refind.refind`). ``usable(xyz)`` says why the table to
    be written is not usable (None: it is); then nothing is written and
    :class:`~openmocap.errors.UnusableResult` is raised, unless ``force``. ``bodies``
    (RigidBody list): solve them (:mod:`openmocap.bodies.table`), write ``OUT.bodies.csv``
    and give their markers the bodies' marker names; ``body_smoothing`` as in
    :func:`process_take`.
    """
    labeller_template = template
    warnings: list[str] = []
    if seen_by is None:
        seen_by = np.zeros(xyz.shape[:2] + (n_cameras,), bool)
    if labeller_template is not None:
        names, xyz, residual, seen_by = _name_from_template(
            names, xyz, residual, seen_by, labelled, labeller_template, warnings)
    if naming is not None:
        from openmocap.labels.names import is_unnamed

        names, xyz, residual, seen_by = _name_from_model(
            names, xyz, residual, seen_by, labelled, naming, rate, units, warnings)
        named = np.array([j for j, n in enumerate(names) if not is_unnamed(n)], np.int64)
        if measure is not None and len(measure[0]) == len(xyz):
            from openmocap.reconstruction.refind import refind

            pois, calibration, settings = measure
            mm = MM_PER_UNIT.get(units, 1.0)
            refind(xyz, residual, seen_by, named, pois, calibration,
                   gate=REFIND_GATE_MM / mm,
                   max_residual_px=settings.reconstruction.max_residual_px,
                   fits=_keeps_its_distances(xyz[:, named] * mm, named, mm))
        if unnamed == "drop":
            names = [names[j] for j in named]
            xyz, residual, seen_by = xyz[:, named], residual[:, named], seen_by[:, named]
    poses = None
    if bodies:
        from openmocap.bodies.table import SMOOTH_S, relabel, smooth_poses, solve_table

        poses, assigned = solve_table(bodies, names, xyz * MM_PER_UNIT.get(units, 1.0), rate)
        poses = smooth_poses(poses, rate, SMOOTH_S if body_smoothing is None else body_smoothing)
        names, (xyz, residual, seen_by) = relabel(bodies, names, assigned, xyz, residual,
                                                  seen_by)
    mask = np.zeros(xyz.shape[:2], bool)
    gaps = []
    if fill_gaps is not None:
        from openmocap.reconstruction.gap_fill import fill_gaps as fill

        filled = fill(xyz, fill_gaps)
        xyz, mask, gaps = filled.xyz, filled.mask, filled.gaps
    problem = usable(xyz) if usable is not None else None
    if problem is not None and not force:
        raise UnusableResult(f"{problem}; nothing written (--force writes it)")
    # The writer flags the filled samples where its format can (C3D: the residual, CSV: a
    # column); the sidecar lists them for every format.
    sidecar = body_file = writer = None
    try:
        writer = make_writer(fmt, output, names, rate, units, skeleton)
        for f in range(len(xyz)):
            writer.write(Markers3D(list(names), xyz[f], residual[f], seen_by[f]),
                         filled=mask[f])
        if fill_gaps is not None:
            from openmocap.output.atomic import write_atomic
            from openmocap.reconstruction.gap_fill import gaps_csv

            sidecar = output.with_name(output.name + ".filled.csv")
            write_atomic(sidecar, gaps_csv(gaps, names).encode())
        if poses is not None:
            from openmocap.bodies.csv import bodies_csv_path, write_bodies_csv

            body_file = write_bodies_csv(bodies_csv_path(output), poses.names, rate,
                                         poses.position, poses.quaternion, poses.residual,
                                         poses.markers, poses.tracked)
        writer.close()
    except BaseException:
        if writer is not None:
            writer.abort()
            # Even after an interrupt while the file was being published: a take is
            # processed again, not repaired.
            out = Path(output)
            out.with_name(out.name + ".partial").unlink(missing_ok=True)
        for extra in (sidecar, body_file):
            if extra is not None:
                extra.unlink(missing_ok=True)
        raise
    summary.names = list(names)
    measured = np.isfinite(residual) & ~mask
    mean = float(residual[measured].mean()) if measured.any() else float("nan")
    return ProcessResult(output, summary, cameras, decode_seconds, warnings, sidecar, mean,
                         problem, body_file)


REFIND_GATE_MM = 15.0
"""A marker looked for again in a gap is kept within this of where it was heading."""
MIN_MODEL_FIT = 0.25
"""A model of which fewer of the markers are found in a take is another marker set's."""


def _name_from_model(names: list[str], xyz: np.ndarray, residual: np.ndarray,
                     cameras: np.ndarray, labelled: set[str], naming: tuple, rate: float,
                     units: str, warnings: list[str]
                     ) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """The second pass of ``process``: one column per named marker (see :func:`process_take`),
    the unnamed ones kept (``write_markers`` drops them after looking again)."""
    from openmocap.labels.naming import name_table

    model, source = naming
    mm = MM_PER_UNIT.get(units, 1.0)
    seeds = {j: n for j, n in enumerate(names) if n in labelled}
    guessed = model is not None and not seeds
    if guessed:
        seeds = _seeds_from_model(model, xyz * mm, warnings)
    result = name_table(xyz * mm, seeds, model, rate=rate, unnamed_names=names,
                        trust_seeds=not guessed)
    if model is not None:
        found = len(model) - len([n for n in result.missing if n in model.index])
        if found < max(3, MIN_MODEL_FIT * len(model)):
            raise InputError(source, f"only {found} of the model's {len(model)} markers fit "
                             "the take (is it another marker set's model?)")
    if result.missing:
        warnings.append(f"never found: {', '.join(result.missing)}")
    src = result.source
    picked = np.take_along_axis(residual, np.maximum(src, 0), axis=1)
    cams = np.take_along_axis(cameras, np.maximum(src, 0)[..., None], axis=1) & (src >= 0)[
        ..., None]
    return result.names, result.xyz / mm, np.where(src >= 0, picked, np.nan), cams


def _keeps_its_distances(named_xyz: np.ndarray, columns: np.ndarray, mm: float):
    """``fits(frame, column, point)`` for :func:`~openmocap.reconstruction.refind.refind`: a
    point measured in a gap must keep the take's distances to its confirmed rigid partners
    seen in that frame (one at least)."""
    from openmocap.labels.fit import Expectation

    expect = Expectation.of_table(named_xyz)
    where = {int(c): k for k, c in enumerate(columns)}

    def fits(frame: int, column: int, point: np.ndarray) -> bool:
        a = where[column]
        others = named_xyz[frame]
        use = expect.confirmed[a] & np.isfinite(others).all(axis=1)
        if not use.any():
            return False
        d = np.linalg.norm(others[use] - point * mm, axis=1)
        return bool((np.abs(d - expect.mean[a, use]) <= expect.tol[a, use]).all())

    return fits


def _seeds_from_model(model, xyz: np.ndarray, warnings: list[str]) -> dict[int, str]:
    """No labels: name whole tracks by matching the model's reference pose (a template)."""
    from openmocap.labels.template import Template, label_table

    posed = np.isfinite(model.pose).all(axis=1)
    if posed.sum() < 4:
        return {}
    template = Template([n for n, p in zip(model.names, posed, strict=True) if p],
                        model.pose[posed], "model")
    found = label_table(xyz, template)
    if found.handedness < 0:
        warnings.append("the model's names may have come out mirrored (left for right)")
    return {j: n for j, n in enumerate(found.names) if n is not None}


@dataclass
class TakeChunk:
    """Frames ``start`` to ``stop`` of a take, tracked as if the take began at ``start``."""

    start: int
    stop: int
    names: list[str]
    xyz: np.ndarray
    """(stop - start, n, 3) positions in the calibration's units, NaN where missing."""
    residual: np.ndarray
    """(stop - start, n) RMS reprojection error, px."""
    summary: RunSummary
    cameras: int
    decode_seconds: float
    rate: float
    units: str
    n_cameras: int
    """Cameras of the rig."""
    labelled: list[str]
    """Names that came from the labels (only a chunk at frame 0 has them)."""
    born: np.ndarray
    """(n,) the chunk's frame (from 0) at which each column appeared."""
    fill: tuple[np.ndarray, ...] | None = None
    """The points of tracks before they had a column, for the stitched take (see
    :attr:`openmocap.reconstruction.stitch.Chunk.fill`)."""
    pois: list[list[np.ndarray]] | None = None
    """Each frame's POIs per camera, for looking again at the named markers' gaps."""
    calibration: Calibration | None = None
    """The rig in the order of ``pois``' cameras."""
    outcome: Outcome | None = None
    """What the chunk's cameras found, for saying why a take reconstructed nothing."""
    calibration_path: Path | None = None
    seen_by: np.ndarray | None = None
    """(stop - start, n, C) bool, the cameras that saw each sample."""


def take_frames(take_path: str | Path, rate: float | None = None) -> int:
    """How many frames a take has (its shortest camera's)."""
    return open_take(take_path, rate).n_frames


def process_chunk(
    take_path: str | Path,
    start: int,
    stop: int,
    *,
    calibration: str | Path | None = None,
    labels: str | Path | None = None,
    settings: Settings | None = None,
    rate: float | None = None,
    allowed_names: tuple[list[str], str] | None = None,
    use_labels: bool = True,
) -> TakeChunk:
    """Frames ``[start, stop)`` of a take through the same pipeline as :func:`process_take`
    (tracks mode only), kept in memory rather than written.

    The chunk is tracked as a take of its own that begins at ``start``: labels
    bind to frame 0's POIs, so only the chunk at ``start = 0`` uses them. Its
    tracker is told that it begins there (the blocks of its rigid-pair statistics
    are the whole take's).
    """
    settings = settings or Settings()
    if settings.reconstruction.mode != "tracks":
        raise InputError("--chunks", "needs reconstruction.mode = \"tracks\" (the labelled "
                         "mode follows frame 0's labels from frame to frame)")
    take = open_take(take_path, rate)
    if not 0 <= start < stop:
        raise ValueError(f"frames [{start}, {stop}) are not a range")
    rig, clicks, calibration_path, labels_path = _inputs(
        take, calibration, labels, settings, use_labels, allowed_names)
    naming = bool(clicks)
    if start > 0:
        clicks = {}
    cameras = [_RangeCamera(take, name, start, stop) for name in take.cameras]
    core = Core(cameras, rig, clicks, settings, str(calibration_path), str(labels_path), start)
    core.name_online = False
    core.keep_tentative = naming
    collector = _Collector(core.names)
    seen_pois = _PoiRecord()
    outcome = Outcome(take.cameras)

    def each_frame(i: int, markers: Markers3D, views: list) -> None:
        outcome(i, markers, views)
        if naming:
            seen_pois(i, markers, views)

    summary = core.run([collector], each_frame)
    names, xyz, residual = collector.table()
    fill = None
    if naming and isinstance(core.reconstructor, TrackingReconstructor):
        fill = core.reconstructor.tentative()
    decode = sum(c.decode_seconds for c in cameras)
    return TakeChunk(start, start + len(xyz), names, xyz, residual, summary, len(cameras),
                     decode, take.rate, rig.units, len(rig), label_names(clicks),
                     collector.born(), fill, seen_pois.frames if naming else None,
                     core.calibration if naming else None, outcome, calibration_path,
                     collector.cameras(len(rig)))


class _PoiRecord:
    """A core's per-frame callback keeping each frame's POIs: ``frames[i][c]`` (k, 2) px."""

    def __init__(self) -> None:
        self.frames: list[list[np.ndarray]] = []

    def __call__(self, i: int, markers: Markers3D, views: list) -> None:
        self.frames.append([np.array(v.pois.xy, np.float64) for v in views])


class _RangeCamera(PlaybackCamera):
    """Frames ``[start, stop)`` of a take's camera, numbered from 0."""

    def __init__(self, take: Take, name: str, start: int, stop: int) -> None:
        self.start = 0
        super().__init__(take, name, stop)
        self.start = min(start, self.n_frames)
        self.n_frames -= self.start
        if self._files is not None:
            self._files = self._files[self.start:]

    def open(self) -> None:
        super().open()
        if self._video is not None:
            for _ in range(self.start):  # frame by frame: exact, unlike a seek
                if not self._video.grab():
                    raise InputError(self.source, "cannot decode the video up to frame "
                                     f"{self.start}")


def table_check(outcome: Outcome, threshold: int | None, calibration: Path
                ) -> Callable[[np.ndarray], str | None]:
    """``usable(xyz)`` for :func:`write_markers`: why a (F, n, 3) table is not usable."""

    def usable(xyz: np.ndarray) -> str | None:
        done = int(np.isfinite(xyz).all(axis=-1).any(axis=-1).sum()) if xyz.size else 0
        return outcome.problem(threshold, str(calibration), done)

    return usable


def _check_sizes(cameras: list[PlaybackCamera], rig: Calibration, source: Path) -> None:
    """Every camera's frames have the size its calibration gives (SPEC section 1)."""
    for camera in cameras:
        if camera.name not in rig.names:
            continue  # the core says so
        expected = rig.camera(camera.name).size
        if tuple(camera.size) != tuple(expected):
            raise InputError(camera.source, (
                f"frames are {camera.size[0]}x{camera.size[1]} px, but {source} says "
                f"{camera.name} is {expected[0]}x{expected[1]} (another camera's calibration?)"))


def _labels_outside(clicks: Labels, cameras: list[PlaybackCamera], source: Path) -> list[str]:
    """A warning naming the labels that lie outside their camera's image (they name no POI)."""
    sizes = {c.name: c.size for c in cameras}
    outside = []
    for camera, table in clicks.items():
        width, height = sizes.get(camera, (np.inf, np.inf))
        outside += [f"{name} ({camera}: {x:g}, {y:g})" for name, (x, y) in table.items()
                    if not (0 <= x < width and 0 <= y < height)]
    if not outside:
        return []
    return [f"{source}: labels outside the image name no marker: {', '.join(outside)}"]


class _Deferred(MarkerSink):
    """A writer's frames, its :meth:`close` left to :meth:`finish`: whether the file is kept
    is decided after the run (an unusable result leaves no file, SPEC section 5)."""

    def __init__(self, inner: MarkerWriter) -> None:
        self.inner = inner

    def write(self, markers: Markers3D) -> None:
        self.inner.write(markers)

    def abort(self, keep_partial: bool = False) -> None:
        self.inner.abort(keep_partial)

    def finish(self, keep: bool) -> None:
        """Move the file to its final name (``keep``), or drop it."""
        if keep:
            self.inner.close()
        else:
            self.inner.abort()


class _Collector(MarkerSink):
    """Keeps every frame in memory (names may grow), for offline steps before writing."""

    def __init__(self, names: list[str]) -> None:
        self.names = list(names)
        self.frames: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []

    def write(self, markers: Markers3D) -> None:
        if markers.names[: len(self.names)] != self.names:
            raise ValueError("markers.names differ from the names so far")
        self.names = list(markers.names)
        self.frames.append((len(self.names), markers.xyz.copy(), markers.residual.copy(),
                            markers.cameras.copy()))

    def abort(self, keep_partial: bool = False) -> None:
        self.frames = []

    def born(self) -> np.ndarray:
        """(n,) the first frame each name was written in."""
        counts = np.array([k for k, _, _, _ in self.frames], np.int64)
        return np.searchsorted(counts, np.arange(len(self.names)), side="right")

    def table(self) -> tuple[list[str], np.ndarray, np.ndarray]:
        """(names, (F, n, 3) positions, (F, n) residuals), NaN where missing."""
        n = len(self.names)
        xyz = np.full((len(self.frames), n, 3), np.nan)
        residual = np.full((len(self.frames), n), np.nan)
        for f, (k, x, r, _) in enumerate(self.frames):
            xyz[f, :k], residual[f, :k] = x, r
        return list(self.names), xyz, residual

    def cameras(self, n_cameras: int) -> np.ndarray:
        """(F, n, C) bool, the cameras that saw each sample."""
        out = np.zeros((len(self.frames), len(self.names), n_cameras), bool)
        for f, (k, _, _, c) in enumerate(self.frames):
            if c.size:
                out[f, :k] = c
        return out


class _ResidualMean(MarkerSink):
    """The mean residual (px) of the measured samples, for the summary."""

    def __init__(self) -> None:
        self.total = 0.0
        self.count = 0

    def write(self, markers: Markers3D) -> None:
        ok = np.isfinite(markers.residual)
        self.total += float(markers.residual[ok].sum())
        self.count += int(ok.sum())

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else float("nan")


def _name_from_template(names: list[str], xyz: np.ndarray, residual: np.ndarray,
                        cameras: np.ndarray, labelled: set[str], template, warnings: list[str]
                        ) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Columns renamed from the template (labels from a labels file are kept); columns given
    the same name (one marker's track before and after an occlusion) become one; unnamed
    columns are numbered ``M001``... again in order of first appearance."""
    from openmocap.labels.template import label_table

    seen = np.isfinite(xyz).all(axis=2)
    free = np.array([n not in labelled for n in names], bool) & (seen.sum(axis=0) >= 10)
    found = label_table(xyz, template, columns=free)
    wanted = min(len([n for n in template.names if n not in labelled]), int(free.sum()))
    if wanted >= 4 and found.placed < max(2, wanted // 2):
        raise InputError(template.source, (
            f"its markers do not fit the take's: only {found.placed} of "
            f"{len(template.names)} names match the distances between the tracked markers "
            "(a template of another marker set?); no names written"))
    if found.handedness < 0:
        warnings.append(f"{template.source}: the names may be mirrored left-right (nearby "
                        "markers turn the other way than in the template)")
    missing = len([n for n in template.names if n not in labelled]) - found.placed
    if missing:
        warnings.append(f"{template.source}: {missing} of the template's "
                        f"{len(template.names)} names matched no track")
    order = [n for n in names if n in labelled]
    order += [n for n in template.names if n in set(found.names) and n not in labelled]
    column = {n: i for i, n in enumerate(order)}
    first = np.where(seen.any(axis=0), np.argmax(seen, axis=0), len(xyz))
    unnamed = [j for j in np.argsort(first, kind="stable").tolist()
               if names[j] not in labelled and found.names[j] is None and seen[:, j].any()]
    out_names = order + [f"M{k + 1:03d}" for k in range(len(unnamed))]
    out = np.full((len(xyz), len(out_names), 3), np.nan)
    res = np.full((len(xyz), len(out_names)), np.nan)
    cams = np.zeros((len(xyz), len(out_names), cameras.shape[2]), bool)
    targets = [(j, column[names[j]] if names[j] in labelled else column[found.names[j]])
               for j in range(len(names)) if names[j] in labelled or found.names[j] is not None]
    targets += [(j, len(order) + k) for k, j in enumerate(unnamed)]
    for j, c in targets:
        take = seen[:, j] & ~np.isfinite(out[:, c]).all(axis=1)
        out[take, c] = xyz[take, j]
        res[take, c] = residual[take, j]
        cams[take, c] = cameras[take, j]
    return out_names, out, res, cams
