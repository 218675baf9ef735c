"""``openmocap capture`` (record a take from live cameras) and ``openmocap v100-probe``."""

from __future__ import annotations

import argparse
import contextlib
import shutil
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from openmocap import console
from openmocap.cameras.base import Camera
from openmocap.errors import InputError, UnusableResult

if TYPE_CHECKING:
    from openmocap.settings import Settings

EXIT_OK, EXIT_FAILED = 0, 1
SOURCES = "synthetic | v100 | opencv:N | module:Class (a camera plug-in)"


def _hex(text: str) -> int:
    try:
        return int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r} (e.g. 0x0125)") from None


def _size(text: str) -> tuple[int, int]:
    width, _, height = text.lower().partition("x")
    if not (width.isdigit() and height.isdigit()):
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}")
    return int(width), int(height)


def _floor(args: argparse.Namespace, settings: Settings) -> int | None:
    """The sparse frames' floor: ``--floor``, else :func:`default_floor` of the threshold."""
    if args.format != "sparse":
        if args.floor is not None:
            raise InputError("--floor", f"is for --format sparse, not {args.format}")
        return None
    from openmocap.cameras.sparse import check_floor, default_floor

    threshold = int(settings.detection.threshold)
    if args.floor is None:
        return default_floor(threshold)
    floor = check_floor(args.floor)
    if floor > threshold + 1 and not args.no_live:
        raise InputError("--floor", f"{floor} is above the detection threshold ({threshold}) + 1:"
                         " the live pipeline would miss the pixels between (lower it, or "
                         "--no-live)")
    return floor


def add_parser(subparsers: Any) -> None:
    """Add ``capture`` and ``v100-probe`` to the ``openmocap`` command."""
    capture = subparsers.add_parser(
        "capture", help="record a take from live cameras, headless",
        description="Record a take (SPEC section 1) from live cameras, with a live TRC beside "
                    "it when the calibration and labels are known. Ctrl-C stops and finishes "
                    "the files.")
    capture.add_argument("-o", "--output", type=Path, default=None, metavar="TAKE",
                         help="take folder to create (must not exist, or be empty; default "
                              "take-YYYYMMDD-HHMMSS here)")
    capture.add_argument("--source", action="append", default=None, metavar="SOURCE",
                         help=f"camera source, repeatable: {SOURCES} (default synthetic)")
    capture.add_argument("--cameras", type=int, default=None,
                         help="synthetic: cameras in the rig (default 4); v100: how many to "
                              "use (default all found)")
    capture.add_argument("--duration", type=float, default=None,
                         help="seconds to record (default: until Ctrl-C)")
    capture.add_argument("--frames", type=int, default=None, help="frames to record")
    capture.add_argument("--rate", type=float, default=None,
                         help="frame rate, Hz (synthetic default 100; others: the cameras')")
    capture.add_argument("--format", choices=("sparse", "png", "ffv1"), default="sparse",
                         help="sparse frames (default: the runs of pixels at or above "
                              "--floor, SPARSE-FRAMES.md), PNG folders or FFV1 video per "
                              "camera")
    capture.add_argument("--floor", type=int, default=None,
                         help="sparse: the lowest pixel value kept, 1-255 (default: half the "
                              "detection threshold, so the take reprocesses exactly at any "
                              "threshold from floor - 1 up)")
    capture.add_argument("--png-compression", type=int, default=0,
                         help="PNG zlib level 0-9 (default 0: fastest, largest)")
    capture.add_argument("--buffer-mb", type=float, default=1024,
                         help="memory for frames waiting for the disk (default 1024 MB)")
    capture.add_argument("--writer-threads", type=int, default=2)
    capture.add_argument("--calibration", type=Path, default=None,
                         help="calibration.toml of real cameras (for the live TRC)")
    capture.add_argument("--labels", type=Path, default=None,
                         help="labels.toml of real cameras' frame 0 (names the live markers)")
    capture.add_argument("--trc", type=Path, default=None,
                         help="live TRC file (default TAKE.trc beside the take)")
    capture.add_argument("--no-live", action="store_true",
                         help="record only: no live detection, tracking or TRC")
    capture.add_argument("--settings", type=Path, default=None, help="settings TOML file")
    capture.add_argument("--preset", default=None, help="'default' or 'thesis'")
    capture.add_argument("--seed", type=int, default=0, help="synthetic: rig and noise seed")
    capture.add_argument("--size", type=_size, default=None, metavar="WxH",
                         help="opencv: requested resolution")
    capture.add_argument("--exposure", type=float, default=None,
                         help="opencv: backend exposure units; v100: 1-480 (unverified)")
    capture.add_argument("--v100-threshold", type=int, default=None,
                         help="v100: hardware threshold 30-253")
    capture.add_argument("--v100-config", type=Path, default=None,
                         help="v100: TOML overriding the driver's unverified values")
    capture.add_argument("--product-id", type=_hex, action="append", default=None,
                         help="v100: USB product id to use, repeatable (default: any "
                              "NaturalPoint camera)")
    capture.add_argument("--quiet", action="store_true", help="no progress or summary output")
    from openmocap.output.natnet.command import add_natnet_arguments

    add_natnet_arguments(capture)  # capture --natnet: serve the live markers and bodies
    capture.set_defaults(func=run_capture)

    probe = subparsers.add_parser(
        "v100-probe", help="bring-up check of NaturalPoint cameras on USB",
        description="List NaturalPoint USB devices, dump their descriptors, send the info and "
                    "status requests, try the start sequence, and log every byte both ways "
                    "to a file that the fake device can replay.")
    probe.add_argument("--log", type=Path, default=Path("v100-probe.jsonl"),
                       help="byte log to write (default v100-probe.jsonl)")
    probe.add_argument("--seconds", type=float, default=2.0,
                       help="seconds to stream after the start sequence (default 2)")
    probe.add_argument("--no-start", action="store_true", help="do not try to stream")
    probe.add_argument("--product-id", type=_hex, action="append", default=None,
                       help="only these product ids (default: every NaturalPoint device)")
    probe.add_argument("--v100-config", type=Path, default=None,
                       help="TOML overriding the driver's unverified values")
    probe.set_defaults(func=run_probe)


