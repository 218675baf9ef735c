"""The ``openmocap`` command (SPEC section 5)."""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from openmocap.errors import InputError

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        return _gui(args)
    try:
        return int(args.func(args) or EXIT_OK)
    except InputError as err:
        print(f"openmocap: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as err:
        where = err.filename or "output"
        print(f"openmocap: error: {where}: {err.strerror or err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("openmocap: interrupted", file=sys.stderr)
        return 130


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="openmocap", description="Optical marker-based motion capture."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    render = sub.add_parser("render", help="write a synthetic take with its ground truth")
    render.add_argument("out", type=Path, metavar="OUT", help="take folder to create")
    render.add_argument("--cameras", type=int, default=4, help="number of cameras (default 4)")
    render.add_argument("--frames", type=int, default=None, help="frames to render (default all)")
    render.add_argument("--rate", type=float, default=100.0, help="frame rate, Hz (default 100)")
    render.add_argument("--motion", type=Path, default=None,
                        help="BVH, C3D or TRC motion (default: the packaged CMU walk)")
    render.add_argument("--seed", type=int, default=0, help="random seed for the rig and noise")
    render.add_argument("--no-clutter", action="store_true", help="no reflections or hot pixels")
    render.add_argument("--no-occlusion", action="store_true", help="markers never hidden")
    render.add_argument("--force", action="store_true", help="replace OUT if it exists")
    render.add_argument("--quiet", action="store_true", help="no progress output")
    render.set_defaults(func=_render)

    process = sub.add_parser("process", help="detect, track and reconstruct a take")
    process.add_argument("take", type=Path, metavar="TAKE", help="take folder (SPEC section 1)")
    process.add_argument("-o", "--output", type=Path, default=None,
                         help="output file (default TAKE.trc beside the take)")
    process.add_argument("--calibration", type=Path, default=None,
                         help="calibration.toml (default: the take's)")
    process.add_argument("--labels", type=Path, default=None,
                         help="labels.toml (default: the take's)")
    process.add_argument("--skeleton", type=Path, default=None,
                         help="BVH whose joint names the labels must use")
    process.add_argument("--names", type=Path, default=None,
                         help="names file (one per line) the labels must use")
    process.add_argument("--format", default="trc", help="output format (default trc)")
    process.add_argument("--rate", type=float, default=None, help="override the take's rate, Hz")
    process.add_argument("--frames", type=int, default=None, help="process only the first N")
    _settings_arguments(process)
    process.add_argument("--quiet", action="store_true", help="no progress output")
    process.set_defaults(func=_process)

    demo = sub.add_parser("demo", help="render a take to a temporary folder and process it")
    demo.add_argument("--cameras", type=int, default=4)
    demo.add_argument("--frames", type=int, default=300)
    demo.add_argument("--keep", type=Path, default=None, help="keep the take in this folder")
    demo.add_argument("--quiet", action="store_true")
    demo.set_defaults(func=_demo)
    return parser


def _settings_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("settings (override --settings and --preset)")
    group.add_argument("--settings", type=Path, default=None, help="settings TOML file")
    group.add_argument("--preset", default=None, help="'default' or 'thesis' (the original's)")
    group.add_argument("--threshold", type=int, help="intensity threshold 0-255")
    group.add_argument("--min-area", type=float, help="minimum blob area, %% of the image")
    group.add_argument("--max-area", type=float, help="maximum blob area, %% of the image")
    group.add_argument("--centroid", choices=["weighted", "binary"])
    group.add_argument("--alpha", type=float, help="alpha-beta tracker alpha")
    group.add_argument("--beta", type=float, help="alpha-beta tracker beta")
    group.add_argument("--gate", type=float, help="tracker gate, %% of the image diagonal")
    group.add_argument("--max-residual", type=float, help="drop markers above this, pixels")
    group.add_argument("--detector", help="detector: built-in, entry point or module:Class")
    group.add_argument("--tracker", help="2D tracker: built-in, entry point or module:Class")
    group.add_argument("--reconstructor", help="reconstructor: built-in, entry point or module:Class")


def settings_from_args(args: argparse.Namespace):  # -> Settings
    from openmocap.settings import Settings, preset

    settings = preset(args.preset) if args.preset else Settings()
    if args.settings is not None:
        loaded = Settings.load(args.settings)
        if args.preset:
            loaded_dict = loaded.to_dict()
            settings.update(loaded_dict, str(args.settings))
        else:
            settings = loaded
    flags = {
        ("detection", "threshold"): args.threshold,
        ("detection", "min_area_pct"): args.min_area,
        ("detection", "max_area_pct"): args.max_area,
        ("detection", "centroid"): args.centroid,
        ("tracking", "alpha"): args.alpha,
        ("tracking", "beta"): args.beta,
        ("tracking", "gate_pct"): args.gate,
        ("reconstruction", "max_residual_px"): args.max_residual,
        ("plugins", "detector"): args.detector,
        ("plugins", "tracker"): args.tracker,
        ("plugins", "reconstructor"): args.reconstructor,
    }
    overrides: dict[str, dict[str, object]] = {}
    for (section, key), value in flags.items():
        if value is not None:
            overrides.setdefault(section, {})[key] = value
    settings.update(overrides, "command line")
    return settings


def _render(args: argparse.Namespace) -> int:
    from openmocap.synthetic.take import render_take

    if args.cameras < 1:
        raise InputError("--cameras", f"must be at least 1, got {args.cameras}")
    if args.frames is not None and args.frames < 1:
        raise InputError("--frames", f"must be at least 1, got {args.frames}")
    if args.out.exists() and not args.force:
        raise InputError(args.out, "already exists (use --force to replace it)")
    progress = None if args.quiet else _progress("render", "frame")
    path = render_take(
        args.out,
        motion=args.motion,
        n_cameras=args.cameras,
        n_frames=args.frames,
        rate=args.rate,
        seed=args.seed,
        clutter=not args.no_clutter,
        occlusion=not args.no_occlusion,
        progress=progress,
    )
    if progress is not None:
        progress.close()
    if not args.quiet:
        print(f"wrote {path}", file=sys.stderr)
    return EXIT_OK


def default_output(take_path: Path, suffix: str) -> Path:
    """``TAKE.trc`` beside the take folder."""
    take_path = Path(take_path).resolve()
    return take_path.with_name(take_path.name + suffix)


def _process(args: argparse.Namespace) -> int:
    from openmocap.calibration.io import load_calibration
    from openmocap.cameras.playback import PlaybackCamera
    from openmocap.core import Core
    from openmocap.labels.labels_file import label_names, read_labels
    from openmocap.plugins import load_class
    from openmocap.take import open_take

    settings = settings_from_args(args)
    take = open_take(args.take, args.rate)
    if args.frames is not None and args.frames < 1:
        raise InputError("--frames", f"must be at least 1, got {args.frames}")
    calibration_path = args.calibration or take.calibration_path
    if not calibration_path.exists():
        raise InputError(calibration_path, "calibration file not found (give --calibration)")
    calibration = load_calibration(calibration_path)
    labels_path = args.labels or take.labels_path
    if not labels_path.exists():
        raise InputError(
            labels_path,
            "no labels: reconstructing unlabelled markers needs cross-camera correspondence, "
            "which this version lacks (give --labels)",
        )
    labels = read_labels(labels_path)
    _check_label_names(args, label_names(labels))
    writer_class = load_class("writer", args.format, "--format")
    output = args.output or default_output(take.path, writer_class.suffix)
    if not output.parent.is_dir():
        raise InputError(output, "output folder does not exist")
    cameras = [PlaybackCamera(take, name, args.frames) for name in take.cameras]
    core = Core(cameras, calibration, labels, settings, str(calibration_path), str(labels_path))
    writer = writer_class(output, core.names, take.rate, calibration.units)
    progress = None if args.quiet else _progress("process", "frame", total=len(cameras[0]))
    on_frame = None if progress is None else (lambda i, m, r: progress.update(1))
    try:
        summary = core.run([writer], on_frame)
    finally:
        if progress is not None:
            progress.close()
    if not args.quiet:
        decode = sum(c.decode_seconds for c in cameras)
        print(
            f"wrote {output}: {summary.frames} frames, {len(summary.names)} markers, "
            f"{summary.frames * len(cameras) / summary.seconds:.0f} camera-frames/s "
            f"({decode:.1f} s of it decoding)",
            file=sys.stderr,
        )
    return EXIT_OK


def _check_label_names(args: argparse.Namespace, names: list[str]) -> None:
    allowed: list[str] | None = None
    source = None
    if args.skeleton is not None:
        from openmocap.labels.bvh import read_bvh

        allowed, source = read_bvh(args.skeleton).skeleton.names, args.skeleton
    elif args.names is not None:
        from openmocap.labels.names import read_names

        allowed, source = read_names(args.names), args.names
    if allowed is None:
        return
    unknown = [n for n in names if n not in allowed]
    if unknown:
        raise InputError(args.labels or "labels", f"label {unknown[0]!r} is not a name in {source}")


def _demo(args: argparse.Namespace) -> int:
    from openmocap.evaluation import evaluate_take

    with tempfile.TemporaryDirectory() as tmp:
        take = args.keep or Path(tmp) / "demo_take"
        quiet = ["--quiet"] if args.quiet else []
        status = main(["render", str(take), "--cameras", str(args.cameras),
                       "--frames", str(args.frames), "--force", *quiet])
        if status:
            return status
        output = take.with_name(take.name + ".trc")
        status = main(["process", str(take), "-o", str(output), *quiet])
        if status:
            return status
        report = evaluate_take(take, output)
        print(report.summary())
    return EXIT_OK


def _gui(args: argparse.Namespace) -> int:
    print(
        "openmocap: the desktop application is not built yet; try 'openmocap demo' "
        "or 'openmocap --help'",
        file=sys.stderr,
    )
    return EXIT_FAILED


class _progress:
    """A tqdm bar on stderr that also serves as a render progress callback."""

    def __init__(self, what: str, unit: str, total: int | None = None) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc=what, unit=unit, file=sys.stderr, leave=False)

    def __call__(self, done: int, total: int) -> None:
        self.bar.total = total
        self.bar.n = done
        self.bar.refresh()

    def update(self, n: int) -> None:
        self.bar.update(n)

    def close(self) -> None:
        self.bar.close()


if __name__ == "__main__":
    sys.exit(main())
