"""Wand calibration: OpenMoCap from a cold start against aniposelib near the truth, and every
figure of the calibration issue's "Done when".

    python benchmarks/bench_calibration.py [--cameras 6] [--seconds 20] [--no-walk] [--no-de]

A 6-camera rig (the one ``render_take`` films the packaged walk with) sees a
wand waved for 20 s at 100 Hz and an L-frame on the floor, rendered and
detected in memory. Both calibrations start from the same detected 2D wand
observations:

- OpenMoCap (``calibrate_wand``): cold start, no pose given, each focal
  length off by up to 10 %, no distortion known; then the L-frame.
- aniposelib (``CameraGroup.bundle_adjust_iter``, k1 and k2 estimated,
  ``error_threshold=0`` so that it always iterates): started near the
  truth (rotations 0.5 degree, translations 20 mm, focal lengths 1 % off,
  no distortion), once with the true principal points (which it does not
  estimate) and once with them at the image centres. It has no wand-length
  term, so its scale is set afterwards from the mean wand length.

Printed: camera-centre errors after the best similarity alignment, the
wand's length spread over the take, the RMS reprojection error and the run
times, side by side; then OpenMoCap's figures in the floor's frame, the
median 3D error of a walking take processed with its calibration, and the
differential-evolution check. Times on a shared machine are noisy: run it
twice. aniposelib is imported here only.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from openmocap.calibration.bundle import WandOptions, calibrate_wand, wand_lengths
from openmocap.calibration.camera import Calibration, CameraModel
from openmocap.calibration.floor import locate_floor, mean_image, static_blobs, transform
from openmocap.calibration.report import compare_to_truth
from openmocap.calibration.wand import wand_samples_from_pois
from openmocap.reconstruction.triangulation import triangulate_pixels
from openmocap.synthetic.scene import Scene
from openmocap.synthetic.wand import lframe_scene, walking_rig, wand_scene
from openmocap.tracking.threshold import ThresholdDetector


def detect(scene: Scene) -> list[list[np.ndarray]]:
    return scene.detect(ThresholdDetector())


def length_spread(calibration: Calibration, pixels: np.ndarray, rescale: bool) -> tuple[float,
                                                                                        float]:
    """(mean, std) of the wand length over the take's samples, mm; ``rescale`` first scales
    the lengths to a 500 mm mean (for a calibration without metric scale)."""
    lengths = wand_lengths(calibration, pixels)
    lengths = lengths[np.isfinite(lengths)]
    if rescale:
        lengths = lengths * 500.0 / lengths.mean()
    return float(lengths.mean()), float(lengths.std())


def rms(calibration: Calibration, pixels: np.ndarray) -> float:
    C, S = pixels.shape[:2]
    _, residual, _ = triangulate_pixels(calibration, pixels.reshape(C, -1, 2))
    return float(np.sqrt(np.nanmean(residual**2)))


def run_aniposelib(truth: Calibration, pixels: np.ndarray, seed: int, centred: bool
                   ) -> tuple[Calibration, float]:
    """aniposelib from near the truth; ``centred`` puts the principal point at the image
    centre (aniposelib does not estimate it) instead of at its true place."""
    from aniposelib.cameras import Camera, CameraGroup

    rng = np.random.default_rng(seed)
    cameras = []
    for cam in truth.cameras:
        rvec = cv2.Rodrigues(cv2.Rodrigues(rng.normal(0, np.radians(0.5) / np.sqrt(3), 3))[0]
                             @ cam.R)[0].ravel()
        K = cam.K.copy()
        K[0, 0] = K[1, 1] = cam.K[0, 0] * (1 + rng.uniform(-0.01, 0.01))
        if centred:
            K[0, 2], K[1, 2] = (cam.size[0] - 1) / 2, (cam.size[1] - 1) / 2
        cameras.append(Camera(matrix=K, dist=np.zeros(5), size=cam.size, rvec=rvec,
                              tvec=cam.tvec + rng.normal(0, 20 / np.sqrt(3), 3), name=cam.name,
                              extra_dist=True))
    group = CameraGroup(cameras)
    C = len(truth)
    start = time.perf_counter()
    group.bundle_adjust_iter(pixels.reshape(C, -1, 2), error_threshold=0.0)
    seconds = time.perf_counter() - start
    models = [CameraModel(c.get_name(), truth.camera(c.get_name()).size, c.get_camera_matrix(),
                          c.get_distortions(), c.get_rotation(), c.get_translation())
              for c in group.cameras]
    return Calibration(models), seconds


def walking_error(calibration: Calibration, truth: Calibration, frames: int) -> float:
    from openmocap.calibration.io import save_calibration
    from openmocap.cli import main
    from openmocap.evaluation import evaluate_take
    from openmocap.synthetic.take import render_take

    with tempfile.TemporaryDirectory() as tmp:
        take = render_take(Path(tmp) / "walk", n_cameras=len(truth), n_frames=frames,
                           calibration=truth)
        path = Path(tmp) / "ours.toml"
        save_calibration(calibration, path)
        out = Path(tmp) / "walk.trc"
        if main(["process", str(take), "--calibration", str(path), "-o", str(out), "--quiet"]):
            raise SystemExit("processing the walking take failed")
        truth_path = Path(tmp) / "truth.trc"
        main(["process", str(take), "-o", str(truth_path), "--quiet"])
        ours, theirs = evaluate_take(take, out), evaluate_take(take, truth_path)
        print(f"  with the true calibration:         median {theirs.median_error_mm:.3f} mm")
        return ours.median_error_mm


def de_check() -> float:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_calibration_de import (  # the test's scene: 2 cameras 20 degrees apart
        SIZE,
        distance_spread,
        labelled_pixels,
        twelve_markers,
        two_cameras,
    )

    from openmocap.calibration.differential_evolution import DEParameters, calibrate_two_cameras

    rig = two_cameras(20.0)
    markers = twelve_markers()
    p1, p2 = labelled_pixels(rig, markers)
    start = time.perf_counter()
    calibration, _ = calibrate_two_cameras(p1, p2, (SIZE, SIZE),
                                           parameters=DEParameters(translation_range=2000.0))
    print(f"  differential evolution: {time.perf_counter() - start:.1f} s, focal "
          f"{calibration.cameras[0].K[0, 0]:.1f} px (true 769)")
    return distance_spread(calibration, p1, p2, markers)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cameras", type=int, default=6)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--walk-frames", type=int, default=100)
    parser.add_argument("--no-walk", action="store_true")
    parser.add_argument("--no-de", action="store_true")
    parser.add_argument("--no-anipose", action="store_true")
    args = parser.parse_args()

    truth = walking_rig(args.cameras, 0)
    start = time.perf_counter()
    scene = wand_scene(truth, args.seconds, seed=args.seed)
    samples = wand_samples_from_pois(detect(scene), truth.names,
                                     [c.size for c in truth.cameras])
    print(f"rendered and detected {scene.n_frames} frames x {len(truth)} cameras in "
          f"{time.perf_counter() - start:.1f} s; wand found in {samples.counts.tolist()} frames")

    rng = np.random.default_rng(4)
    focal = np.array([c.K[0, 0] for c in truth.cameras]) * (1 + rng.uniform(-0.1, 0.1,
                                                                              len(truth)))
    start = time.perf_counter()
    ours, report = calibrate_wand(samples, WandOptions(initial_focal=focal))
    ours_seconds = time.perf_counter() - start
    rows = [("OpenMoCap, cold start", ours, ours_seconds, False)]
    if not args.no_anipose:
        for centred, name in ((False, "aniposelib, near truth"), (True, "  same, centred pp")):
            anipose, seconds = run_aniposelib(truth, samples.pixels, args.seed, centred)
            rows.append((name, anipose, seconds, True))

    print(f"\n{'':26}{'centres mm (max/mean)':>24}{'orient. deg':>13}{'wand std mm':>13}"
          f"{'RMS px':>9}{'time s':>9}")
    for name, calibration, seconds, rescale in rows:
        c = compare_to_truth(calibration, truth)
        _, std = length_spread(calibration, samples.pixels, rescale)
        print(f"{name:26}{c.centre_mm.max():>14.3f} / {c.centre_mm.mean():<7.3f}"
              f"{c.orientation_deg.max():>13.4f}{std:>13.3f}"
              f"{rms(calibration, samples.pixels):>9.3f}{seconds:>9.1f}")
    print("(centres and orientations after the best similarity alignment; aniposelib's "
          "lengths rescaled to a 500 mm mean)\n")
    print(report.text())

    floor_scene = lframe_scene(truth, 20, seed=2)
    blobs = [static_blobs(mean_image(floor_scene.render(k, f, np.random.default_rng([7, k, f]))
                                     for f in range(floor_scene.n_frames)))
             for k in range(len(truth))]
    floor = locate_floor(ours, blobs, "floor")
    on_floor = transform(ours, floor.axes, floor.origin)
    c = compare_to_truth(on_floor, truth, align=False)
    mean, std = length_spread(ours, samples.pixels, False)
    print("\nDone-when figures (OpenMoCap):")
    print(f"  RMS reprojection error:            {report.rms_px:.3f} px (<= 0.15)")
    print(f"  camera centres, similarity-aligned: max "
          f"{compare_to_truth(ours, truth).centre_mm.max():.3f} mm (<= 0.5)")
    print(f"  in the floor's frame:              centres max {c.centre_mm.max():.3f} mm (<= 2), "
          f"orientation max {c.orientation_deg.max():.4f} deg (<= 0.05)")
    print(f"  wand over the take:                {mean:.3f} mm, std {std:.3f} mm (<= 0.2)")
    if not args.no_walk:
        median = walking_error(on_floor, truth, args.walk_frames)
        print(f"  walking take, our calibration:     median {median:.3f} mm (<= 1.5)")
    if not args.no_de:
        print(f"  DE, 2 cameras 20 deg, 12 markers:  distance spread {100 * de_check():.2f} % "
              "(<= 1 %)")


if __name__ == "__main__":
    main()
