"""Rigid bodies on this machine: BodySolver's time per frame on the live path's load, and the
accuracy of ``openmocap bodies`` + ``process --bodies`` on rendered takes.

    python benchmarks/bench_bodies.py [--frames 3000] [--markers 50] [--bodies 3]
                                      [--takes] [--take-frames 1000]

Speed: ``--bodies`` similar 4-marker bodies (:func:`openmocap.synthetic.bodies.body_flight`)
among ``--markers`` points in all (the rest: other markers moving about, as people's would),
0.5 mm noise, 10 % of the body markers dropped, points shuffled every frame; the solver is
called once per frame in order, as the live path does at 100 Hz. Printed: median, p99 and
max ms per frame, and the same for frames where every body has to be identified afresh
(``reset()`` before each: the worst case, after all bodies were lost).

Accuracy (``--takes``): the issue's take (3 bodies, 6 cameras, 100 Hz, markers 2-4 px, clutter)
and two others (another seed at 2x speed, 4 bodies), each rendered, its bodies found by
``openmocap bodies`` from the take alone, processed with ``--bodies`` and scored against the
truth (:func:`openmocap.bodies.score.score_bodies`), smoothed (the default) and per frame
(``--body-smoothing 0``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def speed(n_frames: int, n_markers: int, n_bodies: int) -> None:
    from openmocap.bodies.solve import BodySolver
    from openmocap.synthetic.bodies import body_flight

    flight = body_flight(n_bodies, n_frames, seed=1)
    rng = np.random.default_rng(0)
    xyz = flight.motion.xyz + rng.normal(0.0, 0.5, flight.motion.xyz.shape)
    xyz[rng.random(xyz.shape[:2]) < 0.1] = np.nan
    n_other = max(0, n_markers - xyz.shape[1])
    t = np.arange(n_frames)[:, None, None] / 100.0
    phase = rng.uniform(0, 6, (1, n_other, 3))
    others = np.concatenate([1200 * np.sin(0.5 * t + phase[..., :1]),
                             1200 * np.cos(0.4 * t + phase[..., 1:2]),
                             900 + 600 * np.sin(0.8 * t + phase[..., 2:])], axis=2)
    frames = []
    for f in range(n_frames):
        pts = np.concatenate([xyz[f], others[f]])
        frames.append(pts[rng.permutation(len(pts))])
    solver = BodySolver(flight.bodies, 100.0)
    for pts in frames[:50]:  # warm-up
        solver.solve(pts)
    solver.reset()
    times, tracked = [], 0
    for pts in frames:
        start = time.perf_counter()
        poses, _ = solver.solve(pts)
        times.append(time.perf_counter() - start)
        tracked += int(poses.tracked.sum())
    fresh = []
    for pts in frames[:: max(1, n_frames // 300)]:
        solver.reset()
        start = time.perf_counter()
        solver.solve(pts)
        fresh.append(time.perf_counter() - start)
    ms, fr = np.array(times) * 1e3, np.array(fresh) * 1e3
    print(f"BodySolver, {n_bodies} bodies among {len(frames[0])} points, {n_frames} frames: "
          f"{np.median(ms):.3f} ms median, {np.percentile(ms, 99):.3f} p99, {ms.max():.3f} max "
          f"per frame ({tracked / (n_frames * n_bodies):.1%} of body-frames posed); "
          f"identifying every body afresh: {np.median(fr):.3f} ms median, "
          f"{np.percentile(fr, 99):.3f} p99")


def accuracy(frames: int) -> None:
    from openmocap.bodies.model import read_bodies
    from openmocap.bodies.score import score_bodies
    from openmocap.cli import main
    from openmocap.output.trc import read_trc

    cases = [("issue 18 take: 3 bodies, seed 0, speed 1", 3, 0, 1.0),
             ("3 bodies, seed 4, speed 2", 3, 4, 2.0),
             ("4 bodies, seed 8, speed 1", 4, 8, 1.0)]
    with tempfile.TemporaryDirectory() as tmp:
        for label, n, seed, spd in cases:
            take = Path(tmp) / f"take{seed}"
            start = time.perf_counter()
            main(["render", str(take), "--bodies", str(n), "--frames", str(frames),
                  "--seed", str(seed), "--speed", str(spd), "--quiet"])
            toml = take.with_name(take.name + ".bodies.toml")
            if main(["bodies", str(take), "-o", str(toml), "--quiet"]) != 0:
                print(f"{label}: no bodies found")
                continue
            for smoothing in ("0.05", "0"):
                out = take.with_name(f"{take.name}_{smoothing}.trc")
                main(["process", str(take), "-o", str(out), "--bodies", str(toml),
                      "--body-smoothing", smoothing, "--quiet"])
                score = score_bodies(take, read_bodies(toml),
                                     out.with_name(out.stem + ".bodies.csv"),
                                     read_trc(out).xyz)
                print(f"{label}, smoothing {smoothing} s: {score.summary()}")
            print(f"  ({time.perf_counter() - start:.0f} s for the take)")
            sys.stdout.flush()


def main_() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=3000)
    parser.add_argument("--markers", type=int, default=50)
    parser.add_argument("--bodies", type=int, default=3)
    parser.add_argument("--takes", action="store_true", help="also render and score takes")
    parser.add_argument("--take-frames", type=int, default=1000)
    args = parser.parse_args()
    speed(args.frames, args.markers, args.bodies)
    if args.takes:
        accuracy(args.take_frames)


if __name__ == "__main__":
    main_()
