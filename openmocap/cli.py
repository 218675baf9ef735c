"""The ``openmocap`` command (SPEC section 5)."""

from __future__ import annotations

import argparse
import importlib
import sys
import tempfile
import threading
from collections.abc import Sequence
from pathlib import Path

from openmocap.errors import InputError, UnusableResult

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_UNUSABLE = 0, 1, 2, 3
SLOW_START_S = 5.0
"""Seconds without progress after which a progress bar explains the wait (compilation)."""

COMMAND_MODULES: tuple[str, ...] = (
    "openmocap.capture_command", "openmocap.calibration.command", "openmocap.batch_command",
    "openmocap.labels.model_command", "openmocap.repair_command", "openmocap.take_command",
    "openmocap.bodies.command", "openmocap.output.natnet.command",
)
"""Modules that add a subcommand: each has ``add_parser(subparsers)``, which sets
``func`` (taking the parsed arguments, returning an exit status) as a default."""


def main(argv: Sequence[str] | None = None) -> int:
    from openmocap.console import exit_now, finished, interrupts, say, settle

    with interrupts(program=argv is None):  # Ctrl-C from the start: exit 130, one line
        try:
            args = build_parser().parse_args(argv)
            _quiet_opencv()
            if args.command is not None:
                status = int(args.func(args) or EXIT_OK)
                finished()
                return status
        except InputError as err:
            say(f"openmocap: error: {err}")
            return EXIT_BAD_INPUT
        except UnusableResult as err:
            say(f"openmocap: warning: {err}")
            return EXIT_UNUSABLE
        except OSError as err:
            where = err.filename or "output"
            say(f"openmocap: error: {where}: {err.strerror or err}")
            return EXIT_BAD_INPUT
        except KeyboardInterrupt:
            say("openmocap: interrupted")
            settle()
            if argv is None:  # the openmocap program itself: no native teardown after this
                exit_now(130)
            return 130
    with interrupts():  # the window's own Ctrl-C, as before
        return _gui(args)


