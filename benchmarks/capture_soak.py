"""Capture soak: a synthetic capture at 100 Hz (4 cameras for 60 s by default), recorded as
``openmocap capture`` records it (sparse frames by default; PNG or FFV1 on request).

It must record every frame (4 x 6,000 by default) with 0 dropped. Prints:

- what the writer costs per frame (sparse frames, PNG at zlib levels 0 and 1, FFV1
  video), on frames of the synthetic rig (sensor noise makes them hard to compress);
- the process's memory (RSS) every ``--report-s`` seconds and the MB/s written;
- the capture's figures: frames written, drops (by the cameras, by the
  writer), the writer's lag (time from hand-over to disk), how far the
  capture fell behind real time, CPU time and load average.

The capture runs exactly as ``openmocap capture --cameras 4 --duration 60``
does, live detection, tracking and TRC included (``--no-live`` leaves them
out). Exit status 1 if a frame is missing or dropped.

Run: python benchmarks/capture_soak.py [--duration 60] [--cameras 4] [--no-live]
     [--format sparse|png|ffv1] [--png-compression 0] [--report-s 60] [--keep DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import resource
import shutil
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path

import cv2
import numpy as np
import psutil

from openmocap.cameras.sparse import SparseFrame, SparseWriter
from openmocap.cameras.synthetic import synthetic_rig_cameras
from openmocap.cli import main
from openmocap.take import open_take


def _bytes(folder: Path) -> int:
    """Bytes of the files under ``folder`` (0 while it does not exist)."""
    total = 0
    for f in folder.rglob("*"):
        with contextlib.suppress(OSError):
            total += f.stat().st_size if f.is_file() else 0
    return total


def _manifests(folder: Path) -> int:
    """Bytes of the take's TOML files (written before any frame)."""
    return sum(f.stat().st_size for f in folder.glob("*.toml") if f.is_file())


def writer_costs(n: int = 60) -> None:
    """ms per 640x480 synthetic frame for each way of writing it."""
    cameras, _ = synthetic_rig_cameras(1, realtime=False)
    cameras[0].open()
    frames = [cameras[0].grab().image for _ in range(n)]
    SparseFrame.from_image("cam0", 0, 0.0, frames[0], 40)  # the kernels loaded
    start = time.perf_counter()
    sparse = [SparseFrame.from_image("cam0", k, 0.0, frame, 40) for k, frame in enumerate(frames)]
    ms = (time.perf_counter() - start) / n * 1e3
    with tempfile.TemporaryDirectory() as tmp:
        store = SparseWriter(f"{tmp}/cam0.runs", (640, 480), 40)
        start = time.perf_counter()
        for frame in sparse:
            store.add_frame(frame)
        store.close()
        ms += (time.perf_counter() - start) / n * 1e3
        size = os.path.getsize(f"{tmp}/cam0.runs") / 1024 / n
        print(f"  sparse     : {ms:5.2f} ms/frame, {size:5.1f} KiB/frame (floor 40)")
        for level in (0, 1):
            params = [cv2.IMWRITE_PNG_COMPRESSION, level]
            if level == 0:
                params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
            start = time.perf_counter()
            for k, frame in enumerate(frames):
                cv2.imwrite(f"{tmp}/f{k}.png", frame, params)
            ms = (time.perf_counter() - start) / n * 1e3
            size = os.path.getsize(f"{tmp}/f0.png") / 1024
            print(f"  PNG level {level}: {ms:5.2f} ms/frame, {size:5.0f} KiB/frame")
        video = cv2.VideoWriter(f"{tmp}/v.mkv", cv2.VideoWriter_fourcc(*"FFV1"), 100.0,
                                (640, 480), False)
        start = time.perf_counter()
        for frame in frames:
            video.write(frame)
        video.release()
        ms = (time.perf_counter() - start) / n * 1e3
        size = os.path.getsize(f"{tmp}/v.mkv") / 1024 / n
        print(f"  FFV1 video : {ms:5.2f} ms/frame, {size:5.0f} KiB/frame")
    print("  (4 cameras at 100 Hz leave 2.5 ms per frame per core, rendering included)")


