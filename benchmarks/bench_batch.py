"""``openmocap batch`` on this machine: takes per minute on 1 and 2 Dask workers, and the
chunked mode on one long take (speed-up, and how its output compares with the whole take's).

    python benchmarks/bench_batch.py [--takes 8] [--frames 100] [--cameras 3]
                                     [--long-seconds 30] [--forget 2] [--dir DIR]

Wall-clock figures (the workers are processes; a shared machine makes them noisy):
each cluster is warmed up first (one take per worker: imports and the numba cache),
so the figures are of processing, not of starting workers. For the chunked mode the
CPU time of each take's longest path (the slowest chunk, then the stitching) is
printed too: the speed-up on idle cores, whatever else the machine is doing. The long take is the
packaged walk played forwards and backwards; its tracker forgets lost names after
``--forget`` s (``tracks.forget_s``; the default 30 s would need a 35.5 s overlap, longer
than this machine has time for; every other setting is the default), and the default
overlap follows from it (:func:`openmocap.batch.default_overlap`: ``coast_s + forget_s``,
two blocks of ``rigid_window_s`` and 1 s: 7.5 s); it is run with its labels and with
``--no-labels``, whole and in 2 chunks, and each chunked file is compared with the whole
take's (they are identical, to the byte). The second chunk tracks the overlap again, so
the best speed-up of 2 chunks is ``frames / (frames / 2 + overlap)``: 1.33x for 30 s.
A whole take already keeps two cores busy (a thread per camera), so on a 2-core machine
the chunks' wall-clock speed-up stays below 1; the CPU path is what spare cores would give.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from openmocap.batch import BatchOptions, Chunking, default_overlap, local_cluster, run_batch
from openmocap.output.trc import read_trc
from openmocap.settings import Settings
from openmocap.synthetic.take import render_take


def _render(path: Path, **kwargs) -> Path:
    if not (path / "take.toml").exists():
        render_take(path, overwrite=True, **kwargs)
    return path


def long_walk(seconds: float, rate: float = 100.0):
    """The packaged walk forwards, backwards, forwards... for ``seconds`` at ``rate``."""
    from openmocap.motion.sources import default_motion, resample

    walk = resample(default_motion(), rate)
    there, back = walk.xyz, walk.xyz[::-1][1:-1]
    n = round(seconds * rate)
    reps = math.ceil(n / (len(there) + len(back)))
    xyz = np.concatenate([there, back] * reps)[:n]
    return replace(walk, table=replace(walk.table, xyz=xyz))


def takes_per_minute(takes: list[Path], workers: int, out: Path) -> tuple[float, float, float]:
    """(takes per minute, seconds, mean CPU seconds per take) of one batch over ``takes`` on
    ``workers`` processes."""
    from distributed import Client

    with local_cluster(workers) as cluster, Client(cluster) as client:
        run_batch(takes[:workers], out_dir=out / "warm-up", client=client)
        start = time.perf_counter()
        result = run_batch(takes, out_dir=out / f"w{workers}", client=client)
        seconds = time.perf_counter() - start
    bad = [r for r in result.reports if r.status != "ok"]
    if bad:
        sys.exit(f"bench_batch: {bad[0].take}: {bad[0].error}")
    cpu = sum(r.cpu_seconds for r in result.reports) / len(takes)
    return 60.0 * len(takes) / seconds, seconds, cpu


def compare(whole: Path, chunked: Path) -> str:
    a, b = read_trc(whole), read_trc(chunked)
    if whole.read_bytes() == chunked.read_bytes():
        return "identical files (names and every coordinate)"
    if a.names != b.names:
        only = sorted(set(a.names) ^ set(b.names))
        return f"names differ: {len(a.names)} vs {len(b.names)} columns ({len(only)} not shared)"
    fa, fb = np.isfinite(a.xyz).all(axis=2), np.isfinite(b.xyz).all(axis=2)
    both = fa & fb
    diff = np.abs(a.xyz - b.xyz).max(axis=2)
    return (f"same names; {int((fa != fb).sum())} of {int(fa.sum())} samples present in one "
            f"only, {int((both & (diff > 1e-6)).sum())} differ by more than 1e-6 mm "
            f"(largest {np.nanmax(np.where(both, diff, np.nan)):.3g} mm)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--takes", type=int, default=8)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--cameras", type=int, default=3)
    parser.add_argument("--long-seconds", type=float, default=30.0)
    parser.add_argument("--forget", type=float, default=2.0, help="tracks.forget_s, s")
    parser.add_argument("--dir", type=Path, default=None,
                        help="keep the rendered takes here (default: a temporary folder)")
    args = parser.parse_args()
    root = args.dir or Path(tempfile.mkdtemp(prefix="bench_batch."))
    root.mkdir(parents=True, exist_ok=True)
    out = root / "out"
    shutil.rmtree(out, ignore_errors=True)
    try:
        takes = [_render(root / f"take{i:02d}", n_cameras=args.cameras, n_frames=args.frames,
                         seed=i) for i in range(args.takes)]
        print(f"{args.takes} takes of {args.frames} frames, {args.cameras} cameras")
        rates = {}
        for workers in (1, 2):
            rates[workers], seconds, cpu = takes_per_minute(takes, workers, out)
            print(f"  {workers} worker{'s' if workers > 1 else ' '}: {rates[workers]:6.1f} "
                  f"takes/min ({seconds:.1f} s; {cpu:.2f} CPU s per take)")
        print(f"  2 workers / 1 worker: {rates[2] / rates[1]:.2f}x")

        long = _render(root / "long", motion=long_walk(args.long_seconds),
                       n_cameras=args.cameras, seed=7)
        settings = Settings()
        settings.update({"tracks": {"forget_s": args.forget}}, "bench")
        labelled = BatchOptions(settings=settings)
        unlabelled = BatchOptions(settings=settings, use_labels=False)
        overlap = default_overlap(settings, 100.0)
        print(f"\none take of {args.long_seconds:g} s (100 Hz, {args.cameras} cameras), "
              f"tracks.forget_s = {args.forget:g} s: default overlap {overlap} frames")
        from distributed import Client

        with local_cluster(2) as cluster, Client(cluster) as client:
            run_batch(takes[:2], out_dir=out / "warm-up", client=client)
            timed, cpu = {}, {}
            for label, options, chunking in (
                    ("whole", labelled, None), ("chunks", labelled, Chunking(chunks=2)),
                    ("whole-nl", unlabelled, None),
                    ("chunks-nl", unlabelled, Chunking(chunks=2))):
                start = time.perf_counter()
                result = run_batch([long], options, out_dir=out / label, client=client,
                                   chunking=chunking)
                timed[label] = time.perf_counter() - start
                report = result.reports[0]
                if report.status != "ok":
                    sys.exit(f"bench_batch: {report.take}: {report.error}")
                cpu[label] = report.cpu_seconds
                seams = "" if not report.seams else f", seams {report.seams}"
                print(f"  {label:9s}: {timed[label]:6.1f} s (longest path {cpu[label]:.1f} CPU s),"
                      f" {report.markers} markers{seams}")
        for label, what in (("chunks", "with the take's labels"),
                            ("chunks-nl", "--no-labels")):
            whole = label.replace("chunks", "whole")
            print(f"  2 chunks on 2 workers, {what}: speed-up "
                  f"{timed[whole] / timed[label]:.2f}x wall, "
                  f"{cpu[whole] / cpu[label]:.2f}x CPU path; output vs the whole take's: "
                  f"{compare(out / whole / 'long.trc', out / label / 'long.trc')}")
    finally:
        if args.dir is None:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