# capture --------------------------------------------------------------------------


def _validate(args: argparse.Namespace) -> list[str]:
    from openmocap.output.atomic import check_output
    from openmocap.recording import check_take_folder

    sources = args.source or ["synthetic"]
    for source in sources:
        if source.startswith("opencv:"):
            from openmocap.cameras.opencv import parse_index

            parse_index(source)
        elif source not in ("synthetic", "v100"):
            _plugin_camera(source)  # one line if it is none
    for flag, value in (("--duration", args.duration), ("--rate", args.rate),
                        ("--buffer-mb", args.buffer_mb)):
        if value is not None and not value > 0:
            raise InputError(flag, f"must be positive, got {value}")
    for flag, value in (("--frames", args.frames), ("--cameras", args.cameras),
                        ("--writer-threads", args.writer_threads)):
        if value is not None and value < 1:
            raise InputError(flag, f"must be at least 1, got {value}")
    if sources.count("synthetic") > 1 or sources.count("v100") > 1:
        raise InputError("--source", "give synthetic or v100 once (use --cameras for more)")
    if "synthetic" in sources and len(sources) > 1:
        raise InputError("--source", "synthetic cameras cannot be mixed with real ones")
    devices = [s for s in sources if s in ("synthetic", "v100") or s.startswith("opencv:")]
    if len(set(devices)) != len(devices):  # a plug-in's source may repeat: one camera each
        raise InputError("--source", "the same camera is given twice")
    if args.labels is not None and args.calibration is None:
        raise InputError("--labels", "labels need the rig's --calibration too")
    if "synthetic" in sources and (args.labels or args.calibration):
        raise InputError("--calibration" if args.calibration else "--labels",
                         "the synthetic rig uses its own (true) calibration and labels")
    if args.output is None:
        args.output = Path(time.strftime("take-%Y%m%d-%H%M%S"))
    check_take_folder(args.output)
    out = Path(args.output).resolve()
    check_output(args.trc or out.with_name(out.name + ".trc"))  # the live TRC, before any frame
    return sources


def _settings(args: argparse.Namespace):  # -> Settings
    from openmocap.settings import Settings, preset

    settings = preset(args.preset) if args.preset else Settings()
    if args.settings is not None:
        loaded = Settings.load(args.settings)
        if args.preset:
            settings.update(loaded.to_dict(), str(args.settings))
        else:
            settings = loaded
    return settings


class _Rig:
    """The cameras of a capture, and what is known about them."""

    def __init__(self) -> None:
        self.cameras: list[Camera] = []
        self.calibration = None
        self.labels = None
        self.mode = "time"

    def close(self) -> None:
        for camera in self.cameras:
            with contextlib.suppress(Exception):
                camera.close()


