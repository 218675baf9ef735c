"""``openmocap bodies TAKE [--seconds S] -o bodies.toml``: find a take's rigid bodies.

TAKE is a take folder (processed first, unlabelled, in memory) or a marker file (``.trc``,
``.c3d``). The rigid clusters of its markers become ``body1``..., written as SPEC section 7;
a warning names the bodies too alike to tell apart. No rigid cluster: exit status 3 and no
file.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from openmocap.errors import InputError, UnusableResult
from openmocap.output.atomic import check_output


def add_parser(subparsers: Any) -> None:
    """Add ``bodies`` to the ``openmocap`` command."""
    parser = subparsers.add_parser("bodies", help="find the rigid bodies in a take")
    parser.add_argument("take", type=Path, metavar="TAKE",
                        help="take folder (SPEC section 1), or a .trc/.c3d marker file")
    parser.add_argument("-o", "--output", type=Path, default=None,
                        help="bodies file to write (default TAKE.bodies.toml beside the take)")
    parser.add_argument("--seconds", type=float, default=None, metavar="S",
                        help="use only the take's first S seconds")
    parser.add_argument("--calibration", type=Path, default=None,
                        help="calibration.toml (default: the take's)")
    parser.add_argument("--quiet", action="store_true", help="no summary")
    parser.set_defaults(func=_bodies)


def _bodies(args: argparse.Namespace) -> int:
    from openmocap.bodies.find import find_bodies
    from openmocap.bodies.model import write_bodies

    take: Path = args.take
    if args.seconds is not None and not (np.isfinite(args.seconds) and args.seconds > 0):
        raise InputError("--seconds", f"must be a positive number, got {args.seconds}")
    output = args.output or take.resolve().with_name(take.resolve().name + ".bodies.toml")
    check_output(output)
    xyz, rate = take_markers(take, args.seconds, args.calibration)
    found = find_bodies(xyz, rate)
    if not found.bodies:
        raise UnusableResult(f"{take}: no rigid cluster of 3 or more markers among its "
                             f"{xyz.shape[1]} tracks; no bodies file written")
    write_bodies(output, found.bodies)
    for warning in found.warnings:
        print(f"openmocap: warning: {warning}", file=sys.stderr)
    if not args.quiet:
        sizes = ", ".join(f"{b.name} ({len(b.layout)} markers)" for b in found.bodies)
        print(f"wrote {output}: {sizes}; distance noise {found.noise_mm:.2f} mm",
              file=sys.stderr)
    return 0


def take_markers(take: Path, seconds: float | None, calibration: Path | None = None
                 ) -> tuple[np.ndarray, float]:
    """((F, n, 3) mm, rate Hz): a take's unlabelled markers (reconstructed in memory) or a
    marker file's, the first ``seconds`` only if given."""
    from openmocap.types import MM_PER_UNIT

    suffix = take.suffix.lower()
    if take.is_dir():
        from openmocap.processing import process_chunk, take_frames

        frames = take_frames(take)
        if seconds is not None:
            from openmocap.take import open_take

            frames = min(frames, max(1, int(round(seconds * open_take(take).rate))))
        chunk = process_chunk(take, 0, frames, calibration=calibration, use_labels=False)
        return chunk.xyz * MM_PER_UNIT.get(chunk.units, 1.0), chunk.rate
    if not take.exists():
        raise InputError(take, "not found")
    if suffix == ".trc":
        from openmocap.output.trc import read_trc

        table = read_trc(take, zeros_missing=True)
    elif suffix == ".c3d":
        from openmocap.motion.c3d import read_c3d

        table = read_c3d(take)
    else:
        raise InputError(take, "expected a take folder, a .trc or a .c3d file")
    from openmocap.motion.sources import to_millimetres

    table = to_millimetres(table, take, None)
    xyz = table.xyz
    if seconds is not None:
        xyz = xyz[: max(1, int(round(seconds * table.rate)))]
    return xyz, float(table.rate)
