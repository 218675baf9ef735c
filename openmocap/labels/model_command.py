"""``openmocap model learn``: a marker-set model from labelled markers.

::

    openmocap model learn LABELLED.trc|LABELLED.c3d|TAKE_DIR -o subject.toml

A TRC or C3D teaches the model its named markers; a take folder is processed first (with
its labels, or ``--model`` to start from) and its named markers teach it. ``process
--model subject.toml`` then names a second take of the same subject without a click.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

from openmocap.errors import InputError
from openmocap.labels.names import UNNAMED
from openmocap.output.atomic import check_output


def add_parser(subparsers: Any) -> None:
    """Add ``model`` to the ``openmocap`` command."""
    model = subparsers.add_parser("model", help="marker-set models that name markers")
    verbs = model.add_subparsers(dest="verb", metavar="VERB", required=True)
    learn = verbs.add_parser("learn", help="learn a model from labelled markers")
    learn.add_argument("source", type=Path, metavar="LABELLED",
                       help="a labelled .trc or .c3d, or a take folder with labels")
    learn.add_argument("-o", "--output", type=Path, required=True, help="model file (.toml)")
    learn.add_argument("--model", type=Path, default=None,
                       help="a take folder: the model that names it (instead of its labels)")
    learn.add_argument("--quiet", action="store_true", help="no summary")
    learn.set_defaults(func=_learn)


def _learn(args: argparse.Namespace) -> int:
    from openmocap.labels.model import MarkerModel, load_model

    source: Path = args.source
    check_output(args.output)
    names, xyz = _named_markers(source, args.model)
    keep = [j for j, n in enumerate(names) if not UNNAMED.fullmatch(n)]
    if len(keep) < 3:
        raise InputError(source, f"names {len(keep)} markers; a model needs at least 3")
    model = MarkerModel([]) if args.model is None else load_model(args.model)
    model.learn([names[j] for j in keep], xyz[:, keep])
    model.save(args.output)
    if not args.quiet:
        rigid = model.rigid().sum() // 2
        print(f"wrote {args.output}: {len(model)} markers, {model.frames} frames, "
              f"{rigid} rigid pairs", file=sys.stderr)
    return 0


def _named_markers(source: Path, model: Path | None):
    """(names, (F, M, 3) mm) of a labelled file, or of a take processed with its labels."""
    from openmocap.motion.sources import to_millimetres

    suffix = source.suffix.lower()
    if source.is_dir():
        from openmocap.output.trc import read_trc
        from openmocap.processing import process_take

        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "take.trc"
            process_take(source, out, model=model, unnamed="drop")
            table = read_trc(out)
    elif suffix == ".trc":
        from openmocap.output.trc import read_trc

        table = read_trc(source, zeros_missing=True)
    elif suffix == ".c3d":
        from openmocap.motion.c3d import read_c3d

        table = read_c3d(source)
    elif not source.exists():
        raise InputError(source, "not found")
    else:
        raise InputError(source, "expected a .trc, a .c3d or a take folder")
    table = to_millimetres(table, source, None)
    return list(table.names), table.xyz
