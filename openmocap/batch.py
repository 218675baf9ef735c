"""Many takes on Dask: the job behind ``openmocap batch``.

Each take is one task running :func:`~openmocap.processing.process_take`,
the code path of ``openmocap process``, on a ``dask.distributed`` worker:
this machine's cores (a :class:`~distributed.LocalCluster`) or a cluster's
machines (a running ``dask scheduler``) that share the takes' storage. A take
that fails is reported with its one-line error and the others go on; a take
whose worker dies is run again on another (the scheduler's
``allowed-failures``). Writers put a file under its final name only when it
is complete, so ``resume`` skips the takes whose output exists.

A long take can be split into time chunks tracked in parallel and stitched
(:mod:`~openmocap.reconstruction.stitch`); each chunk begins ``overlap``
frames before the frames it gives, so that its tracker has found the markers
the way the whole take's tracker did by then.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from openmocap.console import is_terminal
from openmocap.errors import InputError, UnusableResult
from openmocap.output.atomic import check_output
from openmocap.settings import Settings

OK, FAILED, SKIPPED = "ok", "failed", "skipped"
DEFAULT_RETRIES = 3
"""Times a take may lose its worker (which dies) before it is given up."""


@dataclass(frozen=True)
class BatchOptions:
    """What ``openmocap process`` would be told, for every take.

    ``calibration`` and ``labels`` serve the takes that have no
    ``calibration.toml`` / ``labels.toml`` of their own (a take's own file wins).
    ``skeleton`` (a BVH) and ``names`` (a names file) restrict the labels'
    names as in ``process``; the skeleton also serves ``fmt="bvh"``.
    """

    settings: Settings = field(default_factory=Settings)
    fmt: str = "trc"
    calibration: Path | None = None
    labels: Path | None = None
    template: Path | None = None
    template_frame: int | None = None
    fill_gaps: int | None = None
    use_labels: bool = True
    skeleton: Path | None = None
    names: Path | None = None
    rate: float | None = None


@dataclass
class TakeReport:
    """One take's line of the summary."""

    take: Path
    output: Path
    status: str
    """:data:`OK`, :data:`FAILED` or :data:`SKIPPED` (its output was complete)."""
    frames: int = 0
    markers: int = 0
    mean_residual: float = math.nan
    """Mean reprojection error of the measured samples, px."""
    seconds: float = 0.0
    """Processing time (summed over chunks), s."""
    cpu_seconds: float = 0.0
    """CPU time of the take's longest path (chunked: the slowest chunk, then the stitching),
    s: what the take takes on an idle worker whatever else the machine does."""
    error: str = ""
    """The one-line error of a failed take."""
    warnings: list[str] = field(default_factory=list)
    chunks: int = 1
    seams: list = field(default_factory=list)
    """Chunked: a :class:`~openmocap.reconstruction.stitch.Seam` per chunk after the first."""


@dataclass
class Chunking:
    """Split each take into ``chunks`` parts, or parts of ``frames`` frames, each tracked
    from ``overlap`` frames earlier (None: :func:`default_overlap`)."""

    chunks: int | None = None
    frames: int | None = None
    overlap: int | None = None


LABELS_SETTLE_S = 1.0
"""A label clicked at frame 0 that no 3D point used yet is followed in its camera for up
to a second (``TrackingReconstructor``): no chunk but the first starts before that."""
CONVERGE_S = 1.0
"""Tracked frames, beyond the tracker's memory, for what it smooths over the frames (a
track's velocity, its usual blob areas) to forget where the chunk began."""


def default_overlap(settings: Settings, rate: float) -> int:
    """Frames a chunk is tracked before its own, so that its tracker is in the state the whole
    take's tracker is in when the chunk's own frames begin.

    A lost marker's name waits ``forget_s`` to be taken back, after its track
    coasted ``coast_s``: a marker lost before the chunk began and seen again in
    its own frames would get a new name (the whole take's tracker gives it its
    old one). What the tracker remembers of the lost track (its rigid partners)
    is what it measured in the two blocks of ``rigid_window_s`` before
    (:attr:`~openmocap.tracking.tracks3d.Tracks3D.window`, blocks counted from the
    take's frame 0): two more blocks. Then :data:`CONVERGE_S`. At the default
    settings that is 35.5 s: chunks pay for takes of minutes; a shorter
    ``forget_s`` shortens it.
    """
    from openmocap.tracking.tracks3d import Tracks3D

    tracks = settings.tracks
    window = Tracks3D(1.0 / rate, tracks).window
    return (math.ceil((tracks.coast_s + tracks.forget_s) * rate) + 2 * window
            + round(CONVERGE_S * rate))


def output_for(take: Path, fmt: str, out_dir: Path | None) -> Path:
    """Where a take's markers go: ``OUT_DIR/TAKE.suffix``, else beside the take."""
    from openmocap.plugins import load_class
    from openmocap.processing import default_output

    suffix = load_class("writer", fmt, "--format").suffix
    if out_dir is None:
        return default_output(take, suffix)
    return Path(out_dir).resolve() / (Path(take).resolve().name + suffix)


def plan_outputs(takes: Sequence[Path], fmt: str, out_dir: Path | None) -> list[Path]:
    """Each take's output; two takes may not write the same file."""
    outputs = [output_for(t, fmt, out_dir) for t in takes]
    seen: dict[Path, Path] = {}
    for take, out in zip(takes, outputs, strict=True):
        if out in seen:
            raise InputError(take, f"writes {out}, as {seen[out]} does (two takes of one name: "
                             "give them different names or leave out -o)")
        seen[out] = take
    return outputs


# --- the tasks (they run on the workers) -----------------------------------------------------

def _own(take: Path, given: Path | None, name: str) -> Path | None:
    """The take's own file if it has one, else the one given for every take."""
    own = take / name
    return own if own.exists() else given


def _names(options: BatchOptions):  # -> (Skeleton | None, (names, source) | None)
    if options.skeleton is not None:
        from openmocap.labels.bvh import read_bvh

        skeleton = read_bvh(options.skeleton).skeleton
        return skeleton, (skeleton.names, str(options.skeleton))
    if options.names is not None:
        from openmocap.labels.names import read_names

        return None, (read_names(options.names), str(options.names))
    return None, None


def _one_line(err: BaseException, take: Path) -> str:
    if isinstance(err, InputError | UnusableResult):
        text = str(err)
    elif isinstance(err, OSError):
        text = f"{err.filename or take}: {err.strerror or err}"
    else:
        text = f"internal error: {type(err).__name__}: {err}"
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[0] if lines else type(err).__name__


def _quiet_opencv() -> None:
    import cv2

    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)