def _open_rig(args: argparse.Namespace, sources: list[str], epoch: float) -> _Rig:
    rig = _Rig()
    try:
        if sources == ["synthetic"]:
            from openmocap.cameras.synthetic import synthetic_rig_cameras
            from openmocap.synthetic.take import first_frame_labels

            cameras, calibration = synthetic_rig_cameras(
                args.cameras or 4, rate=args.rate or 100.0, seed=args.seed, realtime=True)
            rig.cameras, rig.calibration = list(cameras), calibration
            for camera in cameras:  # before any films: each starts its clock when grabbed
                camera.open()
            rig.labels = first_frame_labels(cameras[0].scene)
            rig.mode = "index"
            return rig
        for source in sources:
            name = f"cam{len(rig.cameras)}"
            if source == "v100":
                rig.cameras += _open_v100(args, len(rig.cameras), epoch)
            elif not source.startswith("opencv:"):
                camera = _plugin_camera(source).from_source(
                    name, rate=args.rate, size=args.size, epoch=epoch)
                camera.open()
                rig.cameras.append(camera)
            else:
                from openmocap.cameras.opencv import OpenCVCamera, parse_index

                camera = OpenCVCamera(parse_index(source), name=name, size=args.size,
                                      rate=args.rate, exposure=args.exposure, epoch=epoch)
                camera.open()
                rig.cameras.append(camera)
        if args.calibration is not None:
            from openmocap.calibration.io import load_calibration
            from openmocap.labels.labels_file import read_labels

            rig.calibration = load_calibration(args.calibration)
            rig.labels = {} if args.labels is None else read_labels(args.labels)
    except BaseException:
        rig.close()
        raise
    return rig


def _plugin_camera(source: str) -> type[Camera]:
    """The camera class a ``--source`` names (``module:Class``, ``file.py:Class`` or an
    ``openmocap.cameras`` entry point)."""
    from openmocap.plugins import load_class

    try:
        return load_class("camera", source, "--source")
    except InputError as err:
        if ":" in source:
            raise
        raise InputError("--source", f"unknown source {source!r} (sources: {SOURCES})"
                         ) from err


def _open_v100(args: argparse.Namespace, first: int, epoch: float) -> list[Camera]:
    from openmocap.cameras.v100 import V100Config, open_v100_cameras

    config = V100Config.load(args.v100_config) if args.v100_config else V100Config()
    if args.product_id:
        config.product_ids = tuple(args.product_id)
    cameras = open_v100_cameras(args.cameras, config, epoch=epoch,
                                threshold=args.v100_threshold,
                                exposure=None if args.exposure is None else int(args.exposure))
    names = [f"cam{first + k}" for k in range(len(cameras))]
    for camera, name in zip(cameras, names, strict=True):
        camera.name = name
    return cameras


