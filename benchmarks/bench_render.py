"""Render speed and centroid accuracy of the synthetic camera images.

    python benchmarks/bench_render.py

Prints milliseconds per 640x480 frame with 40 markers (as a live synthetic
camera renders them, with clutter), the time to build and write a whole
default take, and the sub-pixel error of an intensity-weighted centroid
(threshold 80, weights above it, as the default detector) on isolated
markers 3-20 px across.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from openmocap.synthetic.render import Clutter, RenderStyle, isolated_markers_scene, render_markers
from openmocap.synthetic.take import render_take


def per_frame_ms(xy: np.ndarray, radius: np.ndarray, clutter: Clutter | None, n: int = 400
                 ) -> float:
    rng = np.random.default_rng(0)
    render_markers((640, 480), xy, radius, rng, clutter=clutter)
    best = np.inf
    for _ in range(3):
        start = time.perf_counter()
        for i in range(n):
            render_markers((640, 480), xy + 0.01 * i, radius, rng, clutter=clutter)
        best = min(best, (time.perf_counter() - start) / n * 1e3)
    return best


def threshold_centroid_errors(n_images: int = 25, threshold: int = 80) -> np.ndarray:
    rng = np.random.default_rng(1)
    errors = []
    for _ in range(n_images):
        image, xy, _ = isolated_markers_scene(rng, style=RenderStyle())
        n, labels = cv2.connectedComponents((image > threshold).astype(np.uint8), connectivity=8)
        weights = np.clip(image.astype(float) - threshold, 0, None).ravel()
        flat = labels.ravel()
        rows, cols = np.indices(image.shape)
        total = np.bincount(flat, weights, n)[1:]
        cx = np.bincount(flat, weights * cols.ravel(), n)[1:] / total
        cy = np.bincount(flat, weights * rows.ravel(), n)[1:] / total
        found = np.column_stack([cx, cy])
        nearest = np.linalg.norm(found[:, None] - xy[None], axis=-1).min(axis=0)
        errors.append(nearest)
    return np.concatenate(errors)


def main() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform([20, 20], [620, 460], (40, 2))
    clutter = Clutter.random((640, 480), 3, avoid=xy)
    for low, high in [(0.8, 2.0), (1.0, 4.0), (2.5, 10.0)]:
        radius = rng.uniform(low, high, 40)
        print(f"render 40 markers, radius {low}-{high} px, with clutter: "
              f"{per_frame_ms(xy, radius, clutter):.2f} ms/frame "
              f"(no clutter {per_frame_ms(xy, radius, None):.2f})")
    errors = threshold_centroid_errors()
    print(f"threshold-80 weighted centroid on {len(errors)} isolated markers 3-20 px: "
          f"median {np.median(errors):.4f} px, p95 {np.percentile(errors, 95):.4f} px, "
          f"max {errors.max():.4f} px")
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        take = render_take(Path(tmp) / "take")
        seconds = time.perf_counter() - start
        frames = len(list((take / "cam0").iterdir()))
        size = sum(p.stat().st_size for p in take.rglob("*") if p.is_file()) / 1e6
        print(f"default take: 4 cameras x {frames} frames in {seconds:.1f} s "
              f"({seconds / frames / 4 * 1e3:.1f} ms per image incl. PNG), {size:.0f} MB")


if __name__ == "__main__":
    main()
