"""``openmocap calibrate``: the rig's calibration from a wand take (SPEC sections 5 and 6).

::

    openmocap calibrate WAND_TAKE [--floor FLOOR_TAKE] [--wand-length 500]
                        [--marker-diameter 14] [--intrinsics FILE] -o calibration.toml
    openmocap calibrate TAKE --method de --labels labels.toml -o calibration.toml
    openmocap calibrate BOARD_TAKE --method chessboard --board 9x6 --square 25 -o intr.toml

The wand method detects the wand in every frame of every camera, calibrates
all cameras (:mod:`~openmocap.calibration.bundle`) and, with ``--floor``,
puts the world on the L-frame (:mod:`~openmocap.calibration.floor`). The
``de`` method is the original program's two-camera differential evolution
(:mod:`~openmocap.calibration.differential_evolution`) from labelled POIs of
a still scene. The ``chessboard`` method estimates each camera's intrinsics
alone, for ``--intrinsics``.

The report (per-camera RMS, samples, image coverage) is printed and saved as
a PNG beside the output (``calibration.png`` for ``calibration.toml``). Bad
input raises :class:`~openmocap.errors.InputError` before anything is
written; the calibration file is written atomically.

A result the data cannot determine (:mod:`~openmocap.calibration.check`: it
would not load, reprojects its own observations badly, ends a parameter at its
search bound, puts points behind a camera) raises
:class:`~openmocap.errors.UnusableResult` (exit status 3) with the likely cause
and nothing written; with ``--force`` the files are written, the warning stays
and the exit status is still 3.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from openmocap.errors import InputError, UnusableResult
from openmocap.output.atomic import check_output

EXIT_OK = 0
METHODS = ("wand", "de", "chessboard")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Add ``calibrate`` to the command line's subcommands."""
    from openmocap.calibration.differential_evolution import DEParameters
    from openmocap.calibration.wand import MIDDLE_FRACTION

    de = DEParameters()
    p = subparsers.add_parser(
        "calibrate", help="calibrate the rig from a wand take (SPEC section 6)",
        description="Calibrate every camera of a take: from a wand waved through the volume "
        "(default), by the original program's differential evolution from labelled POIs "
        "(--method de), or each camera's intrinsics from chessboard images (--method "
        "chessboard).",
    )
    p.add_argument("take", type=Path, metavar="WAND_TAKE", help="take folder (SPEC section 1)")
    p.add_argument("-o", "--output", type=Path, default=Path("calibration.toml"),
                   help="calibration file to write (default calibration.toml)")
    p.add_argument("--method", default="wand", metavar="METHOD",
                   help=f"{', '.join(METHODS)} (default wand), or a calibrator plug-in "
                        "(module:Class, file.py:Class or an openmocap.calibrators entry "
                        "point) given the labelled markers as --method de is")
    p.add_argument("--quiet", action="store_true", help="no progress output or report")
    p.add_argument("--frames", type=int, default=None, help="use only the first N frames")
    p.add_argument("--threshold", type=int, default=None, help="detection threshold 0-255")
    p.add_argument("--settings", type=Path, default=None,
                   help="settings TOML (its [detection], and [reconstruction] max_residual_px "
                   "for the check of the result)")
    p.add_argument("--force", action="store_true",
                   help="write the calibration even when the check finds it unusable (the "
                   "warning stays and the exit status is still 3)")

    wand = p.add_argument_group("wand")
    wand.add_argument("--floor", type=Path, default=None, metavar="FLOOR_TAKE",
                      help="take of the L-frame on the floor: sets the origin and axes")
    wand.add_argument("--wand-length", type=float, default=500.0,
                      help="distance between the wand's end markers, mm (default 500); the "
                      f"middle marker sits at {MIDDLE_FRACTION:.2f} of it")
    wand.add_argument("--marker-diameter", type=float, default=14.0,
                      help="L-frame marker diameter, mm (default 14)")
    wand.add_argument("--intrinsics", type=Path, default=None,
                      help="calibration file whose cameras' intrinsics are known and held fixed")
    wand.add_argument("--focal", type=float, default=None,
                      help="starting focal length guess, px (default 1.2 x image width)")
    wand.add_argument("--no-distortion", action="store_true", help="do not estimate k1, k2")

    group = p.add_argument_group("differential evolution (--method de)")
    group.add_argument("--labels", type=Path, default=None,
                       help="labels.toml naming the same markers in two cameras")
    group.add_argument("--average", type=int, default=1,
                       help="average the first N frames (a still scene) before detecting")
    group.add_argument("--individuals", type=int, default=de.individuals)
    group.add_argument("--generations", type=int, default=de.generations)
    group.add_argument("--mutation", type=float, default=de.mutation, help="F")
    group.add_argument("--recombination", type=float, default=de.recombination, help="Cr")
    group.add_argument("--translation-range", type=float, default=de.translation_range)
    group.add_argument("--max-rotation", type=float, default=de.max_rotation_deg,
                       help="degrees")
    group.add_argument("--min-focal", type=float, default=de.min_focal_px, help="px")
    group.add_argument("--max-focal", type=float, default=de.max_focal_px, help="px")
    group.add_argument("--seed", type=int, default=0)

    board = p.add_argument_group("chessboard (--method chessboard)")
    board.add_argument("--board", default="9x6", help="inner corners, COLSxROWS (default 9x6)")
    board.add_argument("--square", type=float, default=25.0, help="square size, mm")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """The ``calibrate`` command; returns the exit status."""
    output = check_output(args.output)
    check_output(output.with_suffix(".png"))
    if args.frames is not None and args.frames < 1:
        raise InputError("--frames", f"must be at least 1, got {args.frames}")
    problems: list[str] = []
    if args.method == "de":
        calibration, report, problems = _run_de(args)
    elif args.method == "chessboard":
        calibration, report = _run_chessboard(args)
    elif args.method == "wand":
        calibration, report, problems = _run_wand(args)
    else:
        calibration, report, problems = _run_plugin(args)
    from openmocap.calibration.io import save_calibration

    if not args.quiet:
        print(report.text(), file=sys.stderr)
    if problems and not args.force:
        raise UnusableResult(f"{output} not written: {problems[0]} (--force writes it anyway)")
    save_calibration(calibration, output)
    figure = output.with_suffix(".png")
    report.save_figure(figure)
    if not args.quiet:
        print(f"wrote {output} and {figure}", file=sys.stderr)
    if problems:
        raise UnusableResult(f"{output} is not usable: {problems[0]}")
    return EXIT_OK


