"""Cross-camera correspondence + 3D tracking time per frame, and how it grows with markers.

The markers are synthetic (no rendering, no detection): M markers at least 30 mm apart on a
body-sized cloud that moves and turns smoothly, seen by 8 cameras around it, each camera
missing about a third of them at any time (occlusions that come and go), with detection
noise of 0.05 px and a static glint per camera. Each frame's POIs go through the
tracks-mode reconstructor (``TrackingReconstructor.reconstruct``: correspondence with the
tracks' predictions as priors, assignment to tracks, births, identities), on one core.

Prints, for 10 to 110 markers: the median and 90th percentile CPU time per frame
once tracking runs (the steady state; CPU time, since the machine is shared), the first
frame's time (correspondence from scratch, no priors), the split between correspondence,
tracking and naming, and the cost per marker, so that the growth can be read off. Every
marker is labelled at frame 10 (as frame-0 labels would), so that the live naming
(:class:`~openmocap.labels.live_naming.OnlineNamer`) has tracks to give names back to as the
occlusions come and go; the last column is the offline naming pass of ``process``
(:func:`~openmocap.labels.naming.name_table`) over the run's table, per frame. Goals: <= 1
ms per frame for 8 cameras x 50 markers, correspondence + tracking + naming.

Run: python benchmarks/bench_tracking.py [--frames 300] [--cameras 8]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from openmocap.reconstruction.base import RunContext
from openmocap.reconstruction.tracking import TrackingReconstructor
from openmocap.settings import Settings
from openmocap.synthetic.rig import make_rig
from openmocap.types import CameraView, POIs


def motion(n_markers: int, n_frames: int, rate: float, seed: int = 0) -> np.ndarray:
    """(F, M, 3) mm: a rigid-ish cloud walking at 1.2 m/s and turning, each marker wobbling."""
    rng = np.random.default_rng(seed)
    local: list[np.ndarray] = []
    while len(local) < n_markers:
        p = rng.uniform([-300, -200, 0], [300, 200, 1800])
        if all(np.linalg.norm(p - q) >= 30.0 for q in local):
            local.append(p)
    body = np.array(local)
    t = np.arange(n_frames) / rate
    yaw = 0.4 * np.sin(2 * np.pi * 0.5 * t)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((n_frames, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    wobble = 25.0 * np.sin(2 * np.pi * (1.0 + rng.random(n_markers))[None, :, None]
                           * t[:, None, None] + rng.uniform(0, 6, (1, n_markers, 3)))
    travel = np.stack([1200.0 * t - 1200.0, np.zeros_like(t), np.zeros_like(t)], axis=1)
    return np.einsum("fij,mj->fmi", R, body) + wobble + travel[:, None, :]


def frames_of_pois(rig, xyz: np.ndarray, seed: int = 1) -> list[list[POIs]]:
    """Per frame, per camera: the POIs (shuffled), with a third of the markers hidden."""
    rng = np.random.default_rng(seed)
    n_frames, n_markers, _ = xyz.shape
    C = len(rig.cameras)
    hidden = rng.random((C, n_markers)) < 1 / 3
    glints = [rng.uniform([40, 40], [600, 440]) for _ in range(C)]
    out = []
    for f in range(n_frames):
        flip = rng.random((C, n_markers)) < 0.02  # occlusions come and go
        hidden ^= flip
        views = []
        for c, camera in enumerate(rig.cameras):
            idx = np.flatnonzero(~hidden[c])
            px = camera.project(xyz[f, idx]) + rng.normal(0, 0.05, (len(idx), 2))
            area = np.pi * (camera.K[0, 0] * 7.0 / camera.depth(xyz[f, idx])) ** 2 + 6.0
            px = np.vstack([px, glints[c]])
            area = np.append(area, 9.0)
            order = rng.permutation(len(px))
            views.append(POIs(px[order], np.round(area[order])))
        out.append(views)
    return out


def run(n_markers: int, n_frames: int, n_cameras: int, rate: float = 100.0) -> dict:
    xyz = motion(n_markers, n_frames, rate)
    rig = make_rig(n_cameras, xyz, seed=2)
    frames = frames_of_pois(rig, xyz)
    settings = Settings()
    rec = TrackingReconstructor(rig, settings.reconstruction)
    labels = [f"L{k:03d}" for k in range(n_markers)]
    rec.start(RunContext(rate, labels, settings=settings))
    names = [c.name for c in rig.cameras]
    total, corr, cpu, naming = [], [], [], []
    rec.correspondence.find = _timed(rec.correspondence.find, corr)  # type: ignore
    rec.namer.step = _timed(rec.namer.step, naming)  # type: ignore
    table = []
    for f, pois in enumerate(frames):
        views = [CameraView(n, f, f / rate, p) for n, p in zip(names, pois, strict=True)]
        t0, c0 = time.perf_counter(), time.process_time()
        markers = rec.reconstruct(views)
        total.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        table.append((list(markers.names), markers.xyz.copy()))
        if f == 10:  # the labels: every confirmed track takes one
            tracks = rec.tracks
            ids = tracks.id[tracks.confirmed & (tracks.column >= 0)]
            tracks.label(ids, labels[:len(ids)])
    total, corr, cpu = np.array(total), np.array(corr), np.array(cpu)
    naming = np.array(naming)
    steady = slice(20, None)
    seen = np.isfinite(markers.xyz).all(axis=1).sum()
    offline = _offline_naming(table, labels, rate)
    return {
        "first": cpu[0],
        "wall": float(np.median(total[steady])),
        "median": float(np.median(cpu[steady])),
        "p90": float(np.percentile(cpu[steady], 90)),
        "corr": float(np.median(corr[steady])),
        "track": float(np.median(cpu[steady] - corr[steady] - naming[steady])),
        "naming": float(np.median(naming[steady])),
        "offline": offline,
        "columns": len(markers.names),
        "seen": int(seen),
    }


def _timed(function, into: list[float]):
    """``function``, appending the CPU seconds of each call to ``into``."""
    def timed(*args, **kwargs):
        t0 = time.process_time()
        out = function(*args, **kwargs)
        into.append(time.process_time() - t0)
        return out

    return timed


def _offline_naming(table: list[tuple[list[str], np.ndarray]], labels: list[str],
                    rate: float) -> float:
    """CPU seconds per frame of ``process``'s naming pass over the run's columns."""
    from openmocap.labels.naming import name_table

    names = table[-1][0]
    xyz = np.full((len(table), len(names), 3), np.nan)
    for f, (_, x) in enumerate(table):
        xyz[f, :len(x)] = x
    seeds = {j: n for j, n in enumerate(names) if n in set(labels)}
    t0 = time.process_time()
    name_table(xyz, seeds, rate=rate, unnamed_names=names)
    return (time.process_time() - t0) / len(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--cameras", type=int, default=8)
    parser.add_argument("--markers", type=int, nargs="+", default=[10, 25, 50, 80, 110])
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    print(f"{args.cameras} cameras, {args.frames} frames at 100 Hz, one core; CPU time per "
          f"frame (the wall time, on a shared machine, beside it)")
    print(f"{'markers':>8} {'median':>9} {'p90':>9} {'corr.':>9} {'tracking':>9} "
          f"{'naming':>9} {'per marker':>11} {'first frame':>12} {'wall':>9} {'columns':>8} "
          f"{'offline naming':>15}")
    results = {}
    for m in args.markers:
        r = run(m, args.frames, args.cameras)
        results[m] = r
        print(f"{m:>8} {1e3 * r['median']:>7.2f}ms {1e3 * r['p90']:>7.2f}ms "
              f"{1e3 * r['corr']:>7.2f}ms {1e3 * r['track']:>7.2f}ms "
              f"{1e3 * r['naming']:>7.3f}ms "
              f"{1e6 * r['median'] / m:>9.1f}us {1e3 * r['first']:>10.1f}ms "
              f"{1e3 * r['wall']:>7.2f}ms {r['columns']:>8} {1e3 * r['offline']:>12.2f}ms")
    low, high = min(results), max(results)
    growth = results[high]["median"] / results[low]["median"]
    print(f"growth {low} -> {high} markers: x{growth:.1f} for x{high / low:.1f} markers "
          f"(linear would be x{high / low:.1f}, quadratic x{(high / low) ** 2:.0f})")
    if 50 in results:
        goal = results[50]["median"]
        print(f"{args.cameras} cameras x 50 markers, correspondence + tracking + naming: "
              f"{1e3 * goal:.2f} ms per frame (goal <= 1 ms): "
              f"{'met' if goal <= 1e-3 else 'NOT met'}; naming alone "
              f"{1e3 * results[50]['naming']:.3f} ms")


if __name__ == "__main__":
    main()
