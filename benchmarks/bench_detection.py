"""Speed and sub-pixel accuracy of the threshold detector.

    python benchmarks/bench_detection.py [--rounds 40] [--compile]

Times, on the same rendered 640x480 frame with 40 markers 3-20 px across plus
sensor noise (and again with the renderer's static clutter): detection with the
weighted and the binary centroid, the part of the weighted call spent in the
compiled kernel (which runs without the GIL), one ``cv2.threshold`` pass, and,
for scale, ``cv2.threshold`` + ``cv2.findNonZero`` and
``cv2.connectedComponentsWithStats`` (threshold included). Each figure is the
median (and the best) over rounds of the mean of a batch of calls, after
warm-up, the candidates interleaved so that machine noise hits them alike; the
ratios are to the threshold pass. Then the frames per second that 1, 2 and 4
threads detect together (one thread per camera), a frame per call and a batch per
call (each call takes Python's lock back once; where handing it between threads
costs more than the frame, per-frame calls from several threads are slower than
from one), and the centroid error on isolated rendered markers for
a few thresholds. ``--compile`` also times, in fresh interpreters, importing
numba and the detector's first use (kernel compilation) with an empty and with
a filled on-disk kernel cache.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable

import cv2
import numpy as np

from openmocap.settings import DetectionSettings
from openmocap.synthetic.render import Clutter, isolated_markers_scene, render_markers
from openmocap.tracking.base import DETECT_BATCH
from openmocap.tracking.threshold import ThresholdDetector, _check_image, _detect, detect_blobs


def time_us(candidates: dict[str, Callable[[], object]], rounds: int, batch: int = 50
            ) -> dict[str, tuple[float, float]]:
    """(median, minimum) over ``rounds`` of the mean time (microseconds) of ``batch`` calls."""
    for call in candidates.values():
        for _ in range(20):
            call()
    samples: dict[str, list[float]] = {name: [] for name in candidates}
    for _ in range(rounds):
        for name, call in candidates.items():
            start = time.perf_counter()
            for _ in range(batch):
                call()
            samples[name].append((time.perf_counter() - start) / batch * 1e6)
    return {name: (float(np.median(v)), float(np.min(v))) for name, v in samples.items()}


def frames() -> dict[str, np.ndarray]:
    """40 isolated markers; the same with a large reflection, a glint and hot pixels."""
    rng = np.random.default_rng(0)
    image, xy, radius = isolated_markers_scene(rng, n=40, diameter_px=(3.0, 20.0))
    clutter = Clutter.random((640, 480), 3, avoid=xy)
    cluttered = render_markers((640, 480), xy, radius, rng, clutter=clutter)
    return {"markers": image, "markers + clutter": cluttered}


def speed(rounds: int) -> None:
    settings = DetectionSettings()
    low, high = settings.area_limits(640, 480)
    for name, image in frames().items():
        t = settings.threshold
        found = detect_blobs(image, t, low, high)
        print(f"\n{name}: 640x480, {int((image > t).sum())} px above {t}, {len(found)} POIs")

        def threshold(image: np.ndarray = image, t: int = t) -> object:
            return cv2.threshold(image, t, 255, cv2.THRESH_BINARY)

        view = _check_image(image)  # the read-only view the kernel is compiled for

        def nonzero(image: np.ndarray = image, t: int = t) -> object:
            return cv2.findNonZero(cv2.threshold(image, t, 255, cv2.THRESH_TOZERO)[1])

        def components(image: np.ndarray = image, t: int = t) -> object:
            binary = cv2.threshold(image, t, 255, cv2.THRESH_BINARY)[1]
            return cv2.connectedComponentsWithStats(binary, connectivity=8)

        result = time_us({
            "cv2.threshold": threshold,
            "detect weighted": lambda image=image, t=t: detect_blobs(image, t, low, high),
            "detect binary": lambda image=image, t=t: detect_blobs(image, t, low, high, "binary"),
            "  weighted, time in the GIL-free kernel": lambda view=view, t=t: (
                _detect(view, t, True, low, high)),
            "cv2.threshold + cv2.findNonZero": nonzero,
            "cv2 threshold + connectedComponentsWithStats": components,
        }, rounds)
        base, base_min = result["cv2.threshold"]
        print(f"  {'':46s} {'median':>8s}    {'ratio':>6s}   {'best':>8s}    {'ratio':>6s}")
        for label, (us, best) in result.items():
            print(f"  {label:46s} {us:8.1f} us {us / base:6.1f} x  "
                  f"{best:8.1f} us {best / base_min:6.1f} x")


def threads(frames_per_thread: int = 400) -> None:
    image = frames()["markers"]
    detector = ThresholdDetector()
    batch = [image] * DETECT_BATCH
    print(f"\nthroughput, detect weighted on the 640x480 markers frame ({os.cpu_count()} cores), "
          f"a frame per call (detect) and {DETECT_BATCH} per call (detect_many, as a camera's "
          "thread reads a take):")
    for many in (False, True):
        single = None
        for count in (1, 2, 4):
            rates = []
            for _ in range(5):
                barrier = threading.Barrier(count + 1)

                def work(barrier: threading.Barrier = barrier, many: bool = many) -> None:
                    barrier.wait()
                    if many:
                        for _ in range(frames_per_thread // DETECT_BATCH):
                            detector.detect_many(batch)
                    else:
                        for _ in range(frames_per_thread):
                            detector.detect(image)

                workers = [threading.Thread(target=work) for _ in range(count)]
                for worker in workers:
                    worker.start()
                barrier.wait()
                start = time.perf_counter()
                for worker in workers:
                    worker.join()
                rates.append(count * frames_per_thread / (time.perf_counter() - start))
            rate = float(np.median(rates))
            single = single or rate
            print(f"  {'detect_many' if many else 'detect     '} {count} thread"
                  f"{'s' if count > 1 else ' '}: {rate:8.0f} frames/s (median of 5, best "
                  f"{max(rates):.0f}), {rate / single:4.2f} x one thread")


_FIRST_USE = """
import time
t0 = time.perf_counter()
import numba
t1 = time.perf_counter()
from openmocap.tracking.threshold import ThresholdDetector
t2 = time.perf_counter()
ThresholdDetector()
t3 = time.perf_counter()
print(f"{t1 - t0:.3f} {t2 - t1:.3f} {t3 - t2:.3f}")
"""


def compile_cost(runs: int = 3) -> None:
    print("\nfirst use in a fresh interpreter, s (import numba / import the detector / "
          "ThresholdDetector(), which compiles or loads the kernels):")

    def first_use(cache: str) -> list[float]:
        out = subprocess.run([sys.executable, "-c", _FIRST_USE], check=True, text=True,
                             env=dict(os.environ, NUMBA_CACHE_DIR=cache), capture_output=True)
        return [float(v) for v in out.stdout.split()]

    for label, filled in (("empty kernel cache", False), ("filled kernel cache", True)):
        for _ in range(runs):
            with tempfile.TemporaryDirectory() as cache:
                if filled:
                    first_use(cache)
                took = first_use(cache)
            print(f"  {label:20s} {took[0]:6.3f} / {took[1]:6.3f} / {took[2]:7.3f}")


def accuracy() -> None:
    print("\ncentroid error on isolated rendered markers 3-20 px across (default noise), px:")
    for threshold in (40, 50, 80, 110, 150):
        line = [f"  threshold {threshold:3d}:"]
        for centroid in ("weighted", "binary"):
            detector = ThresholdDetector(DetectionSettings(threshold=threshold, centroid=centroid))
            rng = np.random.default_rng(1)
            errors = []
            extra = 0
            for _ in range(25):
                image, xy, _ = isolated_markers_scene(rng)
                pois = detector.detect(image)
                distance = np.linalg.norm(pois.xy[:, None] - xy[None], axis=2)
                errors.append(distance.min(axis=0))
                extra += len(pois) - len(xy)
            e = np.concatenate(errors)
            line.append(f"{centroid} median {np.median(e):.4f} p95 {np.percentile(e, 95):.4f}"
                        f" max {e.max():.3f} (extra POIs {extra})")
        print("  ".join(line))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=40)
    parser.add_argument("--compile", action="store_true",
                        help="also time kernel compilation in fresh interpreters")
    args = parser.parse_args()
    speed(args.rounds)
    threads()
    if args.compile:
        compile_cost()
    accuracy()


if __name__ == "__main__":
    main()