def _settings(args: argparse.Namespace):  # -> Settings
    from openmocap.settings import Settings

    settings = Settings.load(args.settings) if args.settings else Settings()
    if args.threshold is not None:
        settings.update({"detection": {"threshold": args.threshold}}, "--threshold")
    return settings


def _detection(args: argparse.Namespace):  # -> DetectionSettings
    return _settings(args).detection


def _max_residual_px(args: argparse.Namespace) -> float:
    return float(_settings(args).reconstruction.max_residual_px)


def _run_wand(args: argparse.Namespace):
    from openmocap.calibration.bundle import WandOptions, calibrate_wand
    from openmocap.calibration.check import wand_problems
    from openmocap.calibration.floor import transform
    from openmocap.calibration.io import load_calibration
    from openmocap.calibration.wand import check_wand_samples, wand_samples_from_pois

    if not (np.isfinite(args.wand_length) and args.wand_length > 0):
        raise InputError("--wand-length", f"must be positive, got {args.wand_length}")
    if not (np.isfinite(args.marker_diameter) and args.marker_diameter > 0):
        raise InputError("--marker-diameter", f"must be positive, got {args.marker_diameter}")
    if args.focal is not None and not args.focal > 0:
        raise InputError("--focal", f"must be positive, got {args.focal}")
    if args.labels is not None:
        raise InputError("--labels", "is for --method de")
    intrinsics = load_calibration(args.intrinsics) if args.intrinsics else None
    detection = _detection(args)
    take = _open(args.take)
    floor_take = _open(args.floor) if args.floor is not None else None  # fail early

    n = take.n_frames if args.frames is None else min(args.frames, take.n_frames)
    with _Bar(args.quiet, "wand: detect", "frame", total=n * len(take.cameras)) as bar:
        names, sizes, pois = detect_take_pois(take, detection, frames=args.frames,
                                              progress=bar.count)
    samples = wand_samples_from_pois(pois, names, sizes)
    check_wand_samples(samples, str(args.take))
    options = WandOptions(wand_length=args.wand_length, initial_focal=args.focal,
                          intrinsics=intrinsics, distortion=not args.no_distortion)
    with _Bar(args.quiet, "wand: calibrate", "%", total=100) as bar:
        calibration, report = calibrate_wand(samples, options, bar.fraction)
    if floor_take is not None:
        floor = _floor(floor_take, calibration, args, detection)
        calibration = transform(calibration, floor.axes, floor.origin)
        calibration.metadata["floor"] = str(args.floor)
        report.notes.append(floor.describe())
    else:
        report.notes.append("no --floor: +Z is up from the cameras' mean vertical, the origin "
                            "is the centre of the wand's volume")
    return calibration, report, wand_problems(calibration, report, _max_residual_px(args))


