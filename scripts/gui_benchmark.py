"""How fast the desktop application runs on the synthetic rig, under Xvfb.

    python scripts/gui_benchmark.py [--seconds 20] [--cameras 4] [--rate 100] [--no-cold]

Launches ``openmocap``'s window in fresh interpreters on a virtual display, as
a user would (with the default rig, exactly what ``openmocap`` with no
arguments runs: ``create_app()``), and prints the figures issue #5 asks for:

- start-up: seconds from launching the interpreter to the main window shown
  on screen, and to every camera window and the 3D preview drawing frames;
  once with an empty numba cache (``NUMBA_CACHE_DIR`` a new folder: a fresh
  install, every detection kernel compiled) and once with that cache filled
  (every later start);
- while capture runs (``--rate`` Hz, ``--cameras`` cameras), per second: the
  frames per second each camera's status bar label shows, the capture rate
  (frames the core processed), the frames the 3D preview drew and the new
  frames it showed, the frames the camera windows showed;
- the CPU the process and each of its threads used (of one core; the
  machine has two, shared with whatever else runs: read the load average
  printed beside the figures).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _thread_cpu() -> dict[str, float]:
    """CPU seconds of each Python thread of this process, by thread name (Linux)."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for thread in threading.enumerate():
        try:
            with open(f"/proc/self/task/{thread.native_id}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except (OSError, TypeError):
            continue
        name = "GUI (main)" if thread is threading.main_thread() else thread.name
        name = "video" if name.startswith("video-") else name
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def child(seconds: float, cameras: int, rate: float, launched: float, mode: str | None,
          startup_only: bool) -> int:
    from PySide6 import QtCore

    started = time.time()
    from openmocap.gui.app import create_app, default_settings
    from openmocap.session import synthetic_session

    settings = default_settings()
    if mode:
        settings.update({"reconstruction": {"mode": mode}}, "--mode")
    if (cameras, rate, mode) == (4, 100.0, None):
        app, window = create_app()  # what ``openmocap`` runs: the default session
    else:
        # Made as ``openmocap`` makes its session: in a background thread while Qt loads.
        app, window = create_app(lambda: synthetic_session(cameras, rate, settings=settings,
                                                           warm_up=True))
    marks: dict[str, float] = {"interpreter": started - launched,
                               "window built": time.time() - launched}

    class Exposed(QtCore.QObject):
        """Notes the first paint of the main window: it is on screen."""

        def eventFilter(self, obj, event) -> bool:  # noqa: N802 - Qt's name
            if event.type() == QtCore.QEvent.Type.Paint and "window shown" not in marks:
                marks["window shown"] = time.time() - launched
            return False

    exposed = Exposed()
    window.installEventFilter(exposed)
    state: dict = {"samples": [], "last": None}

    def frames_shown() -> bool:
        preview = window.preview
        shown = all(w.updates > 0 for w in window.camera_windows.values())
        drawn = preview is not None and (preview.gl is None or (preview.updates > 0
                                                                and preview.paints > 0))
        return shown and drawn

    def counts() -> tuple:
        preview = window.preview
        snap = window.session.snapshot(images=False, cameras=[])
        return (preview.paints if preview is not None else 0,
                preview.updates if preview is not None else 0,
                min(w.updates for w in window.camera_windows.values()),
                snap.index if snap is not None else 0)

    def sample() -> None:
        now, cpu, threads, count = time.perf_counter(), time.process_time(), _thread_cpu(), counts()
        fps = {}
        for name, label in window._status_labels.items():
            # "cam0  640×480  100.0 fps": the figure the status bar shows.
            text = label.text()
            fps[name] = float(text.split()[-2]) if text.endswith("fps") else 0.0
        last = state["last"]
        if last is not None:
            dt = now - last[0]
            state["samples"].append({
                "fps": fps,
                "drawn": (count[0] - last[3][0]) / dt,
                "shown": (count[1] - last[3][1]) / dt,
                "camera windows": (count[2] - last[3][2]) / dt,
                "capture": (count[3] - last[3][3]) / dt,
                "cpu": (cpu - last[1]) / dt,
                "threads": {k: (v - last[2].get(k, 0.0)) / dt for k, v in threads.items()},
            })
        state["last"] = (now, cpu, threads, count)

    def poll() -> None:
        if "frames shown" not in marks and frames_shown():
            marks["frames shown"] = time.time() - launched
            if startup_only:
                QtCore.QTimer.singleShot(0, finish)
            else:
                QtCore.QTimer.singleShot(3000, start_sampling)  # let it settle
            return
        QtCore.QTimer.singleShot(10, poll)

    def start_sampling() -> None:
        sample()
        timer.start()
        QtCore.QTimer.singleShot(int(seconds * 1000), finish)

    def finish() -> None:
        timer.stop()
        window.close()
        app.quit()

    timer = QtCore.QTimer()
    timer.setInterval(1000)
    timer.timeout.connect(sample)
    QtCore.QTimer.singleShot(0, poll)
    QtCore.QTimer.singleShot(int((seconds + 90) * 1000), finish)  # a safety net
    app.exec()
    print("RESULT " + json.dumps({"marks": marks, "samples": state["samples"],
                                  "mode": window.session.settings.reconstruction.mode}),
          flush=True)
    return 0


def components(frames: int) -> int:
    """CPU time of each part of the work, one at a time in one thread (so that the figures do
    not depend on the machine's load, unlike the live ones): printed per frame."""
    from PySide6 import QtWidgets

    from openmocap.cameras.synthetic import synthetic_rig_cameras
    from openmocap.core import Core
    from openmocap.gui.app import create_app, default_settings
    from openmocap.session import synthetic_session
    from openmocap.synthetic.take import first_frame_labels
    from openmocap.tracking.threshold import ThresholdDetector

    cpu = time.thread_time
    settings = default_settings()
    cameras, calibration = synthetic_rig_cameras(4, realtime=False, loop=True)
    n = cameras[0].n_frames
    for camera in cameras:
        camera.open()
    t = cpu()
    images = [camera.grab().image for _ in range(n) for camera in cameras]
    first_loop = (cpu() - t) / len(images)
    t = cpu()
    for _ in range(n):
        for camera in cameras:
            camera.grab()
    later = (cpu() - t) / len(images)
    detector = ThresholdDetector(settings.detection)
    t = cpu()
    for image in images:
        detector.detect(image)
    detect = (cpu() - t) / len(images)
    print(f"synthetic camera, per camera frame: {1e3 * first_loop:.3f} ms on the motion's first "
          f"loop, {1e3 * later:.3f} ms on later loops ({n} frames a loop)")
    print(f"detection, per camera frame: {1e3 * detect:.3f} ms")
    # The whole pipeline (render, detect, track, reconstruct), all its threads, on the cameras
    # above (their marker light kept: later loops).
    labels = first_frame_labels(cameras[0].scene)
    for _ in range(2):  # the first run compiles or loads the kernels
        core = Core(cameras, calibration, labels, settings)

        def on_frame(i: int, markers, views, core: Core = core) -> None:  # noqa: ANN001
            if i + 1 >= n:
                core.stop()
        t = time.process_time()
        summary = core.run([], on_frame)
        whole = (time.process_time() - t) / summary.frames
    print(f"pipeline, per frame of {len(cameras)} cameras (every thread, rendering on later "
          f"loops included): {1e3 * whole:.2f} ms")

    session = synthetic_session(4, settings=settings)
    app, window = create_app(session)
    app.processEvents()
    end = time.monotonic() + 60
    while (window.preview is None or window.session.snapshot(images=False) is None
           or any(w.state is None for w in window.camera_windows.values())):
        app.processEvents()
        time.sleep(0.01)
        if time.monotonic() > end:
            raise RuntimeError("the window showed no frame in 60 s")
    window.session.pause()  # the capture threads idle: the process's CPU is the display's
    for timer in (window.display_timer, getattr(window, "camera_timer", None)):
        if timer is not None:
            timer.stop()
    snapshot = window.session.snapshot()
    QtWidgets.QApplication.processEvents()
    views = list(window.camera_windows.values())
    t = time.process_time()
    for _ in range(frames):
        for view, state in zip(views, snapshot.cameras, strict=True):
            view.show_state(state)
            view.view.viewport().repaint()
    camera_window = (time.process_time() - t) / (frames * len(views))
    preview = window.preview
    t = time.process_time()
    for _ in range(frames):
        painted = preview.paints
        preview.show_snapshot(snapshot)
        if preview.gl is None:
            continue
        preview.gl.update()
        while preview.paints == painted:
            app.processEvents()
            time.sleep(0.0005)
    preview_cost = (time.process_time() - t) / frames
    print(f"camera window, per frame shown (image, POIs, labels, gates): "
          f"{1e3 * camera_window:.2f} ms")
    print(f"3D preview, per frame drawn: {1e3 * preview_cost:.2f} ms")
    print(f"so, per second at {cameras[0].rate:g} Hz: capture {100 * cameras[0].rate * whole:.0f}% "
          f"of a core, display {100 * (4 * 15 * camera_window + 30 * preview_cost):.0f}% "
          f"(4 windows at 15 Hz, the 3D preview at 30 Hz)")
    window.close()
    return 0


def launch(args: argparse.Namespace, env: dict[str, str], startup_only: bool) -> dict:
    launched = time.time()
    done = subprocess.run(
        [sys.executable, __file__, "--child", "--seconds", str(args.seconds),
         "--cameras", str(args.cameras), "--rate", str(args.rate), "--launched", repr(launched)]
        + (["--mode", args.mode] if args.mode else [])
        + (["--startup-only"] if startup_only else []),
        env=env, timeout=args.seconds + 240, stdout=subprocess.PIPE, text=True,
    )
    lines = [line for line in done.stdout.splitlines() if line.startswith("RESULT ")]
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"the application exited with status {done.returncode}:\n"
                           f"{done.stdout[-2000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def _startup(what: str, marks: dict) -> str:
    keys = ("interpreter", "window built", "window shown", "frames shown")
    return f"{what:<22}" + "  ".join(f"{k} {marks[k]:5.2f} s" for k in keys if k in marks)


def report(cold: dict | None, warm: dict, args: argparse.Namespace) -> None:
    samples = warm["samples"]
    if not samples:
        raise RuntimeError("no samples: the window never showed a frame")
    names = list(samples[0]["fps"])
    print(f"\nwhile capturing ({args.cameras} cameras at {args.rate:g} Hz, reconstruction mode "
          f"{warm['mode']}), per second:")
    print(f"{'second':>6} " + " ".join(f"{n:>6}" for n in names)
          + f" {'capture':>8} {'3D drawn':>9} {'3D new':>7} {'cam win':>8} {'CPU':>5}")
    for k, s in enumerate(samples, start=1):
        print(f"{k:>6} " + " ".join(f"{s['fps'][n]:>6.1f}" for n in names)
              + f" {s['capture']:>8.1f} {s['drawn']:>9.1f} {s['shown']:>7.1f}"
              f" {s['camera windows']:>8.1f} {100 * s['cpu']:>4.0f}%")
    threads: dict[str, list[float]] = {}
    for s in samples:
        for name, cpu in s["threads"].items():
            threads.setdefault(name, []).append(cpu)
    print("CPU by thread (median, % of one core): " + ", ".join(
        f"{name} {100 * statistics.median(v):.0f}%" for name, v in
        sorted(threads.items(), key=lambda kv: -statistics.median(kv[1]))
        if statistics.median(v) >= 0.005) + " (\"video\": the cameras' threads together)")

    def median(key: str) -> float:
        return statistics.median(s[key] for s in samples)

    per_camera = [s["fps"][n] for s in samples for n in names]
    print("\nsummary (issue #5's goals in brackets):")
    if cold is not None:
        print(_startup("start-up, cold cache:", cold["marks"]) + "  [window shown <= 5 s]")
    print(_startup("start-up, warm cache:", warm["marks"]))
    print(f"status bar fps per camera: median {statistics.median(per_camera):.1f}, "
          f"min {min(per_camera):.1f}  [>= 95]")
    print(f"capture rate: median {median('capture'):.1f} frames/s  [{args.rate:g}]")
    print(f"3D preview: median {median('drawn'):.1f} frames drawn/s "
          f"({median('shown'):.1f} new frames/s), min {min(s['drawn'] for s in samples):.1f}"
          f"  [>= 20]")
    print(f"camera windows: median {median('camera windows'):.1f} frames shown/s each  [<= 30]")
    print(f"process CPU: median {100 * median('cpu'):.0f}% of one core "
          f"(the machine has {os.cpu_count()})")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0,
                        help="seconds of capture to measure (default 20)")
    parser.add_argument("--cameras", type=int, default=4)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--mode", choices=["labelled", "tracks"], default=None,
                        help="reconstruction mode (default: the application's)")
    parser.add_argument("--no-cold", action="store_true",
                        help="skip the start with an empty numba cache (use the usual cache)")
    parser.add_argument("--components", action="store_true",
                        help="instead: the CPU time of each part (rendering, detection, "
                        "pipeline, camera window, 3D preview) per frame, one at a time")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--startup-only", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--launched", type=float, default=0.0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        if args.components:
            return components(200)
        return child(args.seconds, args.cameras, args.rate, args.launched, args.mode,
                     args.startup_only)
    from openmocap.gui.display import virtual_display

    if args.components:
        with virtual_display(1600, 1000) as env:
            return subprocess.run([sys.executable, __file__, "--child", "--components"],
                                  env=env, timeout=600).returncode

    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    cache = None if args.no_cold else tempfile.mkdtemp(prefix="openmocap-numba-")
    try:
        with virtual_display(1600, 1000) as env:
            cold = None
            if cache is not None:
                env = {**env, "NUMBA_CACHE_DIR": cache}
                cold = launch(args, env, startup_only=True)
                print(_startup("start-up, cold cache:", cold["marks"]), flush=True)
            warm = launch(args, env, startup_only=False)
            print(_startup("start-up, warm cache:", warm["marks"]), flush=True)
    finally:
        if cache is not None:
            shutil.rmtree(cache, ignore_errors=True)
    report(cold, warm, args)
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    os.chdir(REPO)
    sys.exit(main())
