"""Triangulation speed and accuracy: OpenMoCap against aniposelib on the same 2D points.

    python benchmarks/bench_triangulation.py [--points 2000] [--cameras 6] [--noise 0.05]

A synthetic rig (cameras on a 4.5 m ring, f ~ 769 px, k1 = -0.08) sees random
points in a 3 x 3 x 2 m volume; Gaussian noise is added to the distorted
pixels. Both methods start from the same distorted pixels, so the times
include undistortion. Prints microseconds per point (best of several runs)
and the mean 3D error against the truth. aniposelib is imported here only.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import cv2
import numpy as np

from openmocap.calibration.camera import Calibration, CameraModel
from openmocap.reconstruction.triangulation import METHODS, triangulate_pixels


def make_scene(
    n_cameras: int, n_points: int, seed: int = 0
) -> tuple[Calibration, np.ndarray, np.ndarray]:
    """A rig, (N, 3) true points seen by >= 2 cameras, (C, N, 2) their distorted pixels."""
    rng = np.random.default_rng(seed)
    cameras = []
    for i in range(n_cameras):
        angle = 2 * np.pi * i / n_cameras + rng.uniform(-0.2, 0.2)
        centre = np.array([4500 * np.cos(angle), 4500 * np.sin(angle), rng.uniform(2000, 3000)])
        target = np.array([0.0, 0.0, 1000.0]) + rng.uniform(-200, 200, 3)
        forward = (target - centre) / np.linalg.norm(target - centre)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        R = np.stack([right, np.cross(forward, right), forward])
        K = [[769 + rng.uniform(-10, 10), 0, 320 + rng.uniform(-5, 5)],
             [0, 769 + rng.uniform(-10, 10), 240 + rng.uniform(-5, 5)], [0, 0, 1]]
        dist = [-0.08, 0.01, rng.uniform(-1e-3, 1e-3), rng.uniform(-1e-3, 1e-3), 0.0]
        cameras.append(
            CameraModel(f"cam{i}", (640, 480), K, dist, cv2.Rodrigues(R)[0].ravel(), -R @ centre)
        )
    xyz = rng.uniform([-1500, -1500, 0], [1500, 1500, 2000], (2 * n_points, 3))
    pixels = np.stack([c.project(xyz) for c in cameras])
    seen = np.stack([c.in_image(p) & (c.depth(xyz) > 0)
                     for c, p in zip(cameras, pixels, strict=True)])
    pixels[~seen] = np.nan
    keep = np.flatnonzero(seen.sum(axis=0) >= 2)[:n_points]
    return Calibration(cameras), xyz[keep], pixels[:, keep]


def best_time(run: Callable[[], object], repeats: int = 7) -> tuple[float, float]:
    """Seconds of the first call (cold: imports, JIT) and of the fastest of ``repeats`` more."""
    start = time.perf_counter()
    run()
    cold = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return cold, min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=2000)
    parser.add_argument("--cameras", type=int, default=6)
    parser.add_argument("--noise", type=float, default=0.05, help="pixel noise, std")
    args = parser.parse_args()

    calibration, truth, pixels = make_scene(args.cameras, args.points)
    noisy = pixels + np.random.default_rng(1).normal(0, args.noise, pixels.shape)
    n = len(truth)
    per_camera = np.isfinite(noisy[..., 0]).sum(axis=0)
    print(f"{n} points, {args.cameras} cameras (mean {per_camera.mean():.2f} see each point), "
          f"noise {args.noise} px")

    def report(name: str, seconds: tuple[float, float], xyz: np.ndarray) -> None:
        err = np.linalg.norm(xyz - truth, axis=1)
        cold, warm = (s / n * 1e6 for s in seconds)
        print(f"{name:36s} {warm:7.2f} us/point (first call {cold:8.2f})   "
              f"mean error {np.nanmean(err):.4f} mm   max {np.nanmax(err):.4f} mm   "
              f"NaN {int(np.isnan(err).sum())}")

    for method in METHODS:
        seconds = best_time(lambda m=method: triangulate_pixels(calibration, noisy, method=m))
        xyz, residual, _ = triangulate_pixels(calibration, noisy, method=method)
        report(f"openmocap ({method}, + residual)", seconds, xyz)

    from aniposelib.cameras import Camera, CameraGroup

    group = CameraGroup([
        Camera(matrix=c.K, dist=c.dist, size=c.size, rvec=c.rvec, tvec=c.tvec, name=c.name)
        for c in calibration.cameras
    ])
    seconds = best_time(lambda: group.triangulate(noisy, undistort=True), repeats=3)
    report("aniposelib CameraGroup.triangulate", seconds, group.triangulate(noisy, undistort=True))


if __name__ == "__main__":
    main()