def _floor(take, calibration, args: argparse.Namespace, detection):  # noqa: ANN001
    from openmocap.calibration.floor import locate_floor, mean_image, static_blobs

    missing = [n for n in calibration.names if n not in take.cameras]
    if missing:
        raise InputError(args.floor, f"has no camera {missing[0]!r} of the wand take")
    blobs = []
    for name in calibration.names:
        mean = mean_image(_frames(take, name, args.frames))
        if tuple(mean.shape[::-1]) != tuple(calibration.camera(name).size):
            raise InputError(args.floor, f"camera {name!r} has {mean.shape[1]}x{mean.shape[0]} "
                             "images, unlike the wand take's")
        blobs.append(static_blobs(mean, detection))
    return locate_floor(calibration, blobs, str(args.floor),
                        marker_diameter=args.marker_diameter)


def _run_de(args: argparse.Namespace):
    from openmocap.calibration.check import de_problems
    from openmocap.calibration.differential_evolution import DEParameters, calibrate_two_cameras

    if args.floor is not None:
        raise InputError("--floor", "needs a metric calibration (--method wand)")
    take, labels, cameras = _labelled_cameras(
        args, "--method de needs labels.toml naming markers in two cameras")
    if len(cameras) != 2:
        raise InputError(args.labels, f"differential evolution calibrates two cameras; the "
                         f"labels name {len(cameras)} of the take's ({', '.join(cameras)})")
    parameters = DEParameters(
        individuals=args.individuals, generations=args.generations, mutation=args.mutation,
        recombination=args.recombination, translation_range=args.translation_range,
        max_rotation_deg=args.max_rotation, min_focal_px=args.min_focal,
        max_focal_px=args.max_focal, seed=args.seed,
    )
    parameters.check()
    sizes, names, pixels = _labelled_points(args, take, labels, cameras)
    both = np.isfinite(pixels).all(axis=(0, 2))
    p1, p2 = pixels[0, both], pixels[1, both]
    with _Bar(args.quiet, "differential evolution", "%", total=100) as bar:
        calibration, report = calibrate_two_cameras(p1, p2, (sizes[0], sizes[1]),
                                                    (cameras[0], cameras[1]), parameters,
                                                    bar.fraction)
    report.notes.append(f"{len(p1)} markers labelled in both cameras")
    problems = de_problems(calibration, report, p1, p2, parameters, _max_residual_px(args))
    return calibration, report, problems


def _labelled_cameras(args: argparse.Namespace, needs: str):  # -> (Take, labels, cameras)
    """The take, ``--labels`` (``needs`` says why it must be given) and the take's cameras it
    labels."""
    from openmocap.labels.labels_file import read_labels

    if args.labels is None:
        raise InputError("--labels", needs)
    take = _open(args.take)
    if args.average < 1:
        raise InputError("--average", f"must be at least 1, got {args.average}")
    labels = read_labels(args.labels)
    return take, labels, [name for name in take.cameras if labels.get(name)]


def _labelled_points(args: argparse.Namespace, take, labels: dict,  # noqa: ANN001 - a Take
                     cameras: list[str]
                     ) -> tuple[list[tuple[int, int]], list[str], np.ndarray]:
    """The static markers ``labels`` names, found in the mean image of each of ``cameras``
    (``--average`` frames): the cameras' sizes, the labels (in the order the cameras name
    them) and (C, N, 2) px, NaN where a camera did not find one."""
    from openmocap.calibration.floor import mean_image, static_blobs
    from openmocap.labels.labels_file import bind_labels

    detection = _detection(args)
    points, sizes = [], []
    for name in cameras:
        mean = mean_image(_frames(take, name, args.average))
        blobs = static_blobs(mean, detection)
        bound = bind_labels(labels[name], blobs, max_distance=10.0)
        points.append({label: blobs[i] for label, i in bound.items()})
        sizes.append((mean.shape[1], mean.shape[0]))
    names = list(dict.fromkeys(label for found in points for label in found))
    pixels = np.full((len(cameras), len(names), 2), np.nan)
    for c, found in enumerate(points):
        for n, label in enumerate(names):
            if label in found:
                pixels[c, n] = found[label]
    return sizes, names, pixels