def run_take(take: Path, output: Path, options: BatchOptions) -> TakeReport:
    """Process one take as ``openmocap process`` does; never raises: a failure is a report."""
    from openmocap.processing import process_take

    _quiet_opencv()
    start, cpu = time.perf_counter(), time.process_time()
    try:
        skeleton, allowed = _names(options)
        result = process_take(
            take, output,
            calibration=_own(take, options.calibration, "calibration.toml"),
            labels=_own(take, options.labels, "labels.toml") if options.use_labels else None,
            settings=options.settings, fmt=options.fmt, rate=options.rate,
            allowed_names=allowed, skeleton=skeleton, template=options.template,
            template_frame=options.template_frame, fill_gaps=options.fill_gaps,
            use_labels=options.use_labels,
        )
    except Exception as err:  # every failure is the take's, reported; the batch goes on
        return TakeReport(take, output, FAILED, seconds=time.perf_counter() - start,
                          error=_one_line(err, take))
    return TakeReport(take, output, OK, result.summary.frames, len(result.summary.names),
                      result.mean_residual, time.perf_counter() - start,
                      time.process_time() - cpu, "", list(result.warnings))


def run_chunk(take: Path, output: Path, options: BatchOptions, start: int, stop: int):
    """Track frames ``[start, stop)`` of a take (a chunk): its
    :class:`~openmocap.processing.TakeChunk` and the CPU seconds it took, or a failed
    :class:`TakeReport`."""
    from openmocap.processing import process_chunk

    _quiet_opencv()
    began, cpu = time.perf_counter(), time.process_time()
    try:
        _, allowed = _names(options)
        chunk = process_chunk(
            take, start, stop,
            calibration=_own(take, options.calibration, "calibration.toml"),
            labels=_own(take, options.labels, "labels.toml") if options.use_labels else None,
            settings=options.settings, rate=options.rate, allowed_names=allowed,
            use_labels=options.use_labels,
        )
    except Exception as err:
        return TakeReport(take, output, FAILED, seconds=time.perf_counter() - began,
                          error=_one_line(err, take))
    return chunk, time.process_time() - cpu