def _quiet_opencv() -> None:
    """OpenCV logs decoder complaints to stderr; our own one-line errors say it better."""
    import cv2

    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="openmocap", description="Optical marker-based motion capture."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    render = sub.add_parser("render", help="write a synthetic take with its ground truth")
    render.add_argument("out", type=Path, metavar="OUT", help="take folder to create")
    render.add_argument("--cameras", type=int, default=None,
                        help="number of cameras (default 4; 6 with --bodies)")
    render.add_argument("--frames", type=int, default=None, help="frames to render (default all)")
    render.add_argument("--rate", type=float, default=100.0, help="frame rate, Hz (default 100)")
    render.add_argument("--motion", type=Path, default=None,
                        help="BVH, C3D or TRC motion (default: the packaged CMU walk)")
    render.add_argument("--seed", type=int, default=0, help="random seed for the rig and noise")
    render.add_argument("--speed", type=float, default=1.0,
                        help="play the motion this many times as fast (default 1)")
    render.add_argument("--no-clutter", action="store_true", help="no reflections or hot pixels")
    render.add_argument("--no-occlusion", action="store_true", help="markers never hidden")
    render.add_argument("--bodies", type=int, default=None, metavar="N",
                        help="N similar 4-marker rigid bodies flying through a 3 x 3 x 2 m "
                        "volume instead of a motion (default frames 1000, cameras 6)")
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
    process.add_argument("--format", default="trc",
                         help="output format: trc (default), c3d, csv, or bvh (needs --skeleton)")
    process.add_argument("--rate", type=float, default=None, help="override the take's rate, Hz")
    process.add_argument("--frames", type=int, default=None, help="process only the first N")
    process.add_argument("--no-labels", action="store_true",
                         help="ignore the take's labels.toml (tracks mode: name nothing)")
    process.add_argument("--mode", choices=["tracks", "labelled"], default=None,
                         help="tracks: match POIs across cameras and track in 3D (default; "
                         "labels optional); labelled: the original's per-camera 2D tracking "
                         "of the labels")
    process.add_argument("--template", type=Path, default=None,
                         help="name the markers from a template: a static TRC, one frame of "
                         "a labelled TRC/C3D, or a BVH skeleton's rest pose")
    process.add_argument("--template-frame", type=int, default=None,
                         help="the template's frame (default: the one with most markers)")
    process.add_argument("--fill-gaps", type=int, default=None, metavar="N",
                         help="fill gaps of up to N frames (rigid, pattern or spline fill); "
                         "the filled ones are listed in OUTPUT.filled.csv")
    process.add_argument("--model", type=Path, default=None,
                         help="marker-set model (`openmocap model learn`) that names the "
                         "markers, with or without labels")
    process.add_argument("--unnamed", choices=["keep", "drop"], default="keep",
                         help="markers no label or model names: keep as M001... (default) "
                         "or leave out")
    process.add_argument("--force", action="store_true",
                         help="write the output even when (almost) nothing was reconstructed "
                         "(the exit status is still 3)")
    process.add_argument("--bodies", type=Path, default=None, metavar="FILE",
                         help="bodies.toml: solve the rigid bodies, write OUTPUT.bodies.csv "
                         "and name their markers")
    process.add_argument("--body-smoothing", type=float, default=None, metavar="S",
                         help="smooth the bodies' poses over S seconds each side (default "
                         "0.05; 0: the per-frame poses, as streamed live)")
    _settings_arguments(process)
    process.add_argument("--quiet", action="store_true", help="no progress output")
    process.set_defaults(func=_process)

    demo = sub.add_parser("demo", help="render a take to a temporary folder and process it")
    demo.add_argument("--cameras", type=int, default=4)
    demo.add_argument("--frames", type=int, default=300)
    demo.add_argument("--keep", type=Path, default=None, help="keep the take in this folder")
    demo.add_argument("--quiet", action="store_true")
    demo.set_defaults(func=_demo)

    for module in COMMAND_MODULES:
        importlib.import_module(module).add_parser(sub)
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
    group.add_argument("--reconstructor",
                       help="reconstructor: built-in, entry point or module:Class")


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

    if args.cameras is None:
        args.cameras = 6 if args.bodies is not None else 4
    if args.cameras < 1:
        raise InputError("--cameras", f"must be at least 1, got {args.cameras}")
    if args.frames is not None and args.frames < 1:
        raise InputError("--frames", f"must be at least 1, got {args.frames}")
    if args.out.exists() and not args.force:
        raise InputError(args.out, "already exists (use --force to replace it)")
    progress = None if args.quiet else _progress("render", "frame")
    if args.bodies is not None:
        return _render_bodies(args, progress)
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
        overwrite=args.force,
        speed=args.speed,
    )
    if progress is not None:
        progress.close()
    if args.frames is not None:
        from openmocap.take import open_take

        made = open_take(path).n_frames
        if made < args.frames:
            print(f"openmocap: warning: --frames {args.frames}: the motion lasts {made} frames "
                  f"at {args.rate:g} Hz and speed {args.speed:g}; rendered {made}",
                  file=sys.stderr)
    if not args.quiet:
        print(f"wrote {path}", file=sys.stderr)
    return EXIT_OK


def _render_bodies(args: argparse.Namespace, progress) -> int:
    from openmocap.synthetic.bodies import render_body_take

    if args.bodies < 1:
        raise InputError("--bodies", f"must be at least 1, got {args.bodies}")
    if args.motion is not None:
        raise InputError("--bodies", "cannot be given with --motion")
    path, _ = render_body_take(args.out, args.bodies, args.frames or 1000, args.cameras, args.rate,
                               args.seed, args.speed, not args.no_clutter,
                               not args.no_occlusion, progress, args.force)
    if progress is not None:
        progress.close()
    if not args.quiet:
        print(f"wrote {path} ({args.bodies} bodies; truth in ground_truth_bodies.npz and "
              "true_bodies.toml)", file=sys.stderr)
    return EXIT_OK


