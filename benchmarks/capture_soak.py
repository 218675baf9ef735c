"""Capture soak: a 4-camera synthetic capture at 100 Hz for 60 s, recorded to PNG.

It must record 24,000 frames (4 x 6,000) with 0 dropped. Prints:

- what the writer costs per frame (PNG at zlib levels 0 and 1, FFV1 video),
  on frames of the synthetic rig (sensor noise makes them hard to compress);
- the capture's figures: frames written, drops (by the cameras, by the
  writer), the writer's lag (time from hand-over to disk), how far the
  capture fell behind real time, CPU time and load average.

The capture runs exactly as ``openmocap capture --cameras 4 --duration 60``
does, live detection, tracking and TRC included (``--no-live`` leaves them
out). Exit status 1 if a frame is missing or dropped.

Run: python benchmarks/capture_soak.py [--duration 60] [--cameras 4] [--no-live]
     [--format png|ffv1] [--png-compression 0] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import cv2
import numpy as np

from openmocap.cameras.synthetic import synthetic_rig_cameras
from openmocap.cli import main
from openmocap.take import open_take


def writer_costs(n: int = 60) -> None:
    """ms per 640x480 synthetic frame for each way of writing it."""
    cameras, _ = synthetic_rig_cameras(1, realtime=False)
    cameras[0].open()
    frames = [cameras[0].grab().image for _ in range(n)]
    with tempfile.TemporaryDirectory() as tmp:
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
    parser.add_argument("--format", default="png", choices=("png", "ffv1"))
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
             "--rate", str(args.rate), "--format", args.format,
             "--png-compression", str(args.png_compression), "-o", str(take), "--quiet"]
    if args.no_live:
        flags.append("--no-live")
    print(f"capture: openmocap {' '.join(flags)}")
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    wall0 = time.perf_counter()
    status = main(flags)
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
        disk = sum(f.stat().st_size for f in take.rglob("*") if f.is_file())
        writer = report["writer"]
        print(f"frames written: {written} of {expected} ({on_disk} files on disk, "
              f"{disk / 2**30:.1f} GiB); take length {open_take(take).n_frames} frames")
        print(f"drops: {camera_drops} by the cameras, {writer_drops} by the writer")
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