@contextlib.contextmanager
def _interrupt_stops(stop: Any, say: Any) -> Iterator[None]:
    """First Ctrl-C: ``stop()`` (the files are finished); second: KeyboardInterrupt."""
    presses = []

    def handler(signum: int, frame: object) -> None:
        presses.append(signum)
        if len(presses) > 1:
            raise KeyboardInterrupt
        say("capture: stopping, finishing the files (Ctrl-C again to abort)")
        stop("Ctrl-C")

    try:
        previous = signal.signal(signal.SIGINT, handler)
    except ValueError:  # not the main thread: leave Ctrl-C alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def run_capture(args: argparse.Namespace) -> int:
    from openmocap.calibration.io import save_calibration
    from openmocap.labels.labels_file import write_labels
    from openmocap.recording import (
        SUMMARY_FILE,
        AlignedWriter,
        LiveCapture,
        TakeRecorder,
        remove_take,
        write_report,
    )

    bar: _Bar | None = None

    def say(message: str) -> None:
        """A line on stderr (above the progress bar while there is one)."""
        if args.quiet:
            return
        if bar is not None and bar.active:
            bar.write(message)
        else:
            console.say(message)

    with contextlib.suppress(ValueError, AttributeError):  # a dead pipe raises, never kills
        signal.signal(signal.SIGPIPE, signal.SIG_IGN)
    sources = _validate(args)
    settings = _settings(args)
    out: Path = args.output
    epoch = time.perf_counter()
    rig = _open_rig(args, sources, epoch)
    rate = args.rate or rig.cameras[0].rate
    rates = {round(c.rate, 3) for c in rig.cameras}
    if len(rates) > 1:
        say(f"capture: the cameras run at {sorted(rates)} Hz; grouping at {rate:g} Hz")
    live = not args.no_live and rig.calibration is not None
    if not live and not args.no_live:
        say("capture: no calibration: recording only (give --calibration, and --labels, "
            "for a live TRC)")
    if live and len(rig.cameras) < 2:
        say(f"capture: warning: {len(rig.cameras)} camera cannot triangulate: no 3D markers "
            "will be written (the frames are recorded)")
        live = False
    created = not out.exists()
    from openmocap.output.natnet.command import CaptureNatNet

    natnet = CaptureNatNet(args)
    try:
        recorder = TakeRecorder(out, {c.name: tuple(c.size) for c in rig.cameras}, rate,
                                fmt=args.format, png_compression=args.png_compression,
                                floor=_floor(args, settings),
                                buffer_bytes=int(args.buffer_mb * 2**20),
                                threads=args.writer_threads)
        bar = _bar(args, rate)
        capture = LiveCapture(rig.cameras, recorder, rate, mode=rig.mode,
                              duration=args.duration, max_frames=args.frames, live=live,
                              on_event=say,
                              on_group=None if bar is None else (lambda group: bar.update()))
        recorder.on_event = capture.event
        core = None
        if live:
            from openmocap.core import Core, warm_up

            core = Core(capture.feeds, rig.calibration, rig.labels, settings,
                        str(args.calibration or "the synthetic rig"),
                        str(args.labels or "the synthetic rig"))
            warm_up(core.settings, rig.cameras)
        natnet.open(rig.calibration, rate, live)
        recorder.open()
    except BaseException:
        natnet.close()
        rig.close()
        if bar is not None:
            bar.close()
        if created:
            remove_take(out)
        raise
    trc_path = args.trc or out.resolve().with_name(out.resolve().name + ".trc")
    live_error = None
    writer = None
    # From here on Ctrl-C stops the capture, which finishes its files.
    with _interrupt_stops(capture.stop, say):
        try:
            capture.start()
            if rig.calibration is not None:
                save_calibration(rig.calibration, out / "calibration.toml")
            if rig.labels:
                if args.labels is not None:
                    shutil.copyfile(args.labels, out / "labels.toml")
                else:
                    write_labels(out / "labels.toml", rig.labels)
            if core is not None:
                from openmocap.output.trc import TRCWriter

                writer = AlignedWriter(
                    TRCWriter(trc_path, core.names, rate, rig.calibration.units), capture.feed,
                    publish_empty=False)
                try:
                    core.run([*natnet.sinks(capture.feed), writer], keep_partial=True)
                except Exception as err:  # the recording goes on without the live pipeline
                    live_error = f"{type(err).__name__}: {err}"
                    capture.event(f"capture: the live pipeline failed ({live_error}); "
                                  "recording goes on")
            while not capture.wait(0.2):
                pass
        finally:
            report = capture.finish()
            natnet.close(say)
            if bar is not None:
                bar.close()
            write_report(out / SUMMARY_FILE, report)
    for line in report.lines():
        say(line)
    if core is not None and live_error is None and writer is not None and writer.points:
        say(f"live TRC: {trc_path}")
    for name, why in report.lost.items():
        say(f"capture: camera {name} was lost mid-capture ({why}); its frames stop at "
            f"{next(r.written for r in report.recording.cameras if r.name == name)}")
    failed = report.recording is not None and report.recording.failed
    if failed:
        return EXIT_FAILED
    if rig.calibration is not None and not args.no_live and live_error is None and (
            writer is None or not writer.points):
        cause = (f"{len(rig.cameras)} camera cannot triangulate" if len(rig.cameras) < 2
                 else "no marker was seen by 2 cameras at once: check the cameras' view, "
                      "the detection threshold and the calibration")
        raise UnusableResult(f"no 3D marker was written ({cause}); the frames are "
                             f"in {out}")
    return EXIT_OK


class _Bar:
    """A tqdm progress bar on stderr whose output failing (the terminal or the pipe gone)
    only ends the bar: the capture goes on and finishes its files."""

    def __init__(self, total: int | None) -> None:
        from tqdm import tqdm

        self._bar: Any = tqdm(total=total, desc="capture", unit="frame", file=sys.stderr,
                              leave=False, mininterval=0.5)

    def _do(self, action: Any) -> None:
        bar = self._bar
        if bar is None:
            return
        try:
            action(bar)
        except (OSError, ValueError):  # BrokenPipeError, a closed file
            self._bar = None
            console.silence(sys.stderr)

    @property
    def active(self) -> bool:
        return self._bar is not None

    def update(self) -> None:
        self._do(lambda bar: bar.update())

    def write(self, message: str) -> None:
        self._do(lambda bar: bar.write(message, file=sys.stderr))

    def close(self) -> None:
        self._do(lambda bar: bar.close())
        self._bar = None