def finish_chunks(take: Path, output: Path, options: BatchOptions, *chunks) -> TakeReport:
    """Stitch a take's chunks (:func:`run_chunk` results, in order) and write its markers
    as ``process`` would (template, gap filling, format)."""
    from openmocap.core import RunSummary
    from openmocap.processing import write_markers
    from openmocap.reconstruction.stitch import Chunk, stitch

    failed = [c for c in chunks if isinstance(c, TakeReport)]
    if failed:
        return failed[0]
    chunk_cpu = max(cpu for _, cpu in chunks)
    chunks = tuple(c for c, _ in chunks)  # TakeChunk each
    began, cpu = time.perf_counter(), time.process_time()
    chunk_seconds = sum(c.summary.seconds for c in chunks)
    try:
        skeleton, _ = _names(options)
        template = None
        if options.template is not None:
            from openmocap.labels.template import load_template

            template = load_template(options.template, options.template_frame)
        first = chunks[0]
        stitched = stitch([Chunk(c.start, c.names, c.xyz, c.residual, c.born, c.fill,
                                 c.seen_by) for c in chunks],
                          first.labelled)
        summary = RunSummary(len(stitched.xyz), chunk_seconds)
        measure = None
        if first.labelled and all(c.pois is not None for c in chunks):
            # Each frame's POIs from the chunk that gives the take that frame.
            pois = list(first.pois)
            for c in chunks[1:]:
                pois = pois[:c.start - first.start] + list(c.pois)
            measure = (pois, first.calibration, options.settings or Settings())
        result = write_markers(
            stitched.names, stitched.xyz, stitched.residual, output, summary, first.cameras,
            sum(c.decode_seconds for c in chunks), fmt=options.fmt, rate=first.rate,
            units=first.units, n_cameras=first.n_cameras, labelled=set(first.labelled),
            skeleton=skeleton, template=template, fill_gaps=options.fill_gaps,
            naming=(None, None) if first.labelled else None, measure=measure,
            usable=_usable(chunks, options.settings or Settings()), seen_by=stitched.cameras,
        )
    except Exception as err:
        return TakeReport(take, output, FAILED, seconds=chunk_seconds, error=_one_line(err, take))
    seconds = chunk_seconds + time.perf_counter() - began
    return TakeReport(take, output, OK, result.summary.frames, len(result.summary.names),
                      result.mean_residual, seconds, chunk_cpu + time.process_time() - cpu, "",
                      list(result.warnings), len(chunks), stitched.seams)


def _usable(chunks, settings: Settings):
    """A stitched take's :func:`~openmocap.processing.table_check`, from its chunks' tallies."""
    from openmocap.processing import table_check

    outcome = chunks[0].outcome
    for chunk in chunks[1:]:
        outcome = outcome + chunk.outcome
    return table_check(outcome, getattr(settings.detection, "threshold", None),
                       chunks[0].calibration_path)


# --- the batch (it runs where the command runs) ----------------------------------------------

@dataclass
class BatchResult:
    reports: list[TakeReport]
    workers: int
    seconds: float

    @property
    def failed(self) -> list[TakeReport]:
        return [r for r in self.reports if r.status == FAILED]

    @property
    def exit_status(self) -> int:
        """0 when every take is done (or was already), 1 when some failed."""
        return 1 if self.failed else 0


DASHBOARD = "127.0.0.1:0"
"""Where a local cluster's dashboard listens: this machine only, a free port (another
cluster may hold dask's usual 8787). It shows the takes' paths: not for the network."""


def local_cluster(workers: int | None = None, retries: int = DEFAULT_RETRIES,
                  dashboard: str = DASHBOARD):
    """A :class:`~distributed.LocalCluster` of ``workers`` processes (default: one per core),
    one thread each (a take's own threads share it), quiet; the scheduler and the workers
    listen on 127.0.0.1, its dashboard on ``dashboard`` (``HOST:PORT``)."""
    import dask
    from distributed import LocalCluster

    n = workers or os.cpu_count() or 1
    with dask.config.set({"distributed.scheduler.allowed-failures": retries}):
        return LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                            host="127.0.0.1", dashboard_address=dashboard,
                            silence_logs=logging.ERROR)