def main_soak() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--cameras", type=int, default=4)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--format", default="sparse", choices=("sparse", "png", "ffv1"))
    parser.add_argument("--report-s", type=float, default=60.0,
                        help="seconds between two memory lines (default 60)")
    parser.add_argument("--png-compression", type=int, default=0)
    parser.add_argument("--no-live", action="store_true")
    parser.add_argument("--keep", type=Path, default=None, help="keep the take here")
    args = parser.parse_args()

    print(f"machine: {os.cpu_count()} cores, load average "
          f"{' '.join(f'{v:.1f}' for v in os.getloadavg())} before the run")
    print("writer cost per frame:")
    writer_costs()

    expected = int(round(args.duration * args.rate)) * args.cameras
    parent = Path(tempfile.mkdtemp(prefix="soak-", dir=args.keep.parent if args.keep else None))
    take = args.keep or parent / "take"
    flags = ["capture", "--cameras", str(args.cameras), "--duration", str(args.duration),
             "--rate", str(args.rate), "--format", args.format, "-o", str(take), "--quiet"]
    if args.format == "png":
        flags += ["--png-compression", str(args.png_compression)]
    if args.no_live:
        flags.append("--no-live")
    print(f"capture: openmocap {' '.join(flags)}")
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    wall0 = time.perf_counter()
    done = threading.Event()
    rss: list[float] = []

    def watch() -> None:
        """RSS and bytes written every report_s; the RSS compared from the first line once
        frames are written (before, the cameras are still being prepared)."""
        process = psutil.Process()
        while not done.wait(args.report_s):
            written = _bytes(take) - _manifests(take)
            now = process.memory_info().rss / 2**20
            if written > 2**20:  # frames flow (the files' headers are written first)
                rss.append(now)
            print(f"  {time.perf_counter() - wall0:6.0f} s: RSS {now:6.0f} MiB, "
                  f"{written / 2**20:8.1f} MiB of frames written", flush=True)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    status = main(flags)
    done.set()
    watcher.join()
    wall = time.perf_counter() - wall0
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    try:
        if status != 0:
            print(f"capture failed with status {status}")
            return 1
        report = tomllib.loads((take / "capture.toml").read_text())
        cams = report["cameras"]
        written = report["frames_written"]
        camera_drops = sum(c["camera_drops"] + c["dropped"] for c in cams.values())
        writer_drops = sum(c["writer_drops"] for c in cams.values())
        on_disk = sum(len(list((take / n).glob("frame_*.png"))) for n in cams) \
            if args.format == "png" else written
        disk = _bytes(take)
        writer = report["writer"]
        print(f"frames written: {written} of {expected} ({on_disk} files on disk, "
              f"{disk / 2**30:.1f} GiB); take length {open_take(take).n_frames} frames")
        print(f"drops: {camera_drops} by the cameras, {writer_drops} by the writer")
        print(f"written: {disk / 1e6 / args.duration:.2f} MB/s ({args.format})")
        if len(rss) > 1:
            print(f"RSS: {rss[0]:.0f} MiB at the first line with frames written, "
                  f"{rss[-1]:.0f} MiB at the last ({rss[-1] / rss[0] - 1:+.1%}), at most "
                  f"{max(rss):.0f} MiB")
        print(f"writer lag: max {writer['max_lag_s'] * 1e3:.0f} ms, mean "
              f"{writer['mean_lag_s'] * 1e3:.1f} ms; queue max {writer['max_queued_frames']} "
              f"frames ({writer['max_queued_mb']:.0f} MB); drained in {writer['drain_s']:.2f} s "
              "after the last frame")
        print(f"capture behind real time: at most {report['max_sync_lag_s'] * 1e3:.0f} ms; "
              f"wall {wall:.1f} s for {args.duration:g} s of frames")
        live = report.get("live")
        if live:
            print(f"live pipeline: {live['frames']} frames processed, {live['skipped']} skipped "
                  "(blank rows in the live TRC)")
        print(f"CPU: {cpu:.1f} s in {wall:.1f} s = {cpu / wall:.2f} cores; load average "
              f"{' '.join(f'{v:.1f}' for v in os.getloadavg())} after")
        ok = written == expected and camera_drops == 0 and writer_drops == 0
        print("PASS" if ok else "FAIL")
        return 0 if ok else 1
    finally:
        if args.keep is None:
            shutil.rmtree(parent, ignore_errors=True)
            trc = parent.with_name(parent.name + ".trc")
            trc.unlink(missing_ok=True)
            shutil.rmtree(parent, ignore_errors=True)


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main_soak())