def _run_plugin(args: argparse.Namespace):
    """A researcher's :class:`~openmocap.calibration.base.Calibrator`, given the labelled
    markers of every labelled camera; its result checked as the others are."""
    import time

    from openmocap.calibration.check import in_front_problem, loader_problem, rms_limit_px
    from openmocap.calibration.report import CalibrationReport, camera_report
    from openmocap.plugins import load_class
    from openmocap.reconstruction.triangulation import triangulate_pixels

    calibrator_class = load_class("calibrator", args.method, "--method")
    if args.floor is not None:
        raise InputError("--floor", "is for --method wand")
    take, labels, cameras = _labelled_cameras(args, f"--method {args.method} needs "
                                              "labels.toml naming markers in two cameras or more")
    sizes, names, pixels = _labelled_points(args, take, labels, cameras)
    seen = np.isfinite(pixels).all(axis=2)
    shared = int((seen.sum(axis=0) >= 2).sum())
    if len(cameras) < 2 or shared < 6:
        raise InputError(args.labels, f"--method {args.method} needs 6 or more markers "
                         f"labelled in two cameras or more; found {shared} in {len(cameras)} "
                         "camera(s)")
    began = time.perf_counter()
    calibration = calibrator_class().calibrate(pixels, cameras, sizes)
    seconds = time.perf_counter() - began
    problem = loader_problem(calibration)
    if problem is None and calibration.names != cameras:
        problem = (f"the calibrator returned cameras {calibration.names}, not the labelled "
                   f"{cameras}")
    if problem is not None:
        report = CalibrationReport(args.method, [], float("nan"), seconds)
        return calibration, report, [problem]
    xyz, _, used = triangulate_pixels(calibration, pixels)
    reports, errors = [], []
    for c, cam in enumerate(calibration.cameras):
        mine = used[:, c]
        error = np.linalg.norm(cam.project(xyz[mine]) - pixels[c, mine], axis=1)
        reports.append(camera_report(cam.name, sizes[c], pixels[c, mine], error,
                                     int(mine.sum()), int(seen[c].sum() - mine.sum())))
        errors.append(error)
    every = np.concatenate(errors)
    rms = float(np.sqrt(np.mean(every**2))) if len(every) else float("nan")
    report = CalibrationReport(args.method, reports, rms, seconds,
                               notes=[f"{len(names)} markers labelled"])
    problems = []
    if (problem := in_front_problem(calibration, xyz, used.T)) is not None:
        problems.append(problem)
    limit = rms_limit_px(_max_residual_px(args))
    if not rms <= limit:
        problems.append(f"the labelled markers reproject {rms:.2f} px RMS from where they were "
                        f"seen (more than {limit:g} px)")
    return calibration, report, problems


def _run_chessboard(args: argparse.Namespace):
    from openmocap.calibration.chessboard import calibrate_chessboard, parse_board

    board = parse_board(args.board)
    take = _open(args.take)
    frames = {name: _frames(take, name, args.frames) for name in take.cameras}
    with _Bar(args.quiet, "chessboard", "camera", total=len(frames)) as bar:
        return calibrate_chessboard(frames, board, args.square, progress=bar.step)


def _open(path: Path):  # -> Take
    from openmocap.take import open_take

    return open_take(path)


def _frames(take, name: str, limit: int | None) -> Iterator[np.ndarray]:  # noqa: ANN001
    """The images of one camera of a take, in order, the first ``limit`` of them."""
    from openmocap.cameras.playback import PlaybackCamera

    camera = PlaybackCamera(take, name, limit)
    camera.open()
    try:
        while (frame := camera.grab()) is not None:
            yield frame.image
    finally:
        camera.close()


def detect_take_pois(
    take,  # noqa: ANN001 - a Take, or its folder
    settings=None,  # noqa: ANN001 - DetectionSettings
    *,
    frames: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> tuple[list[str], list[tuple[int, int]], list[list[np.ndarray]]]:
    """Detect the POIs of every frame of every camera of a take folder.

    Returns the camera names, their image sizes (width, height) and
    ``pois[c][f]`` ``(n, 2)`` px. ``progress(frames)`` is called after each frame.
    """
    from openmocap.tracking.threshold import ThresholdDetector

    if isinstance(take, str | Path):
        take = _open(Path(take))
    detector = ThresholdDetector(settings)
    sizes, pois = [], []
    for name in take.cameras:
        per_frame = []
        size = None
        for image in _frames(take, name, frames):
            per_frame.append(detector.detect(image).xy)
            size = (image.shape[1], image.shape[0])
            if progress is not None:
                progress(1)
        sizes.append(size)
        pois.append(per_frame)
    return list(take.cameras), sizes, pois


class _Bar:
    """The command line's progress bar (:class:`openmocap.cli._progress`: on a terminal only,
    its clock starting with the first unit done), or nothing with ``quiet``, feeding the
    progress callbacks."""

    def __init__(self, quiet: bool, what: str, unit: str, total: int | None = None) -> None:
        self.bar = None
        if not quiet:
            from openmocap.cli import _progress

            self.bar = _progress(what, unit, total)

    def __enter__(self) -> _Bar:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.close()

    def count(self, n: int) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def step(self) -> None:
        self.count(1)

    def fraction(self, done: float) -> bool:
        """A :data:`~openmocap.calibration.report.Progress` callback; never cancels."""
        if self.bar is not None:
            self.bar.set(round(100 * done))
        return False
