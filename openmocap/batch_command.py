"""``openmocap batch``: ``process`` over many takes, on this machine's cores or a Dask cluster.

::

    openmocap batch TAKE_DIR... [--scheduler ADDRESS] [--workers N] [-o OUT_DIR]
                    [--format trc] [--resume] [--chunks N | --chunk-frames N]

See docs/batch.md for a cluster (``dask scheduler`` and ``dask worker``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from openmocap.errors import InputError


def add_parser(subparsers: Any) -> None:
    """Add ``batch`` to the ``openmocap`` command."""
    from openmocap.cli import _settings_arguments

    batch = subparsers.add_parser(
        "batch", help="process many takes on Dask (this machine's cores or a cluster)",
        description="Run `openmocap process` on every TAKE_DIR, one Dask task per take, and "
                    "print a summary table. Without --scheduler the tasks run on a local "
                    "cluster of worker processes; with it, on a running `dask scheduler` "
                    "whose workers see the takes at the same paths. A take that fails is "
                    "reported and the others go on (exit status 1 when any failed).")
    batch.add_argument("takes", type=Path, nargs="+", metavar="TAKE_DIR",
                       help="take folders (SPEC section 1)")
    batch.add_argument("--scheduler", metavar="ADDRESS", default=None,
                       help="a running Dask scheduler, e.g. tcp://10.0.0.5:8786 (default: a "
                       "local cluster)")
    batch.add_argument("--workers", type=int, default=None,
                       help="local worker processes (default: one per core)")
    batch.add_argument("-o", "--output-dir", type=Path, default=None, dest="out_dir",
                       metavar="OUT_DIR", help="folder for the outputs, created if need be "
                       "(default: TAKE.trc beside each take)")
    batch.add_argument("--resume", action="store_true",
                       help="skip the takes whose output file exists (outputs appear complete "
                       "or not at all, so a stopped batch can go on)")
    batch.add_argument("--retries", type=int, default=None,
                       help="times a take may lose its worker before it is given up "
                       "(local cluster; default 3)")
    batch.add_argument("--calibration", type=Path, default=None,
                       help="calibration.toml for the takes that have none of their own")
    batch.add_argument("--labels", type=Path, default=None,
                       help="labels.toml for the takes that have none of their own")
    batch.add_argument("--no-labels", action="store_true",
                       help="ignore the takes' labels.toml (tracks mode: name nothing)")
    batch.add_argument("--skeleton", type=Path, default=None,
                       help="BVH whose joint names the labels must use")
    batch.add_argument("--names", type=Path, default=None,
                       help="names file (one per line) the labels must use")
    batch.add_argument("--format", default="trc",
                       help="output format: trc (default), c3d, csv, or bvh (needs --skeleton)")
    batch.add_argument("--rate", type=float, default=None, help="override the takes' rate, Hz")
    batch.add_argument("--mode", choices=["tracks", "labelled"], default=None,
                       help="reconstruction mode (as for process)")
    batch.add_argument("--template", type=Path, default=None,
                       help="name the markers from a template (as for process)")
    batch.add_argument("--template-frame", type=int, default=None,
                       help="the template's frame (default: the one with most markers)")
    batch.add_argument("--fill-gaps", type=int, default=None, metavar="N",
                       help="fill gaps of up to N frames (as for process)")
    chunks = batch.add_argument_group(
        "long takes (tracks mode): split each take in time, track the parts in parallel and "
        "stitch them")
    split = chunks.add_mutually_exclusive_group()
    split.add_argument("--chunks", type=int, default=None, metavar="N",
                       help="split each take into N chunks")
    split.add_argument("--chunk-frames", type=int, default=None, metavar="N",
                       help="split each take into chunks of about N frames")
    chunks.add_argument("--overlap", type=int, default=None, metavar="FRAMES",
                        help="frames each chunk is tracked before its own (default: the "
                        "tracker's memory, tracks.coast_s + tracks.forget_s, and "
                        "tracks.rigid_frames: 31 s at the default settings; see docs/batch.md)")
    _settings_arguments(batch)
    batch.add_argument("--dashboard", metavar="ADDRESS", default=None,
                       help="where the local cluster's dashboard listens, HOST:PORT (default "
                       "127.0.0.1 and a free port: this machine only)")
    batch.add_argument("--quiet", action="store_true", help="no progress bar")
    batch.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from openmocap.batch import (
        DASHBOARD,
        DEFAULT_RETRIES,
        BatchOptions,
        Chunking,
        run_batch,
        summary_table,
    )
    from openmocap.cli import settings_from_args

    settings = settings_from_args(args)
    if args.mode is not None:
        settings.update({"reconstruction": {"mode": args.mode}}, "--mode")
    if args.scheduler is not None and args.workers is not None:
        raise InputError("--workers", "is for the local cluster: a --scheduler's workers are "
                         "started with `dask worker`")
    if args.workers is not None and args.workers < 1:
        raise InputError("--workers", f"must be at least 1, got {args.workers}")
    if args.retries is not None and args.retries < 0:
        raise InputError("--retries", f"must not be negative, got {args.retries}")
    if args.rate is not None and args.rate <= 0:
        raise InputError("--rate", f"must be positive, got {args.rate}")
    if args.scheduler is not None and args.dashboard is not None:
        raise InputError("--dashboard", "is for the local cluster: a --scheduler serves its "
                         "own")
    if args.labels is not None and args.no_labels:
        raise InputError("--no-labels", "cannot be given with --labels")
    if args.overlap is not None and args.chunks is None and args.chunk_frames is None:
        raise InputError("--overlap", "needs --chunks or --chunk-frames")
    options = BatchOptions(
        settings=settings, fmt=args.format, calibration=args.calibration, labels=args.labels,
        template=args.template, template_frame=args.template_frame, fill_gaps=args.fill_gaps,
        use_labels=not args.no_labels, skeleton=args.skeleton, names=args.names,
        rate=args.rate,
    )
    chunking = None
    if args.chunks is not None or args.chunk_frames is not None:
        chunking = Chunking(args.chunks, args.chunk_frames, args.overlap)
    result = run_batch(
        args.takes, options, out_dir=args.out_dir, scheduler=args.scheduler,
        workers=args.workers, resume=args.resume, chunking=chunking,
        retries=DEFAULT_RETRIES if args.retries is None else args.retries,
        progress=not args.quiet, on_done=_report_errors,
        dashboard=args.dashboard or DASHBOARD,
        on_dashboard=None if args.quiet else _say_dashboard,
    )
    sys.stdout.write(summary_table(result))
    return result.exit_status


def _say_dashboard(link: str) -> None:
    print(f"openmocap: the batch's dashboard: {link}", file=sys.stderr)


def _report_errors(report) -> None:
    """A failed take's one-line error, and a done take's warnings, as each take ends
    (above the progress bar)."""
    from tqdm import tqdm

    if report.error:
        tqdm.write(f"openmocap: error: take {report.take.name}: {report.error}", file=sys.stderr)
    for warning in report.warnings:
        tqdm.write(f"openmocap: warning: take {report.take.name}: {warning}", file=sys.stderr)
