"""``openmocap repair``: the file an interrupted run would have written, from its ``.partial``.

What a writer keeps on disk while it runs (each frame reaches the operating system before
the next is processed, so a ``kill -9`` or a crash keeps every frame written):

- TRC (:class:`~openmocap.output.trc.TRCWriter`): a TRC header that says ``NumFrames 0``
  and names the markers known at the start, then one row per frame; when markers appear,
  a names line (``Frame#``, ``Time``, every name) precedes the longer rows.
- CSV (:class:`~openmocap.output.csv.CSVWriter`): the tidy CSV itself, row by row.
- C3D and BVH (:class:`~openmocap.output.spool.SpooledWriter`): the binary spool of
  :mod:`openmocap.output.spool`, from which they are built at the end.

:func:`repair` reads every complete frame, drops a frame the interruption tore (a row
without its line end, a CSV frame with fewer rows than the one before, a spool record cut
short) and writes the final file atomically: a TRC with the SPEC header and the real frame
count (rows padded to every marker), the CSV up to its last whole frame, or, from a spool,
a C3D (or a TRC or CSV, by the output's suffix). The ``.partial`` is left as it was.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

from openmocap.errors import InputError
from openmocap.output.atomic import atomic_output, check_output, write_atomic
from openmocap.output.csv import HEADER as CSV_HEADER
from openmocap.output.spool import MAGIC, Samples, read_spool_torn
from openmocap.output.trc import HEADER_KEYS, names_line, trc_header

PARTIAL = ".partial"
SPOOL_FORMATS = (".c3d", ".trc", ".csv")
"""What a spool becomes, by the output's suffix (a BVH needs the skeleton the spool lacks)."""


@dataclass
class Repaired:
    """What :func:`repair` wrote: ``path``, its frames and markers, the torn rows dropped."""

    path: Path
    n_frames: int
    n_markers: int
    torn: int

    def line(self) -> str:
        """``repaired OUT: N frames, M markers`` and, if any, ``(1 torn row dropped)``."""
        torn = f" ({self.torn} torn row{'s' if self.torn != 1 else ''} dropped)" * (self.torn > 0)
        return f"repaired {self.path}: {self.n_frames} frames, {self.n_markers} markers{torn}"


def default_output(partial: Path) -> Path:
    """``OUT`` for ``OUT.partial``."""
    if partial.name == PARTIAL or not partial.name.endswith(PARTIAL):
        raise InputError(partial, "not a .partial file: give -o for the repaired file")
    return partial.with_name(partial.name[: -len(PARTIAL)])


def repair(partial: str | Path, output: str | Path | None = None, *,
           force: bool = False) -> Repaired:
    """Write the file that ``partial`` (what an interrupted writer left) stands for.

    Parameters
    ----------
    partial : path
        ``OUT.partial``, of a TRC, CSV, C3D or BVH writer.
    output : path, optional
        The repaired file (default ``OUT``). A spool (C3D, BVH) becomes a C3D, or a TRC
        or CSV when ``output`` ends so; a TRC or CSV partial becomes its own format.
    force : bool
        Replace an existing ``output``.

    Raises
    ------
    InputError
        When ``partial`` is not a partial file of ours, is empty or holds no complete
        frame, or ``output`` exists (without ``force``) or cannot be written; nothing is
        written then.
    """
    partial = Path(partial)
    output = default_output(partial) if output is None else Path(output)
    try:
        raw = partial.read_bytes()
    except FileNotFoundError:
        raise InputError(partial, "file not found") from None
    except OSError as err:
        raise InputError(partial, f"cannot read: {err.strerror or err}") from None
    if not raw:
        raise InputError(partial, "is empty: the run stopped before writing anything")
    if output.resolve() == partial.resolve():
        raise InputError(output, "is the partial file itself: give another -o")
    if output.exists() and not output.is_dir() and not force:
        raise InputError(output, "exists: give --force to replace it, or another -o")
    check_output(output)
    if raw.startswith(MAGIC):
        return _from_spool(partial, output)
    if raw.startswith(b"PathFileType"):
        _same_format(output, ".trc", partial)
        return _trc(partial, raw, output)
    if raw.startswith(CSV_HEADER.encode()):
        _same_format(output, ".csv", partial)
        return _csv(partial, raw, output)
    raise InputError(partial, "not a partial file of OpenMoCap (TRC, CSV, or a C3D or BVH "
                              "spool)")


def _same_format(output: Path, suffix: str, partial: Path) -> None:
    other = output.suffix.lower()
    if other != suffix and other in (".trc", ".csv", ".c3d", ".bvh"):
        raise InputError(output, f"{partial.name} holds a {suffix[1:].upper()} file: "
                                 f"give -o NAME{suffix}")


def _empty(partial: Path) -> InputError:
    return InputError(partial, "holds no complete frame: nothing to repair")


def _from_spool(partial: Path, output: Path) -> Repaired:
    suffix = output.suffix.lower()
    if suffix not in SPOOL_FORMATS:
        raise InputError(output, "a spooled partial becomes a C3D, TRC or CSV file (a BVH "
                                 "needs its skeleton: run process again): give -o NAME.c3d")
    samples, torn_bytes = read_spool_torn(partial)
    table = samples.table
    if table.n_frames == 0:
        raise _empty(partial)
    if not table.names and suffix == ".c3d":
        raise InputError(partial, f"holds {table.n_frames} frames but no marker yet: a C3D "
                                  "file needs one")
    _write_samples(output, suffix, samples)
    return Repaired(output, table.n_frames, len(table.names), int(torn_bytes > 0))