def run_batch(
    takes: Sequence[str | Path],
    options: BatchOptions | None = None,
    *,
    out_dir: str | Path | None = None,
    client=None,
    scheduler: str | None = None,
    workers: int | None = None,
    resume: bool = False,
    chunking: Chunking | None = None,
    retries: int = DEFAULT_RETRIES,
    progress: bool = False,
    on_done: Callable[[TakeReport], None] | None = None,
    dashboard: str = DASHBOARD,
    on_dashboard: Callable[[str], None] | None = None,
) -> BatchResult:
    """Process ``takes`` on Dask: on ``client`` if given, else on the scheduler at
    ``scheduler``, else on a local cluster of ``workers`` processes (closed at the end).

    Outputs go to ``out_dir`` (created), else beside each take. ``resume``
    skips the takes whose output exists. ``progress`` shows a bar over the
    takes on stderr when it is a terminal. ``on_done(report)`` is called as
    each take ends (in this thread). A local cluster's dashboard listens on
    ``dashboard`` (``HOST:PORT``); ``on_dashboard(link)`` is told where, once it
    runs. Bad options raise :class:`InputError`; a take's failure is its report's.
    """
    options = options or BatchOptions()
    takes = [Path(t).resolve() for t in takes]
    if not takes:
        raise InputError("TAKE_DIR", "no takes given")
    if out_dir is not None:
        out_dir = Path(out_dir)
        if out_dir.exists() and not out_dir.is_dir():
            raise InputError(out_dir, "is a file, not a folder for the outputs")
        out_dir.mkdir(parents=True, exist_ok=True)
    outputs = plan_outputs(takes, options.fmt, out_dir)
    _check_options(options, chunking)
    began = time.perf_counter()
    reports: dict[int, TakeReport] = {}
    todo = []
    for i, (take, output) in enumerate(zip(takes, outputs, strict=True)):
        if resume and output.exists():
            reports[i] = TakeReport(take, output, SKIPPED)
        else:
            todo.append(i)
    for i in todo:  # before any work
        check_output(outputs[i])
    own_cluster = None
    if client is None and todo:
        from distributed import Client

        if scheduler is not None:
            try:
                client = Client(scheduler, timeout="10s")
            except OSError as err:
                raise InputError(f"--scheduler {scheduler}",
                                 f"no Dask scheduler answers: {err}") from None
        else:
            try:
                own_cluster = local_cluster(workers, retries, dashboard)
            except (OSError, ValueError) as err:
                raise InputError(f"--dashboard {dashboard}", f"cannot serve there: {err}"
                                 ) from None
            client = Client(own_cluster)
            if on_dashboard is not None and own_cluster.dashboard_link:
                on_dashboard(own_cluster.dashboard_link)
    bar = None
    if progress and is_terminal(sys.stderr):  # progress output goes to a terminal only
        from tqdm import tqdm

        bar = tqdm(total=len(takes), desc="batch", unit="take", leave=False, file=sys.stderr,
                   initial=len(takes) - len(todo))
    try:
        n_workers = len(client.nthreads()) if client is not None else 0
        for i, report in _submit_all(client, [(i, takes[i], outputs[i]) for i in todo],
                                     options, chunking):
            reports[i] = report
            if bar is not None:
                bar.update(1)
            if on_done is not None:
                on_done(report)
    finally:
        if bar is not None:
            bar.close()
        if own_cluster is not None:
            client.close()
            own_cluster.close()
        elif scheduler is not None and client is not None:
            client.close()
    return BatchResult([reports[i] for i in range(len(takes))], n_workers,
                       time.perf_counter() - began)


def _check_options(options: BatchOptions, chunking: Chunking | None) -> None:
    """Problems of the options themselves, found before any take is touched."""
    from openmocap.plugins import load_class

    load_class("writer", options.fmt, "--format")
    for flag, path in (("--calibration", options.calibration), ("--labels", options.labels),
                       ("--template", options.template), ("--skeleton", options.skeleton),
                       ("--names", options.names)):
        if path is not None and not Path(path).is_file():
            raise InputError(path, f"file not found ({flag})")
    if options.fill_gaps is not None and options.fill_gaps < 1:
        raise InputError("--fill-gaps", f"must be at least 1 frame, got {options.fill_gaps}")
    if options.fmt == "bvh" and options.skeleton is None:
        raise InputError("--format bvh", "needs --skeleton")
    _names(options)  # a bad skeleton or names file fails here, once
    if chunking is None:
        return
    if chunking.chunks is not None and chunking.chunks < 1:
        raise InputError("--chunks", f"must be at least 1, got {chunking.chunks}")
    if chunking.frames is not None and chunking.frames < 1:
        raise InputError("--chunk-frames", f"must be at least 1, got {chunking.frames}")
    if chunking.overlap is not None and chunking.overlap < 0:
        raise InputError("--overlap", f"must not be negative, got {chunking.overlap}")
    if options.settings.reconstruction.mode != "tracks":
        raise InputError("--chunks", "needs reconstruction.mode = \"tracks\" (the labelled "
                         "mode follows frame 0's labels from frame to frame, so it cannot "
                         "start half-way)")