def _process(args: argparse.Namespace) -> int:
    from openmocap.console import finished
    from openmocap.processing import process_take

    skeleton = _skeleton(args)
    settings = settings_from_args(args)
    if args.mode is not None:
        settings.update({"reconstruction": {"mode": args.mode}}, "--mode")
    progress = None if args.quiet else _progress("process", "frame")
    try:
        result = process_take(
            args.take,
            args.output,
            calibration=args.calibration,
            labels=args.labels,
            settings=settings,
            fmt=args.format,
            n_frames=args.frames,
            rate=args.rate,
            allowed_names=_allowed_names(args, skeleton),
            on_frame=progress,
            skeleton=skeleton,
            template=args.template,
            template_frame=args.template_frame,
            fill_gaps=args.fill_gaps,
            use_labels=not args.no_labels,
            model=args.model,
            unnamed=args.unnamed,
            force=args.force,
            bodies=args.bodies,
            body_smoothing=args.body_smoothing,
        )
        finished()  # the file is in place: a Ctrl-C now would only misreport it
    finally:
        if progress is not None:
            progress.close()
    for warning in result.warnings:
        print(f"openmocap: warning: {warning}", file=sys.stderr)
    if not args.quiet:
        summary = result.summary
        print(
            f"wrote {result.output}: {summary.frames} frames, {len(summary.names)} markers, "
            f"{result.camera_frames_per_second:.0f} camera-frames/s "
            f"({result.decode_seconds:.1f} s of it decoding)",
            file=sys.stderr,
        )
    if result.unusable is not None:
        print(f"openmocap: warning: {result.unusable}", file=sys.stderr)
        return EXIT_UNUSABLE
    return EXIT_OK


def _skeleton(args: argparse.Namespace):  # -> Skeleton | None
    if args.skeleton is None:
        return None
    from openmocap.labels.bvh import read_bvh

    return read_bvh(args.skeleton).skeleton


def _allowed_names(args: argparse.Namespace, skeleton=None) -> tuple[list[str], str] | None:
    if args.skeleton is not None:
        skeleton = skeleton if skeleton is not None else _skeleton(args)
        return skeleton.names, str(args.skeleton)
    if args.names is not None:
        from openmocap.labels.names import read_names

        return read_names(args.names), str(args.names)
    return None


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
        print(f"3D tracks (the default):\n  {evaluate_take(take, output).summary()}")
        # The original's way, for comparison.
        original = take.with_name(take.name + "_labelled.trc")
        status = main(["process", str(take), "-o", str(original), "--mode", "labelled", *quiet])
        if status:
            return status
        print("per-camera 2D tracking (the original's):\n  "
              f"{evaluate_take(take, original).summary()}")
    return EXIT_OK


def _gui(args: argparse.Namespace) -> int:
    """The desktop application, on the synthetic rig when no camera is attached."""
    from openmocap.gui.app import run

    return run()


class _progress:
    """A tqdm bar on stderr that also serves as a render progress callback.

    Progress output goes to a terminal only (SPEC section 5): when stderr is not one
    (a file, a pipe) there is no bar and no notice at all. On a terminal, if nothing has
    moved after :data:`SLOW_START_S`, it says why, once per run: the first run after
    installing compiles the numeric kernels. The bar's clock (its rate and ETA) starts
    when the first unit of work is done, so the wait before it promises nothing.
    """

    noted = False
    """The compile notice has been shown in this process."""

    def __init__(self, what: str, unit: str, total: int | None = None) -> None:
        from tqdm import tqdm

        from openmocap.console import is_terminal

        self.on_terminal = is_terminal(sys.stderr)
        self.bar = tqdm(total=total, desc=what, unit=unit, file=sys.stderr, leave=False,
                        disable=not self.on_terminal)
        self.n = 0
        """Units done (kept here too: a disabled tqdm counts nothing)."""
        self._note: threading.Timer | None = None
        if self.on_terminal and not _progress.noted:
            self._note = threading.Timer(SLOW_START_S, self._slow_start)
            self._note.daemon = True
            self._note.start()

    def _slow_start(self) -> None:
        if self.on_terminal and self.n == 0 and not _progress.noted:
            _progress.noted = True
            self.bar.write("openmocap: starting (the first run after installing compiles the "
                           "numeric kernels: about a minute, once)", file=sys.stderr)

    def __call__(self, done: int, total: int) -> None:
        self.bar.total = total
        self.update(done - self.n)

    def set(self, done: int) -> None:
        """Move the bar to ``done`` units."""
        self.update(done - self.n)

    def update(self, n: int) -> None:
        """``n`` more units done."""
        if n <= 0:
            return
        if self._note is not None:
            self._note.cancel()
        if self.n == 0 and self.on_terminal:
            # The first unit may have waited for compilation: start the clock now, counting
            # it as done before the start, so the rate and ETA come from real work.
            self.bar.reset(total=self.bar.total)
            self.bar.initial = self.bar.n = self.bar.last_print_n = n
            self.bar.refresh()
        else:
            self.bar.update(n)
        self.n += n

    def close(self) -> None:
        if self._note is not None:
            self._note.cancel()
        self.bar.close()



if __name__ == "__main__":
    sys.exit(main())
