"""`process` throughput and memory: 4 cameras x 40 markers (OpenSim's test_walking.trc).

Prints, from one run on one rendered take:
- camera-frames per second of the whole `process` path reading PNGs, and the
  share of it spent decoding;
- camera-frames per second with decoding counted apart: the same frames,
  decoded beforehand, fed through the same Core (goal >= 4,000);
- per-stage seconds per camera-frame;
- resident memory every 1,000 frames of a 10,000-frame take (the rendered
  frames played back and forth) and peak resident memory of `openmocap
  process` on a short and a 4x longer take: neither may grow with the take's
  length.

The motion is ``fixtures/opensim/test_walking.trc`` (40 markers) when it is there, else the
packaged 28-marker walk (printed).

Run: python benchmarks/bench_process.py [--frames 800] [--mode tracks|labelled]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from openmocap.calibration.io import load_calibration
from openmocap.cameras.base import Camera
from openmocap.cameras.playback import PlaybackCamera
from openmocap.core import Core
from openmocap.labels.labels_file import read_labels
from openmocap.output.trc import TRCWriter
from openmocap.settings import Settings
from openmocap.synthetic.take import render_take
from openmocap.take import open_take
from openmocap.types import Frame

ROUNDS = 5
"""Runs of the decoded frames; the fastest is the figure (the others met more of the other
work on a shared machine)."""
FORTY_MARKERS = Path(__file__).resolve().parents[1] / "fixtures" / "opensim" / "test_walking.trc"


class DecodedCamera(Camera):
    """A take's camera with every frame decoded in memory beforehand."""

    live = False

    def __init__(self, source: PlaybackCamera) -> None:
        self.name, self.size, self.rate = source.name, source.size, source.rate
        with source:
            self.frames = [f for f in iter(source.grab, None)]
        self._next = 0

    def open(self) -> None:
        self._next = 0

    def grab(self) -> Frame | None:
        if self._next >= len(self.frames):
            return None
        self._next += 1
        return self.frames[self._next - 1]


class PingPongCamera(Camera):
    """A decoded camera played forwards, backwards, forwards... for ``n_frames`` frames:
    an arbitrarily long take whose markers move continuously."""

    live = False

    def __init__(self, source: DecodedCamera, n_frames: int) -> None:
        self.name, self.size, self.rate = source.name, source.size, source.rate
        self.frames, self.n_frames, self._next = source.frames, n_frames, 0

    def open(self) -> None:
        self._next = 0

    def grab(self) -> Frame | None:
        if self._next >= self.n_frames:
            return None
        period = 2 * (len(self.frames) - 1)
        phase = self._next % period
        image = self.frames[phase if phase < len(self.frames) else period - phase].image
        self._next += 1
        return Frame(self.name, self._next - 1, (self._next - 1) / self.rate, image)