def _submit_all(client, jobs: list[tuple[int, Path, Path]], options: BatchOptions,
                chunking: Chunking | None):
    """Submit every take; yield ``(index, report)`` as they end."""
    if not jobs:
        return
    from distributed import as_completed

    futures = {}
    early: list[tuple[int, TakeReport]] = []
    for i, take, output in jobs:
        key = f"take-{i}-{take.name}"
        plan = None if chunking is None else _chunk_plan(take, output, options, chunking)
        if isinstance(plan, TakeReport):
            early.append((i, plan))
            continue
        if plan is None or len(plan) == 1:
            future = client.submit(run_take, take, output, options, key=key, pure=False)
        else:
            parts = [client.submit(run_chunk, take, output, options, a, b,
                                   key=f"{key}-chunk-{k}", pure=False)
                     for k, (a, _, b) in enumerate(plan)]
            future = client.submit(finish_chunks, take, output, options, *parts,
                                   key=f"{key}-stitch", pure=False)
        futures[future] = (i, take, output)
    yield from early
    for future in as_completed(list(futures)):
        i, take, output = futures.pop(future)
        try:
            report = future.result()
        except Exception as err:  # the task never returned: its workers died, or it was lost
            report = TakeReport(take, output, FAILED, error=f"{take}: {_lost(err)}")
        yield i, report


def _lost(err: BaseException) -> str:
    from distributed import KilledWorker

    if isinstance(err, KilledWorker):
        return "its worker died every time it ran (out of memory? a crash?)"
    return f"the task failed on the cluster: {type(err).__name__}: {err}"


def _chunk_plan(take: Path, output: Path, options: BatchOptions, chunking: Chunking):
    """``[(start, owned, stop), ...]`` for a take, or a failed report when it cannot be read."""
    from openmocap.reconstruction.stitch import chunk_ranges
    from openmocap.take import open_take

    try:
        opened = open_take(take, options.rate)
    except InputError as err:
        return TakeReport(take, output, FAILED, error=str(err))
    n = opened.n_frames
    overlap = chunking.overlap
    if overlap is None:
        overlap = default_overlap(options.settings, opened.rate)
    count = chunking.chunks or max(1, math.ceil(n / (chunking.frames or n)))
    return chunk_ranges(n, count, overlap, round(LABELS_SETTLE_S * opened.rate))


# --- the summary ------------------------------------------------------------------------------

def summary_table(result: BatchResult) -> str:
    """The summary: take, frames, markers, mean residual, time, status; then the totals."""
    head = ("take", "frames", "markers", "residual px", "time s", "status")
    rows = []
    for r in result.reports:
        done = r.status == OK
        rows.append((
            r.take.name,
            str(r.frames) if done else "-",
            str(r.markers) if done else "-",
            f"{r.mean_residual:.3f}" if done and math.isfinite(r.mean_residual) else "-",
            f"{r.seconds:.1f}" if r.status != SKIPPED else "-",
            r.status if r.chunks == 1 else f"{r.status} ({r.chunks} chunks)",
        ))
    widths = [max(len(row[k]) for row in [head, *rows]) for k in range(len(head))]
    right = (False, True, True, True, True, False)

    def line(row) -> str:
        cells = [c.rjust(w) if r else c.ljust(w) for c, w, r in zip(row, widths, right,
                                                                     strict=True)]
        return "  ".join(cells).rstrip()

    counts = {s: sum(r.status == s for r in result.reports) for s in (OK, SKIPPED, FAILED)}
    total = (f"{len(result.reports)} takes: {counts[OK]} done, {counts[SKIPPED]} skipped, "
             f"{counts[FAILED]} failed, in {result.seconds:.1f} s on {result.workers} workers")
    return "\n".join([line(head), *(line(row) for row in rows), total]) + "\n"
