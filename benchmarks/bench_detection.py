"""Speed and sub-pixel accuracy of the threshold detector.

    python benchmarks/bench_detection.py [--rounds 40]

Times, on the same rendered 640x480 frame with 40 markers 3-20 px across plus
sensor noise (and again with the renderer's static clutter): detection with the
weighted and the binary centroid, one ``cv2.threshold`` pass, and
``cv2.connectedComponentsWithStats`` (threshold included) for scale. Each figure
is the median (and the best) over rounds of the mean of a batch of calls, after
warm-up, the candidates interleaved so that machine noise hits them alike; the
ratios are to the threshold pass. Then prints the
centroid error on isolated rendered markers for a few thresholds.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import cv2
import numpy as np

from openmocap.settings import DetectionSettings
from openmocap.synthetic.render import Clutter, isolated_markers_scene, render_markers
from openmocap.tracking.threshold import ThresholdDetector, detect_blobs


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

        def components(image: np.ndarray = image, t: int = t) -> object:
            binary = cv2.threshold(image, t, 255, cv2.THRESH_BINARY)[1]
            return cv2.connectedComponentsWithStats(binary, connectivity=8)

        result = time_us({
            "cv2.threshold": threshold,
            "detect weighted": lambda image=image, t=t: detect_blobs(image, t, low, high),
            "detect binary": lambda image=image, t=t: detect_blobs(image, t, low, high, "binary"),
            "cv2 threshold + connectedComponentsWithStats": components,
        }, rounds)
        base, base_min = result["cv2.threshold"]
        print(f"  {'':46s} {'median':>8s}    {'ratio':>6s}   {'best':>8s}    {'ratio':>6s}")
        for label, (us, best) in result.items():
            print(f"  {label:46s} {us:8.1f} us {us / base:6.1f} x  "
                  f"{best:8.1f} us {best / base_min:6.1f} x")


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
    args = parser.parse_args()
    speed(args.rounds)
    accuracy()


if __name__ == "__main__":
    main()
