"""``openmocap take convert TAKE --to sparse|png|ffv1 [-o OUT] [--floor N]``.

A take's frames rewritten in another storage (SPEC section 1, SPARSE-FRAMES.md); the other
files of the take (``take.toml``, calibration, labels...) are copied. Frames a camera did
not deliver stay missing where the target can say so (PNG folders, sparse files; a video
holds a black frame there). Converting to sparse keeps the pixels at or above the floor,
so sparse -> PNG gives them back exactly, with 0 under the floor.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path
from typing import Any

from openmocap.errors import InputError

TARGETS = ("sparse", "png", "ffv1")


def add_parser(subparsers: Any) -> None:
    """Add ``take convert`` to the ``openmocap`` command."""
    take = subparsers.add_parser("take", help="take folders: convert between frame storages")
    verbs = take.add_subparsers(dest="verb", metavar="VERB", required=True)
    convert = verbs.add_parser("convert", help="rewrite a take's frames as sparse, PNG or FFV1")
    convert.add_argument("take", type=Path, help="the take folder")
    convert.add_argument("--to", choices=TARGETS, required=True, help="the target storage")
    convert.add_argument("-o", "--output", type=Path, default=None,
                         help="the new take folder (default TAKE-sparse, TAKE-png...); "
                              "it must not exist")
    convert.add_argument("--floor", type=int, default=None,
                         help="sparse: the lowest pixel value kept, 1-255 (default: the "
                              "source's floor if it is sparse, else half the default "
                              "detection threshold)")
    convert.add_argument("--png-compression", type=int, default=1,
                         help="png: zlib level 0-9 (default 1)")
    convert.add_argument("--quiet", action="store_true", help="no summary")
    convert.set_defaults(func=_convert)


def _convert(args: argparse.Namespace) -> int:
    output = args.output or args.take.with_name(f"{args.take.name}-{args.to}")
    done = convert_take(args.take, output, args.to, floor=args.floor,
                        png_compression=args.png_compression)
    if not args.quiet:
        print(done, file=sys.stderr)
    return 0


def convert_take(source: str | Path, output: str | Path, target: str, *,
                 floor: int | None = None, png_compression: int = 1) -> str:
    """Write ``source``'s frames as a new take ``output`` stored as ``target``.

    The new take appears whole or not at all: it is written as ``OUTPUT.partial`` and
    renamed at the end. Returns a one-line summary.
    """
    import cv2
    import numpy as np

    from openmocap.cameras.playback import PlaybackCamera
    from openmocap.cameras.sparse import SparseWriter, check_floor, default_floor, runs_of
    from openmocap.recording import FRAME_NAME, _png_params, check_take_folder
    from openmocap.settings import Settings
    from openmocap.take import open_take

    if target not in TARGETS:
        raise InputError("--to", f"must be one of {', '.join(TARGETS)}, got {target!r}")
    take = open_take(source)
    output = check_take_folder(output)
    if output.exists():
        output.rmdir()  # empty (checked): the partial is renamed to it
    params = _png_params(png_compression)
    floors = [PlaybackCamera(take, n).floor for n in take.cameras if take.is_sparse(n)]
    if target == "sparse":
        if floor is None:
            floor = max(floors) if floors else default_floor(Settings().detection.threshold)
        floor = check_floor(floor)
        if floors and floor < max(floors):
            raise InputError("--floor", f"{floor} is under the source's floor "
                                        f"({max(floors)}): those pixels are not in the take")
    elif floor is not None:
        raise InputError("--floor", f"is for --to sparse, not {target}")
    partial = output.with_name(output.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir()
    frames = missing = 0
    try:
        for entry in take.path.iterdir():
            if entry.is_file() and entry not in take.sources.values():
                shutil.copy2(entry, partial / entry.name)
        for name in take.cameras:
            camera = PlaybackCamera(take, name)
            w, h = camera.size
            store = video = None
            if target == "sparse":
                store = SparseWriter(partial / f"{name}.runs", camera.size, floor)
            elif target == "png":
                (partial / name).mkdir()
            else:
                video = cv2.VideoWriter(str(partial / f"{name}.mkv"),
                                        cv2.VideoWriter_fourcc(*"FFV1"), take.rate, (w, h),
                                        False)
                if not video.isOpened():
                    raise InputError(partial / f"{name}.mkv",
                                     "OpenCV cannot write FFV1 video here (no FFmpeg backend?)")
            with camera:
                for index in range(len(camera)):
                    frame = camera.grab()
                    assert frame is not None
                    delivered = camera.delivered(index)
                    if video is not None:
                        video.write(np.asarray(frame.image))
                    elif not delivered:
                        missing += 1
                    elif store is not None:
                        store.add(index, *runs_of(frame, floor))
                    else:
                        path = partial / name / FRAME_NAME.format(index)
                        if not cv2.imwrite(str(path), np.asarray(frame.image), params):
                            raise InputError(path, "cannot write this PNG")
                    frames += 1
            if store is not None:
                store.close()
            if video is not None:
                video.release()
        partial.rename(output)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    size = sum(f.stat().st_size for f in output.rglob("*") if f.is_file())
    kept = f" (floor {floor})" if target == "sparse" else ""
    gaps = f", {missing} frames the cameras did not deliver left out" if missing else ""
    return (f"wrote {output}: {len(take.cameras)} cameras, {frames} frames as {target}{kept}"
            f"{gaps}, {size / 2**20:.1f} MiB")

