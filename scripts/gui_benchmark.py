"""How fast the desktop application runs on the synthetic rig, under Xvfb.

    python scripts/gui_benchmark.py [--seconds 20] [--cameras 4] [--rate 100]

Starts ``openmocap``'s window in a fresh interpreter on a virtual display
(as a user would, but measured) and prints:

- startup: seconds from launching the interpreter to the window showing
  the first frame in every camera window and the 3D preview;
- per second of capture: the frames per second each camera delivers (what
  the status bar shows), the frames the 3D preview drew, and the frames the
  camera windows showed;
- the CPU the process used (of the machine's cores).

The machine is shared: read the figures with the load average printed beside them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def child(seconds: float, cameras: int, rate: float, launched: float, mode: str | None) -> int:
    from PySide6 import QtCore

    from openmocap.gui.app import create_app, default_settings
    from openmocap.session import synthetic_session

    settings = default_settings()
    if mode:
        settings.update({"reconstruction": {"mode": mode}}, "--mode")
    app, window = create_app(synthetic_session(cameras, rate, settings=settings))
    print(f"reconstruction mode {settings.reconstruction.mode}", flush=True)
    preview = window.preview
    state = {"ready": None, "samples": [], "last": None}

    def ready() -> bool:
        shown = all(w.updates > 0 for w in window.camera_windows.values())
        drawn = preview is None or preview.gl is None or (preview.updates > 0
                                                          and preview.paints > 0)
        return shown and drawn

    def sample() -> None:
        now = time.perf_counter()
        cpu = time.process_time()
        counts = (preview.paints if preview is not None else 0,
                  preview.updates if preview is not None else 0,
                  min(w.updates for w in window.camera_windows.values()))
        status = {name: label.text() for name, label in window._status_labels.items()}
        fps = {}
        for name, text in status.items():
            # "cam0  640×480  100.0 fps": what the status bar shows.
            fps[name] = float(text.split()[-2]) if text.endswith("fps") else 0.0
        last = state["last"]
        if last is not None:
            dt = now - last[0]
            state["samples"].append({
                "fps": fps,
                "paints": (counts[0] - last[2][0]) / dt,
                "updates": (counts[1] - last[2][1]) / dt,
                "camera_updates": (counts[2] - last[2][2]) / dt,
                "cpu": (cpu - last[1]) / dt,
            })
        state["last"] = (now, cpu, counts)

    def poll() -> None:
        if state["ready"] is None:
            if ready():
                state["ready"] = time.time() - launched
                print(f"READY {state['ready']:.2f}", flush=True)
                QtCore.QTimer.singleShot(2000, start_sampling)  # let it settle
            else:
                QtCore.QTimer.singleShot(20, poll)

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
    QtCore.QTimer.singleShot(int((seconds + 60) * 1000), finish)  # a safety net
    app.exec()

    samples = state["samples"]
    if not samples:
        print("no samples: the window never showed a frame", file=sys.stderr)
        return 1
    names = list(samples[0]["fps"])
    print(f"{'second':>6} " + " ".join(f"{n:>7}" for n in names)
          + f" {'3D drawn':>9} {'3D shown':>9} {'cam shown':>9} {'CPU':>6}")
    for k, s in enumerate(samples, start=1):
        print(f"{k:>6} " + " ".join(f"{s['fps'][n]:>7.1f}" for n in names)
              + f" {s['paints']:>9.1f} {s['updates']:>9.1f} {s['camera_updates']:>9.1f}"
              f" {100 * s['cpu']:>5.0f}%")
    per_camera = [s["fps"][n] for s in samples for n in names]
    paints = [s["paints"] for s in samples]
    shown = [s["camera_updates"] for s in samples]
    print(f"startup {state['ready']:.2f} s")
    print(f"camera fps (status bar): median {statistics.median(per_camera):.1f}, "
          f"min {min(per_camera):.1f}")
    print(f"3D preview drawn: median {statistics.median(paints):.1f} fps, "
          f"min {min(paints):.1f}")
    print(f"camera windows shown: median {statistics.median(shown):.1f} fps, "
          f"max {max(shown):.1f}")
    print(f"process CPU: median {100 * statistics.median(s['cpu'] for s in samples):.0f}% "
          f"(of one core; the machine has {os.cpu_count()})")
    return 0


def headless(seconds: float, cameras: int, rate: float, mode: str | None) -> int:
    """The same capture with no window: what the window costs, by difference."""
    from openmocap.gui.app import default_settings
    from openmocap.session import synthetic_session

    settings = default_settings()
    if mode:
        settings.update({"reconstruction": {"mode": mode}}, "--mode")
    session = synthetic_session(cameras, rate, settings=settings)
    with session:
        while session.snapshot(images=False) is None:
            time.sleep(0.05)
        time.sleep(2.0)
        samples = []
        for _ in range(int(seconds)):
            time.sleep(1.0)
            samples += list(session.fps().values())
    print(f"no window ({settings.reconstruction.mode}): camera fps median "
          f"{statistics.median(samples):.1f}, min {min(samples):.1f}")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--cameras", type=int, default=4)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--mode", choices=["labelled", "tracks"], default=None,
                        help="reconstruction mode (default: the application's)")
    parser.add_argument("--headless", action="store_true",
                        help="measure the capture alone, without the window")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--launched", type=float, default=0.0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args.seconds, args.cameras, args.rate, args.launched, args.mode)
    if args.headless:
        return headless(args.seconds, args.cameras, args.rate, args.mode)
    from openmocap.gui.display import virtual_display

    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    with virtual_display(1600, 1000) as env:
        launched = time.time()
        done = subprocess.run(
            [sys.executable, __file__, "--child", "--seconds", str(args.seconds),
             "--cameras", str(args.cameras), "--rate", str(args.rate),
             "--launched", repr(launched)] + (["--mode", args.mode] if args.mode else []),
            env=env, timeout=args.seconds + 180,
        )
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    return done.returncode


if __name__ == "__main__":
    os.chdir(REPO)
    sys.exit(main())