def _bar(args: argparse.Namespace, rate: float) -> _Bar | None:
    if args.quiet or not console.is_terminal(sys.stderr):  # bars on a terminal only
        return None
    total = None
    if args.frames is not None:
        total = args.frames
    elif args.duration is not None:
        total = int(round(args.duration * rate))
    return _Bar(total)


# v100-probe -------------------------------------------------------------------------


def run_probe(args: argparse.Namespace) -> int:
    from openmocap.cameras.v100.device import V100Config, V100Device
    from openmocap.cameras.v100.transport import (
        ByteLog,
        DeviceGone,
        TransportError,
        UsbTransport,
        describe,
        device_label,
        find_devices,
        is_candidate,
    )

    config = V100Config.load(args.v100_config) if args.v100_config else V100Config()
    if args.product_id:
        config.product_ids = tuple(args.product_id)
    devices = find_devices(all_products=True)
    if args.product_id:
        devices = [d for d in devices if d.idProduct in args.product_id]
    if not devices:
        raise InputError("usb", "no NaturalPoint device (vendor 0x131d) found: is it plugged "
                                "in, and may this user open it (see the README's udev rule)?")
    print(f"{len(devices)} NaturalPoint device(s):")
    for device in devices:
        mark = "" if is_candidate(device.idProduct, config.product_ids) else \
            "  (a known head tracker or pointer: not probed; --product-id to probe it)"
        print(f"  {device_label(device)}{mark}")
    devices = [d for d in devices if is_candidate(d.idProduct, config.product_ids)]
    log = ByteLog(args.log)
    try:
        for device in devices:
            print()
            print(describe(device))
            log.note(describe(device))
            transport = UsbTransport(device, configuration=config.configuration,
                                     interface=config.interface,
                                     out_endpoint=config.out_endpoint,
                                     in_endpoint=config.in_endpoint, log=log)
            cam = V100Device(transport, config)
            try:
                _probe_one(cam, args, log)
            except (DeviceGone, TransportError, InputError) as err:
                print(f"  failed: {err}")
                log.note(f"failed: {err}")
            finally:
                cam.close()
    finally:
        log.close()
    print()
    print(f"every byte in and out is in {args.log} "
          "(replay it with openmocap.cameras.v100.fake.FakeV100.from_log)")
    return EXIT_OK


def _probe_one(cam: Any, args: argparse.Namespace, log: Any) -> None:
    """Open, probe and (unless ``--no-start``) stream one device, printing what happens."""
    from openmocap.cameras.v100.device import StreamStalled

    cam.open()
    print(f"  endpoints: OUT 0x{cam.transport.out_endpoint:02x}, "
          f"IN 0x{cam.transport.in_endpoint:02x}"
          + ("; detached a kernel driver" if cam.transport.detached else ""))
    stale = cam.flush()
    print(f"  stale input drained: {stale} bytes")
    try:
        info = cam.probe()
        print(f"  info reply ({len(info.raw)} bytes): {info.raw.hex(' ')}")
        print(f"    serial {info.serial}, rate {info.rate}, size {info.width}x{info.height}, "
              f"default threshold {info.threshold}  (offsets unverified)")
        status = cam.status
        print("  status reply: " + ("none" if status is None else
              f"{status.raw.hex(' ')} (firmware loaded {status.firmware_loaded}, "
              f"checksum 0x{status.checksum:04x}, config {status.config})"))
    except InputError as err:
        print(f"  {err}")
        log.note(str(err))
        cam.assume_ready()
    if args.no_start:
        return
    cam.configure()
    cam.start()
    print(f"  start sequence sent: {[c.hex(' ') for c in cam.config.start_commands]}; "
          f"streaming {args.seconds:g} s")
    frames, stripes, transfers = 0, 0, 0
    first = last = None
    deadline = time.perf_counter() + args.seconds
    try:
        while time.perf_counter() < deadline:
            parsed, arrival = cam.read_frames()
            transfers += 1
            for frame in parsed:
                frames += 1
                stripes += len(frame.runs)
                first = arrival if first is None else first
                last = arrival
    except StreamStalled as err:
        print(f"  {err}")
    stats = cam.parser.stats
    rate = (frames - 1) / (last - first) if frames > 1 and last > first else float("nan")
    print(f"  {frames} frames ({rate:.1f} Hz), {stripes} stripes, {stats.messages} messages, "
          f"{stats.padding} padding, {stats.corrupt} corrupt, {stats.corrupt_frames} damaged "
          f"frames, {cam.timeouts} read timeouts, {stats.bytes} bytes in {transfers} reads")
    cam.stop()