def _write_samples(output: Path, suffix: str, samples: Samples) -> None:
    if suffix == ".c3d":
        from openmocap.output.c3d import write_samples

        write_samples(output, samples)
    elif suffix == ".trc":
        from openmocap.output.trc import write_trc

        write_trc(output, samples.table)
    else:
        from openmocap.output.csv import format_samples

        write_atomic(output, format_samples(samples).encode())


def _trc(partial: Path, raw: bytes, output: Path) -> Repaired:
    """Rows of a TRC partial, padded to every marker, under the header with their count."""
    *lines, torn = raw.split(b"\n")
    try:
        text = [line.decode() for line in lines]
    except UnicodeDecodeError:
        raise InputError(partial, "not a TRC partial file of OpenMoCap (not UTF-8)") from None
    keys = text[1].split("\t") if len(text) > 1 else []
    if len(text) < 5 or tuple(keys) != HEADER_KEYS or not text[3].startswith("Frame#\tTime"):
        raise InputError(partial, "not a TRC partial file of OpenMoCap (its header differs)")
    values = dict(zip(keys, text[2].split("\t"), strict=False))
    try:
        rate, units = float(values["DataRate"]), values["Units"]
    except (KeyError, ValueError):
        raise InputError(f"{partial}:3", "no DataRate and Units in the header") from None
    if values.get("NumFrames") != "0" or not text[0].startswith("PathFileType\t4\t(X/Y/Z)\t"):
        raise InputError(partial, f"not a TRC partial file of OpenMoCap (its header says "
                                  f"{values.get('NumFrames')} frames: a finished file?)")
    names = _names(text[3], f"{partial}:4")
    runs: list[tuple[int, list[str]]] = [(len(names), [])]  # (markers, rows) per run
    for number, line in enumerate(text[5:], start=6):
        if line.startswith("Frame#\t"):
            grown = _names(line, f"{partial}:{number}")
            if grown[:len(names)] != names:
                raise InputError(f"{partial}:{number}", "names that do not extend the earlier")
            names = grown
            runs.append((len(names), []))
            continue
        fields = line.split("\t")
        n_frames = sum(len(rows) for _, rows in runs)
        if len(fields) != 3 + 3 * runs[-1][0] or fields[0] != str(n_frames + 1):
            raise InputError(f"{partial}:{number}", f"not row {n_frames + 1} of "
                                                    f"{runs[-1][0]} markers")
        runs[-1][1].append(line)
    n_frames = sum(len(rows) for _, rows in runs)
    if n_frames == 0:
        raise _empty(partial)
    n = len(names)
    with atomic_output(output) as out:
        out.write(trc_header(output.name, names, rate, units, n_frames).encode())
        for width, rows in runs:
            pad = "\t" * (3 * (n - width)) + "\n"
            out.write("".join(row + pad for row in rows).encode())
    return Repaired(output, n_frames, n, int(bool(torn)))


def _names(line: str, where: str) -> list[str]:
    """The marker names of a TRC names line (:func:`~openmocap.output.trc.names_line`)."""
    names = line.split("\t")[2::3]
    if names_line(names) != line + "\n":
        raise InputError(where, "not a names line of an OpenMoCap TRC partial file")
    return names


def _csv(partial: Path, raw: bytes, output: Path) -> Repaired:
    """The tidy CSV up to its last whole frame."""
    end = raw.rfind(b"\n") + 1
    torn = int(end < len(raw))
    try:
        text = raw[:end].decode()
    except UnicodeDecodeError:
        raise InputError(partial, "not a CSV partial file of OpenMoCap (not UTF-8)") from None
    records = list(csv.reader(io.StringIO(text, newline="")))[1:]
    frames: list[list[list[str]]] = []  # the rows of each frame written, in order
    for number, record in enumerate(records, start=2):
        try:
            frame = int(record[0])
        except (ValueError, IndexError):
            frame = -1
        if len(record) != 9 or frame < 0:
            if number == len(records) + 1:  # a line end inside a quoted name, then the cut
                torn = 1
                break
            raise InputError(f"{partial}:{number}", "not a row of an OpenMoCap CSV")
        if frames and frames[-1][0][0] == record[0]:
            frames[-1].append(record)
        elif frames and int(frames[-1][0][0]) >= frame:
            raise InputError(f"{partial}:{number}", f"frame {frame} after frame "
                                                    f"{frames[-1][0][0]}")
        else:
            frames.append([record])
    # Every frame has a row for each marker of the frame before (names only grow).
    if len(frames) > 1 and len(frames[-1]) < len(frames[-2]):
        frames.pop()
        torn = 1
    if not frames:
        raise _empty(partial)
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    out.write(CSV_HEADER)
    for rows in frames:
        writer.writerows(rows)
    write_atomic(output, out.getvalue().encode())
    markers = {row[2] for row in frames[-1]}
    return Repaired(output, int(frames[-1][0][0]) + 1, len(markers), torn)
