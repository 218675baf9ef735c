"""Live soak: the capture pipeline on the synthetic rig (8 cameras at 100 Hz) for N minutes.

It runs what ``openmocap capture`` runs, in this process: the cameras' grab threads, the
frame sync, the recorder's queue and writer threads, and the live pipeline (detection,
correspondence, 3D tracking) writing the live TRC. What it records, into a temporary
folder deleted at the end:

- the live TRC (the markers), on disk, as ``capture`` writes it;
- the take, as ``capture`` records it by default: every frame as sparse frames (the runs
  of pixels at or above the floor, SPARSE-FRAMES.md), on disk through the recorder's
  queue and writer threads (about 0.8 MB/s for 8 cameras, 3 GB an hour);
- or, with ``--format png``, every frame PNG-encoded (at ``--png-compression``) in
  memory but not written: 8 cameras of 640x480 PNGs are about 10 GiB a minute, an hour
  of which no disk here holds. The encoding is the CPU such a recording spends.

Once a minute it prints the RSS, the frames captured, the frames dropped (by the cameras,
by the writer, skipped by the live pipeline) and the latency from a frame reaching the
capture to its markers being written (p50, p99, max). Exit status 0 if nothing was
dropped or skipped and the RSS grew by at most 10 % from minute 1 to the last; else 1.

Run: python benchmarks/soak.py [--minutes 60] [--cameras 8] [--rate 100] [--format sparse|png]
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import psutil

from openmocap.cameras.sparse import default_floor
from openmocap.cameras.synthetic import synthetic_rig_cameras
from openmocap.core import Core, warm_up
from openmocap.output.trc import TRCWriter
from openmocap.recording import AlignedWriter, LatencyStats, LiveCapture, TakeRecorder
from openmocap.settings import Settings
from openmocap.synthetic.take import first_frame_labels

RSS_GROWTH = 0.10
"""Largest RSS growth from minute 1 to the last that passes."""


class EncodingRecorder(TakeRecorder):
    """A :class:`TakeRecorder` that PNG-encodes each frame in memory and keeps only its size."""

    encoded_bytes = 0

    def _store(self, item, record) -> None:  # noqa: ANN001 - TakeRecorder's internals
        if item.frame is not None:
            ok, data = cv2.imencode(".png", np.asarray(item.frame.image), self.params)
            if not ok:
                raise OSError("PNG encoding failed")
            self.encoded_bytes += len(data)
        record.written += 1


def ms(seconds: float) -> str:
    return f"{seconds * 1e3:.1f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--cameras", type=int, default=8)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--format", choices=("sparse", "png"), default="sparse",
                        help="sparse frames written to disk (capture's default) or PNGs "
                             "encoded in memory")
    parser.add_argument("--png-compression", type=int, default=0)
    parser.add_argument("--report-s", type=float, default=60.0,
                        help="seconds between two figure lines (default 60)")
    args = parser.parse_args()

    logging.getLogger("openmocap").setLevel(logging.ERROR)  # events are printed once, below
    folder = Path(tempfile.mkdtemp(prefix="openmocap-soak-"))
    try:
        cameras, calibration = synthetic_rig_cameras(args.cameras, rate=args.rate,
                                                     realtime=True)
        for camera in cameras:  # as openmocap capture does: ready before any films
            camera.open()
        labels = first_frame_labels(cameras[0].scene)
        take = folder / "take"
        sizes = {c.name: tuple(c.size) for c in cameras}
        if args.format == "png":
            recorder = EncodingRecorder(take, sizes, args.rate,
                                        png_compression=args.png_compression)
        else:
            recorder = TakeRecorder(take, sizes, args.rate, fmt="sparse",
                                    floor=default_floor(Settings().detection.threshold))
        capture = LiveCapture(cameras, recorder, args.rate, mode="index",
                              duration=args.minutes * 60, live=True,
                              on_event=lambda message: print(message, flush=True))
        recorder.on_event = capture.event
        core = Core(capture.feeds, calibration, labels, Settings(), "the synthetic rig",
                    "the synthetic rig")
        recorder.open()
        warm_up(core.settings, cameras)
        trc = folder / "take.trc"
        writer = AlignedWriter(TRCWriter(trc, core.names, args.rate, calibration.units),
                               capture.feed)
        stored = ("frames as sparse frames on disk" if args.format == "sparse" else
                  f"frames PNG-encoded in memory (level {args.png_compression})")
        print(f"soak: {args.cameras} cameras at {args.rate:g} Hz for {args.minutes:g} min, "
              f"live TRC on disk, {stored}, in {folder}", flush=True)
        print("minute  RSS_MiB  frames  drop_cam  drop_writer  live_skipped  "
              "latency_ms_p50/p99/max  cpu_cores  load", flush=True)
        errors: list[BaseException] = []
        runs = []

        def run_live() -> None:
            try:
                runs.append(core.run([writer], keep_partial=True))
            except BaseException as err:  # reported below
                errors.append(err)
                capture.stop("live pipeline failed")

        live = threading.Thread(target=run_live, name="soak-live", daemon=True)
        start = time.monotonic()
        monitor = Monitor(capture, recorder)
        capture.start()
        live.start()
        rss: list[float] = []
        minute = 0
        while not capture.wait(min(1.0, args.report_s)):
            if time.monotonic() - start >= (minute + 1) * args.report_s:
                minute += 1
                rss.append(monitor.line(minute))
        live.join()
        summary = capture.finish()
        rss.append(monitor.line(minute + 1))
        if runs:
            times, n = runs[0].times, max(runs[0].frames, 1)
            print(f"live pipeline per frame: detect {times.detect / n * 1e3:.1f} ms (all "
                  f"cameras), reconstruct {times.reconstruct / n * 1e3:.1f} ms, write "
                  f"{times.write / n * 1e3:.2f} ms; process CPU {monitor.cpu():.0f} s "
                  f"in {time.monotonic() - start:.0f} s on {psutil.cpu_count()} cores",
                  flush=True)
        rec = summary.recording
        sync_drops = sum(c.drops for c in summary.sync.cameras)
        p50, p99, longest = summary.live_latency_ms or (float("nan"),) * 3
        growth = rss[-1] / rss[0] - 1 if len(rss) > 1 else 0.0
        dropped = rec.camera_drops + sync_drops + rec.writer_drops + summary.live_skipped
        expected = int(round(args.minutes * 60 * args.rate))
        ok = (not errors and dropped == 0 and growth <= RSS_GROWTH
              and summary.groups == expected and core.capture.frames > 0)
        print(f"summary: {'PASS' if ok else 'FAIL'}: {summary.groups} of {expected} frames "
              f"x {args.cameras} cameras in {summary.seconds:.1f} s; dropped: "
              f"{max(sync_drops, rec.camera_drops)} by the cameras, {rec.writer_drops} by the "
              f"writer, {summary.live_skipped} skipped live; live frames "
              f"{core.capture.frames}; latency p50 {p50:.1f} p99 {p99:.1f} max {longest:.1f} "
              f"ms; RSS {rss[0]:.0f} -> {rss[-1]:.0f} MiB ({growth:+.1%}); capture behind "
              f"real time at most {summary.max_sync_lag * 1e3:.0f} ms; "
              + (f"{recorder.encoded_bytes / 2**30:.1f} GiB of PNG encoded"
                 if args.format == "png" else
                 f"{sum(p.stat().st_size for p in take.glob('*.runs')) / 2**20:.0f} MiB "
                 "of sparse frames written")
              + (f"; live pipeline failed: {errors[0]!r}" if errors else ""), flush=True)
        return 0 if ok else 1
    finally:
        shutil.rmtree(folder, ignore_errors=True)


class Monitor:
    """Prints a line of figures on :meth:`line` (the latency and CPU since the last line)."""

    def __init__(self, capture: LiveCapture, recorder: TakeRecorder) -> None:
        self.process = psutil.Process()
        self.capture = capture
        self.recorder = recorder
        self.last = (time.monotonic(), self.cpu())

    def cpu(self) -> float:
        """The process's CPU time so far, s."""
        times = self.process.cpu_times()
        return times.user + times.system

    def line(self, minute: int) -> float:
        """Print the figures of ``minute``; the RSS, MiB."""
        capture = self.capture
        rss = self.process.memory_info().rss / 2**20
        drops = sum(c.drops for c in capture.sync.report().cameras)
        writer = sum(r.writer_drops for r in self.recorder.records.values())
        counts, longest = capture.feed.latency.take()
        p50, p99 = (LatencyStats.quantile(counts, q) for q in (0.5, 0.99))
        now, used = time.monotonic(), self.cpu()
        cores = (used - self.last[1]) / max(now - self.last[0], 1e-9)
        self.last = (now, used)
        print(f"{minute:6d}  {rss:7.0f}  {capture.groups:6d}  {drops:8d}  {writer:11d}  "
              f"{capture.feed.skipped:12d}  {ms(p50)}/{ms(p99)}/{ms(longest)}  {cores:9.2f}  "
              f"{psutil.getloadavg()[0]:.1f}", flush=True)
        return rss


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
