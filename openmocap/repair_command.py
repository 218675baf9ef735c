"""``openmocap repair OUT.partial [-o OUT] [--force]``: the file an interrupted run would
have written, with every complete frame its ``.partial`` holds (:mod:`openmocap.output.repair`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def add_parser(subparsers: Any) -> None:
    """Add ``repair`` to the ``openmocap`` command."""
    repair = subparsers.add_parser(
        "repair", help="turn what an interrupted run left (OUT.partial) into a valid file")
    repair.add_argument("partial", type=Path, metavar="OUT.partial",
                        help="the .partial a killed process, capture or crash left")
    repair.add_argument("-o", "--output", type=Path, default=None,
                        help="the repaired file (default OUT: the name without .partial); "
                        "a C3D or BVH partial may become .c3d, .trc or .csv")
    repair.add_argument("--force", action="store_true", help="replace OUT if it exists")
    repair.add_argument("--quiet", action="store_true", help="no summary")
    repair.set_defaults(func=_repair)


def _repair(args: argparse.Namespace) -> int:
    from openmocap.output.repair import repair

    done = repair(args.partial, args.output, force=args.force)
    if not args.quiet:
        print(done.line(), file=sys.stderr)
    return 0