def threshold_us(decoded: list[DecodedCamera]) -> float:
    """Microseconds of one ``cv2.threshold`` pass over a frame (the middle frame of the first
    camera, 200 times, the best of 5 rounds, as ``bench_detection.py`` times it): a yardstick
    of the machine's speed at the moment."""
    image = decoded[0].frames[len(decoded[0].frames) // 2].image
    best = np.inf
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(200):
            cv2.threshold(image, 110, 255, cv2.THRESH_BINARY)
        best = min(best, (time.perf_counter() - start) / 200)
    return best * 1e6


def resident_mb() -> float:
    """This process's resident memory now, MB (Linux)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def memory_growth(take_path: Path, decoded: list[DecodedCamera], out: Path, mode: str,
                  n_frames: int) -> dict[int, tuple[float, int]]:
    """(resident MB, output columns) every 1,000 frames while processing an ``n_frames``
    ping-pong take."""
    take = open_take(take_path)
    calibration = load_calibration(take.calibration_path)
    settings = Settings()
    settings.reconstruction.mode = mode
    cameras = [PingPongCamera(d, n_frames) for d in decoded]
    core = Core(cameras, calibration, read_labels(take.labels_path), settings)
    writer = TRCWriter(out, core.names, take.rate, calibration.units)
    samples: dict[int, tuple[float, int]] = {}

    def sample(i: int, markers, views) -> None:
        if (i + 1) % 1000 == 0:
            samples[i + 1] = (resident_mb(), len(markers.names))

    core.run([writer], on_frame=sample)
    return samples


def run_core(take_path: Path, cameras: list[Camera], out: Path, mode: str):
    take = open_take(take_path)
    calibration = load_calibration(take.calibration_path)
    settings = Settings()
    settings.reconstruction.mode = mode
    core = Core(cameras, calibration, read_labels(take.labels_path), settings)
    writer = TRCWriter(out, core.names, take.rate, calibration.units)
    start = time.perf_counter()
    summary = core.run([writer])
    return summary, time.perf_counter() - start, len(core.names)


def peak_rss_mb(take: Path, frames: int, out: Path) -> float:
    code = (
        "import resource, sys; from openmocap.cli import main; "
        f"main(['process', {str(take)!r}, '--frames', '{frames}', '-o', {str(out)!r}, '--quiet']);"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return int(done.stdout.split()[-1]) / 1024.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=800)
    parser.add_argument("--mode", choices=["tracks", "labelled"], default="tracks",
                        help="reconstruction.mode (default: tracks, as `openmocap process`)")
    parser.add_argument("--long-frames", type=int, default=10_000,
                        help="length of the in-process take for the memory-growth figure "
                             "(under 2000: no such figure)")
    parser.add_argument("--motion", type=Path, default=FORTY_MARKERS,
                        help="BVH/C3D/TRC to render (default: OpenSim's 40-marker walk)")
    args = parser.parse_args()
    motion = args.motion if args.motion.is_file() else None
    if motion is None:
        print(f"{args.motion} not found: rendering the packaged walk instead")
    with tempfile.TemporaryDirectory() as tmp:
        take_path = render_take(Path(tmp) / "walk", motion, n_cameras=4, n_frames=args.frames)
        take = open_take(take_path)
        out = Path(tmp) / "out.trc"

        playback = [PlaybackCamera(take, n) for n in take.cameras]
        summary, wall, n_markers = run_core(take_path, playback, out, args.mode)
        camera_frames = summary.frames * len(playback)
        decode = sum(c.decode_seconds for c in playback)
        print(f"take: {len(playback)} cameras x {summary.frames} frames of "
              f"{motion.name if motion else 'the packaged walk'}, {n_markers} markers output, "
              f"mode {args.mode}")
        print(f"process from PNG: {camera_frames / wall:8.0f} camera-frames/s "
              f"(decoding {decode / camera_frames * 1e6:.0f} us per camera-frame, "
              "summed over the threads)")

        decoded = [DecodedCamera(PlaybackCamera(take, n)) for n in take.cameras]
        best = None
        for _ in range(ROUNDS):
            summary, wall, _ = run_core(take_path, decoded, out, args.mode)
            best = wall if best is None else min(best, wall)
        assert best is not None
        print(f"process, decoding counted apart: {camera_frames / best:8.0f} camera-frames/s "
              f"(goal >= 4000; the best of {ROUNDS} runs)")
        print(f"the machine's speed meanwhile: one cv2.threshold pass over one of these frames "
              f"{threshold_us(decoded):.1f} us (the issue's scale for this machine: ~10 us; "
              "a shared host runs slower at times, and every figure here with it)")
        per = {k: getattr(summary.times, k) / camera_frames * 1e6
               for k in ("detect", "track", "reconstruct", "write")}
        print("per camera-frame, us: " + ", ".join(f"{k} {v:.0f}" for k, v in per.items())
              + " (reconstruct and write are per rig frame / cameras)")
        if args.long_frames >= 2000:
            samples = memory_growth(take_path, decoded, out, args.mode, args.long_frames)
            first, last = min(samples), max(samples)
            (mb0, n0), (mb1, n1) = samples[first], samples[last]
            print(f"resident memory over a {args.long_frames}-frame take (the frames played back "
                  f"and forth): {mb0:.0f} MB at frame {first}, {mb1:.0f} MB at frame {last} "
                  f"({(mb1 - mb0) / (last - first) * 1000:+.1f} MB per 1000 frames); output "
                  f"columns {n0} -> {n1} (where the motion turns back, every marker is lost at "
                  "once and, in the tracks mode, comes back as a new column)")
        del decoded

        short, long_ = max(summary.frames // 4, 25), summary.frames
        rss = [peak_rss_mb(take_path, n, out) for n in (short, long_)]
        print(f"peak memory of `openmocap process`: {rss[0]:.0f} MB for {short} frames, "
              f"{rss[1]:.0f} MB for {long_} frames (ratio {rss[1] / rss[0]:.2f})")


if __name__ == "__main__":
    main()
