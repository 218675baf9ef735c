"""Marker detection: threshold -> connected components -> area filter -> centroid.

The original program's method (thesis sections 3.4, 3.5 and 4.2), computed by
compiled kernels (numba, ``nogil`` so each camera's detection thread runs in
parallel) on horizontal *runs* of bright pixels rather than on a label image:

1. Each row is read 64 pixels at a time as a 64-bit mask of the pixels above
   the threshold (one vector compare); a dark row costs a few such compares,
   and run starts and ends come from the masks' bit transitions, so only the
   bright pixels are visited one by one (for the weighted sums).
2. A run touches the runs of the row above that overlap its column range
   widened by one pixel (8-connectivity); touching runs are joined by
   union-find that keeps the smaller run index as the root, so every run ends
   up labelled with its component's first run in raster order.
3. Per-run sums (pixel count, weight, weight * x, weight * y) are added per
   component; components outside the area limits are dropped and the rest
   get a centroid, in raster order of their first pixel (OpenCV's order).

Cost: one pass over the frame, about as long as one ``cv2.threshold``, plus
work proportional to the bright pixels and runs (``benchmarks/bench_detection.py``
prints the figures). A take's frames come in batches of ``DETECT_BATCH`` per camera,
detected in one call (:meth:`ThresholdDetector.detect_many`), so that a camera's thread
takes Python's lock back once per batch rather than once per frame. The kernels are
compiled on first use (seconds) and cached on disk by numba (in ``__pycache__`` beside
this file, or ``NUMBA_CACHE_DIR``); :class:`ThresholdDetector` compiles or loads them when
it is constructed.

Centroids (pixel ``image[r, c]`` is at ``(x, y) = (c, r)``):

- ``"binary"``: the mean of the blob's pixel coordinates (thesis eq. 3.19).
- ``"weighted"`` (default): the mean weighted by ``image - threshold``, which
  falls to zero at the blob's rim, so the sub-pixel position is not quantised
  by which rim pixels happen to pass the threshold.

The thesis labels with 6-adjacency; 8-connectivity is used here, as in OpenCV.
A camera that sends run-length "stripes" instead of images can feed them to
:func:`blobs_from_runs` directly.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from openmocap.errors import InputError
from openmocap.settings import DetectionSettings
from openmocap.tracking.base import DETECT_BATCH, Detector
from openmocap.types import POIs

if TYPE_CHECKING:
    from openmocap.cameras.sparse import SparseFrame
    from openmocap.types import Frame

CENTROIDS = ("weighted", "binary")

_CHUNK = 64
"""Pixels read as one bit mask by :func:`_bright_bits`."""

_ONES = np.uint64(0xFFFFFFFFFFFFFFFF)

_kernel = njit(cache=True, nogil=True, error_model="numpy")


@intrinsic
def _bright_bits(typingctx, line, start, threshold):
    """uint64 whose bit k is set when ``line[start + k] > threshold``, k < 64.

    ``line``: C-contiguous uint8 (n,) with ``start + 64 <= n`` (not checked).
    """
    if not (
        isinstance(line, types.Array)
        and line.dtype == types.uint8
        and line.ndim == 1
        and line.layout == "C"
    ):
        return None
    sig = types.uint64(line, start, threshold)

    def codegen(context, builder, signature, args):
        array = context.make_array(signature.args[0])(context, builder, args[0])
        start = context.cast(builder, args[1], signature.args[1], types.intp)
        level = context.cast(builder, args[2], signature.args[2], types.uint8)
        vector = ir.VectorType(ir.IntType(8), _CHUNK)
        address = builder.bitcast(builder.gep(array.data, [start]), vector.as_pointer())
        pixels = builder.load(address, align=1)
        first = builder.insert_element(
            ir.Constant(vector, ir.Undefined), level, ir.Constant(ir.IntType(32), 0)
        )
        levels = builder.shuffle_vector(
            first,
            ir.Constant(vector, ir.Undefined),
            ir.Constant(ir.VectorType(ir.IntType(32), _CHUNK), [0] * _CHUNK),
        )
        return builder.bitcast(builder.icmp_unsigned(">", pixels, levels), ir.IntType(_CHUNK))

    return sig, codegen


@intrinsic
def _low_zeros(typingctx, bits):
    """Trailing zero bits of a non-zero uint64, as int64."""
    if bits != types.uint64:
        return None

    def codegen(context, builder, signature, args):
        count = builder.cttz(args[0], ir.Constant(ir.IntType(1), 1))
        return context.cast(builder, count, types.uint64, types.int64)

    return types.int64(bits), codegen


@_kernel
def _grown(runs):
    """``runs`` (n, 3) copied into a table twice as long."""
    bigger = np.empty((2 * len(runs), 3), runs.dtype)
    for i in range(len(runs)):
        for j in range(3):
            bigger[i, j] = runs[i, j]
    return bigger


@njit(cache=True, nogil=True, inline="always")
def _put(runs, n, row, x_start, x_end):
    runs[n, 0] = row
    runs[n, 1] = x_start
    runs[n, 2] = x_end


@njit(cache=True, nogil=True, inline="always")
def _chunk_runs(bits, c, open_at, runs, n, row):
    """Write the runs that the bit mask ``bits`` of pixels ``c, ..., c + 63`` of ``row``
    closes at ``runs[n:]``; ``open_at`` is where a run open on entry started (-1 if
    none). Returns the new run count and where the run left open started (or -1)."""
    if open_at >= 0:
        if bits == _ONES:
            return n, open_at
        end = _low_zeros(~bits)
        _put(runs, n, row, open_at, c + end)
        n += 1
        bits &= _ONES << np.uint64(end)
    while bits:
        begin = _low_zeros(bits)
        dark = ~bits & (_ONES << np.uint64(begin))
        if not dark:
            return n, c + begin
        end = _low_zeros(dark)
        _put(runs, n, row, c + begin, c + end)
        n += 1
        bits &= _ONES << np.uint64(end)
    return n, -1


@_kernel
def _tail_bits(line, c, level):
    """Bit k set when ``line[c + k] > level``, for the fewer than 64 pixels from c on."""
    bits = np.uint64(0)
    for k in range(len(line) - c):
        if line[c + k] > level:
            bits |= np.uint64(1) << np.uint64(k)
    return bits


@_kernel
def _scan(image, threshold):
    """Runs ``[row, x_start, x_end)`` (n, 3) int64, in raster order, of the pixels
    > ``threshold`` in a C-contiguous uint8 (h, w) image."""
    h, w = image.shape
    level = np.uint8(min(max(threshold, 0), 255))
    runs = np.empty((1024, 3), np.int64)
    n = row = np.int64(0)
    while True:
        n, row = _scan_rows(image, level, runs, n, row)
        if row == h:
            return runs[:n]
        runs = _grown(runs)


@_kernel
def _scan_rows(image, level, runs, n, first):
    """Write the runs of rows ``first``, ... at ``runs[n:]`` while there is room for a
    whole row's; return the run count and the first row not scanned."""
    h, w = image.shape
    for r in range(first, h):
        if n + (w + 1) // 2 > len(runs):
            return n, r
        line = image[r]
        open_at = -1  # start of a run that goes on past the pixels read so far
        full = w - w % _CHUNK
        for c in range(0, full, _CHUNK):
            bits = _bright_bits(line, c, level)
            if bits or open_at >= 0:
                n, open_at = _chunk_runs(bits, c, open_at, runs, n, r)
        if full < w:
            n, open_at = _chunk_runs(_tail_bits(line, full, level), full, open_at, runs, n, r)
        if open_at >= 0:
            _put(runs, n, r, open_at, w)
            n += 1
    return n, h


@_kernel
def union_find_root(parent, i):
    """The root of ``i`` in the union-find forest ``parent`` (compressing the path as it goes);
    for kernels."""
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@_kernel
def union_sets(parent, i, j):
    """Join the sets of ``i`` and ``j`` in ``parent``, the smaller root staying the root."""
    a, b = union_find_root(parent, i), union_find_root(parent, j)
    if a < b:
        parent[b] = a
    elif b < a:
        parent[a] = b


@_kernel
def _label(start, end, stride):
    """Union-find over raster-ordered runs ``[start, end)`` of keys ``row * stride + x``:
    each run's component's first run index (see :func:`label_runs`)."""
    n = len(start)
    parent = np.arange(n)
    above = 0
    for b in range(n):
        # Runs of the row above touching b: ending at or after b's start, starting at
        # or before b's end (column range widened by one pixel), a consecutive range.
        low = start[b] - stride
        while above < b and end[above] < low:
            above += 1
        high = end[b] - stride
        k = above
        while k < b and start[k] <= high:
            union_sets(parent, k, b)
            k += 1
    for i in range(n):
        # Parents precede their children, so parent[i] is already a root.
        parent[i] = parent[parent[i]]
    return parent


@_kernel
def _measure(root, runs, weight, weight_x, min_area, max_area):
    """Areas and centroids of the blobs of ``runs`` (n, 3) ``[row, x_start, x_end)``
    given each run's root and sums of the weight and weight * x; blobs within the
    area limits, in order of their root."""
    n = len(root)
    area = np.zeros(n, np.int64)
    total = np.zeros(n)
    sum_x = np.zeros(n)
    sum_y = np.zeros(n)
    for i in range(n):
        r = root[i]
        area[r] += runs[i, 2] - runs[i, 1]
        total[r] += weight[i]
        sum_x[r] += weight_x[i]
        sum_y[r] += weight[i] * runs[i, 0]
    count = 0
    for i in range(n):
        if root[i] == i and min_area <= area[i] <= max_area:
            count += 1
    xy = np.empty((count, 2))
    kept = np.empty(count, np.int64)
    m = 0
    for i in range(n):
        if root[i] == i and min_area <= area[i] <= max_area:
            xy[m, 0] = sum_x[i] / total[i]
            xy[m, 1] = sum_y[i] / total[i]
            kept[m] = area[i]
            m += 1
    return xy, kept


@_kernel
def _keys(runs, stride):
    """First and past-the-end keys ``row * stride + x`` of runs (n, 3)."""
    n = len(runs)
    start = np.empty(n, np.int64)
    end = np.empty(n, np.int64)
    for i in range(n):
        start[i] = runs[i, 0] * stride + runs[i, 1]
        end[i] = start[i] + runs[i, 2] - runs[i, 1]
    return start, end


@_kernel
def _image_run_sums(image, runs, threshold):
    """Per-run sums of the weight ``max(image - threshold, 0)`` and of weight * x."""
    n = len(runs)
    weight = np.empty(n)
    weight_x = np.empty(n)
    for i in range(n):
        line = image[runs[i, 0]]
        total = 0
        total_x = 0
        for x in range(runs[i, 1], runs[i, 2]):
            value = max(np.int64(line[x]) - threshold, 0)
            total += value
            total_x += value * x
        weight[i] = total
        weight_x[i] = total_x
    return weight, weight_x


@_kernel
def _binary_run_sums(runs):
    """Per-run pixel counts and sums of x."""
    n = len(runs)
    weight = np.empty(n)
    weight_x = np.empty(n)
    for i in range(n):
        weight[i] = runs[i, 2] - runs[i, 1]
        weight_x[i] = 0.5 * (runs[i, 1] + runs[i, 2] - 1) * weight[i]
    return weight, weight_x


@_kernel
def _detect(image, threshold, weighted, min_area, max_area):
    runs = _scan(image, threshold)
    if weighted:
        weight, weight_x = _image_run_sums(image, runs, threshold)
    else:
        weight, weight_x = _binary_run_sums(runs)
    stride = image.shape[1] + 1  # so that runs of adjacent rows never touch end to start
    start, end = _keys(runs, stride)
    return _measure(_label(start, end, stride), runs, weight, weight_x, min_area, max_area)


@_kernel
def _runs_above(runs, values, threshold, weighted):
    """The runs of pixels > ``threshold`` inside stored runs (n, 3) ``[row, start, stop)``
    with their ``values``, and each one's sums of weight and weight * x, as
    :func:`_scan` and :func:`_image_run_sums` (or :func:`_binary_run_sums`) give them on
    the painted image, when every pixel > ``threshold`` is in a stored run."""
    out = np.empty((len(values) // 2 + len(runs), 3), np.int64)
    weight = np.empty(len(out))
    weight_x = np.empty(len(out))
    n = 0
    k = 0
    for i in range(len(runs)):
        row = runs[i, 0]
        open_at = -1
        total = 0
        total_x = 0
        for x in range(runs[i, 1], runs[i, 2]):
            value = np.int64(values[k]) - threshold
            k += 1
            if value > 0:
                if open_at < 0:
                    open_at = x
                    total = 0
                    total_x = 0
                total += value
                total_x += value * x
            elif open_at >= 0:
                out[n, 0], out[n, 1], out[n, 2] = row, open_at, x
                weight[n], weight_x[n] = total, total_x
                n += 1
                open_at = -1
        if open_at >= 0:
            out[n, 0], out[n, 1], out[n, 2] = row, open_at, runs[i, 2]
            weight[n], weight_x[n] = total, total_x
            n += 1
    out = out[:n]
    if not weighted:
        weight, weight_x = _binary_run_sums(out)
        return out, weight, weight_x
    return out, weight[:n], weight_x[:n]


@_kernel
def _detect_runs(runs, values, width, threshold, weighted, min_area, max_area):
    """:func:`_detect` of the image that stored runs and their values paint."""
    found, weight, weight_x = _runs_above(runs, values, threshold, weighted)
    stride = width + 1
    start, end = _keys(found, stride)
    return _measure(_label(start, end, stride), found, weight, weight_x, min_area, max_area)


@_kernel
def _detect_many(images, threshold, weighted, min_area, max_area):
    """:func:`_detect` of each image of a tuple (a camera's batch), in one call."""
    found = []
    for image in images:
        found.append(_detect(image, threshold, weighted, min_area, max_area))
    return found


def _check_image(image: np.ndarray) -> np.ndarray:
    """A C-contiguous read-only view (or copy) of ``image``: the kernels are compiled for
    read-only images only, so writable and read-only frames share one compiled version."""
    image = np.asarray(image)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(
            f"image must be a (height, width) uint8 array, got shape {image.shape} "
            f"dtype {image.dtype}"
        )
    view = np.ascontiguousarray(image).view()
    view.flags.writeable = False
    return view


def _check_options(threshold: int, centroid: str) -> int:
    """The threshold as a Python int, after checking it and the centroid name."""
    if centroid not in CENTROIDS:
        raise ValueError(f"centroid must be one of {CENTROIDS}, got {centroid!r}")
    if not 0 <= threshold <= 255:
        raise ValueError(f"threshold must be 0-255, got {threshold}")
    return int(threshold)


def find_runs(image: np.ndarray, threshold: int) -> np.ndarray:
    """Horizontal runs of pixels brighter than ``threshold``.

    Parameters
    ----------
    image : (h, w) uint8
    threshold : int
        0-255; a pixel belongs to a run when its value is strictly greater.

    Returns
    -------
    runs : (n, 3) int32
        ``[row, x_start, x_end]`` with ``x_end`` exclusive, in raster order.
    """
    image = _check_image(image)
    threshold = _check_options(threshold, "binary")
    return _scan(image, threshold).astype(np.int32)


def label_runs(start: np.ndarray, length: np.ndarray, stride: int) -> np.ndarray:
    """Connected components (8-connectivity) of raster-ordered runs.

    Parameters
    ----------
    start : (n,) int64
        Each run's first pixel as ``row * stride + x``, ascending.
    length : (n,) int64
        Pixels in each run (>= 1); runs must not overlap.
    stride : int
        Greater than every run's ``x + length``, so that runs of adjacent rows
        never touch through the row ends.

    Returns
    -------
    root : (n,) int64
        For each run, the index of its component's first run in raster order.
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    start = np.ascontiguousarray(start, dtype=np.int64)
    return _label(start, start + np.ascontiguousarray(length, dtype=np.int64), int(stride))


def detect_blobs(
    image: np.ndarray,
    threshold: int,
    min_area_px: float = 0.0,
    max_area_px: float = np.inf,
    centroid: str = "weighted",
) -> POIs:
    """Find the bright blobs of one frame.

    Parameters
    ----------
    image : (h, w) uint8
    threshold : int
        0-255; a pixel belongs to a blob when its value is strictly greater.
    min_area_px, max_area_px : float
        Blobs with fewer or more pixels are dropped (limits inclusive).
    centroid : {"weighted", "binary"}
        ``"weighted"``: mean of pixel coordinates weighted by ``image - threshold``;
        ``"binary"``: plain mean of pixel coordinates (the original program's).

    Returns
    -------
    POIs
        ``xy`` (n, 2) centroids in pixels and ``area`` (n,) pixel counts, ordered by
        each blob's first pixel in raster order.
    """
    image = _check_image(image)
    threshold = _check_options(threshold, centroid)
    xy, area = _detect(
        image, threshold, centroid == "weighted", float(min_area_px), float(max_area_px)
    )
    return POIs(xy, area)


def blobs_from_runs(
    runs: np.ndarray,
    image: np.ndarray | None = None,
    *,
    threshold: int = 0,
    min_area: float = 0.0,
    max_area: float = np.inf,
    centroid: str = "weighted",
    weights: np.ndarray | None = None,
) -> POIs:
    """Blobs (8-connected) from horizontal runs, e.g. a camera's run-length stripes.

    Parameters
    ----------
    runs : (n, 3) int
        ``[row, x_start, x_end]``, ``x_end`` exclusive, non-empty and non-overlapping,
        in any order.
    image : (h, w) uint8, optional
        The frame the runs come from: with ``centroid="weighted"`` the pixel weights
        are ``image - threshold`` (clipped at 0) over each run.
    threshold : int
        Used with ``image`` for the weighted centroid.
    min_area, max_area : float
        Blob area limits in pixels, inclusive.
    centroid : {"weighted", "binary"}
    weights : (n,) or (n, 2) float, optional
        Per-run weight sums when there is no image, for the weighted centroid:
        column 0 the sum of the pixel weights (e.g. ``intensity - threshold``) over
        the run, column 1 the sum of weight * x. With column 0 only, each run's
        weight sits at the run's middle (exact in y, approximate in x).

    Returns
    -------
    POIs
        As :func:`detect_blobs`, ordered by each blob's first run in raster order.
    """
    if centroid not in CENTROIDS:
        raise ValueError(f"centroid must be one of {CENTROIDS}, got {centroid!r}")
    runs = np.asarray(runs)
    if runs.ndim != 2 or runs.shape[1] != 3:
        raise ValueError(f"runs must be (n, 3) [row, x_start, x_end], got shape {runs.shape}")
    if centroid == "weighted" and image is None and weights is None:
        raise ValueError("the weighted centroid needs the image or per-run weights")
    runs = np.ascontiguousarray(runs, dtype=np.int64)
    if weights is not None:
        weights = np.ascontiguousarray(weights, dtype=np.float64)
        if weights.shape not in ((len(runs),), (len(runs), 2)):
            raise ValueError(
                f"weights must be ({len(runs)},) or ({len(runs)}, 2), got shape {weights.shape}"
            )
    if len(runs) == 0:
        return POIs.empty()
    row, x_start, x_end = runs.T
    length = x_end - x_start
    if length.min() < 1 or x_start.min() < 0 or row.min() < 0:
        raise ValueError("runs must have x_start >= 0, row >= 0 and x_end > x_start")
    stride = int(x_end.max()) + 1
    start = row * stride + x_start
    if np.any(start[1:] < start[:-1]):
        order = np.argsort(start, kind="stable")
        start, runs, length = start[order], runs[order], length[order]
        weights = None if weights is None else weights[order]
    if np.any(start[1:] < start[:-1] + length[:-1]):
        raise ValueError("runs overlap")
    root = _label(start, start + length, stride)
    if centroid == "binary":
        weight, weight_x = _binary_run_sums(runs)
    elif image is not None:
        image = _check_image(image)
        h, w = image.shape
        if row.max() >= h or x_end.max() > w:
            raise ValueError(f"runs fall outside the {w}x{h} image")
        weight, weight_x = _image_run_sums(image, runs, int(threshold))
    elif weights.ndim == 2:
        weight, weight_x = weights[:, 0].copy(), weights[:, 1].copy()
    else:
        weight, weight_x = weights, weights * (runs[:, 1] + 0.5 * (length - 1))
    xy, area = _measure(root, runs, weight, weight_x, float(min_area), float(max_area))
    return POIs(xy, area)


def check_floor_threshold(threshold: int, floor: int, camera: str) -> None:
    """Raise :class:`InputError` when ``threshold`` is under ``floor - 1``: sparse frames at
    ``floor`` hold no pixel that such a threshold would also keep."""
    if threshold < floor - 1:
        raise InputError("threshold", f"{threshold} is under the floor of {camera}'s sparse "
                         f"frames ({floor}): they hold only pixels >= {floor}, so the lowest "
                         f"threshold is {floor - 1}")


def detect_sparse(
    frame: SparseFrame,
    threshold: int,
    min_area_px: float = 0.0,
    max_area_px: float = np.inf,
    centroid: str = "weighted",
) -> POIs:
    """:func:`detect_blobs` of a sparse frame, from its runs (the image is never painted).

    Exactly what :func:`detect_blobs` gives on ``frame.image`` when ``threshold >=
    frame.floor - 1``; below that the frame does not hold the pixels the threshold keeps,
    and :class:`~openmocap.errors.InputError` says so.
    """
    threshold = _check_options(threshold, centroid)
    check_floor_threshold(threshold, frame.floor, frame.camera)
    runs = np.ascontiguousarray(frame.runs, np.int64).reshape(-1, 3)
    xy, area = _detect_runs(runs, np.ascontiguousarray(frame.values, np.uint8),
                            int(frame.size[0]), threshold, centroid == "weighted",
                            float(min_area_px), float(max_area_px))
    return POIs(xy, area)


class ThresholdDetector(Detector):
    """The original program's detector, with a sub-pixel centroid by default.

    Uses ``settings.threshold``, ``settings.area_limits`` (percent of the image
    area) and ``settings.centroid``. Construction compiles (or loads from the
    on-disk cache) the detection kernels, so the first frame is not slow.
    """

    def __init__(self, settings: DetectionSettings | None = None) -> None:
        super().__init__(settings)
        _check_options(self.settings.threshold, self.settings.centroid)
        detect_blobs(np.zeros((1, 1), np.uint8), self.settings.threshold)
        self.detect_many([np.zeros((1, 1), np.uint8)] * DETECT_BATCH)

    def detect(self, image: np.ndarray) -> POIs:
        image = _check_image(image)
        h, w = image.shape
        settings = self.settings
        low, high = settings.area_limits(w, h)
        # detect_blobs without its checks, which the constructor made: this runs per frame.
        xy, area = _detect(image, int(settings.threshold), settings.centroid == "weighted",
                           float(low), float(high))
        return POIs(xy, area)

    def detect_many(self, images: list[np.ndarray]) -> list[POIs]:
        if len(images) != DETECT_BATCH:  # compiled for that many only (the read-ahead)
            return [self.detect(image) for image in images]
        batch = tuple(_check_image(image) for image in images)
        h, w = batch[0].shape
        if any(image.shape != (h, w) for image in batch):
            raise ValueError("detect_many needs frames of one size")
        low, high = self.settings.area_limits(w, h)
        found = _detect_many(batch, int(self.settings.threshold),
                             self.settings.centroid == "weighted", float(low), float(high))
        return [POIs(xy, area) for xy, area in found]

    def detect_frames(self, frames: list[Frame]) -> list[POIs]:
        from openmocap.cameras.sparse import SparseFrame

        if not frames or not all(isinstance(f, SparseFrame) for f in frames):
            return super().detect_frames(frames)
        settings = self.settings
        found = []
        for frame in frames:
            low, high = settings.area_limits(*frame.size)
            found.append(detect_sparse(frame, int(settings.threshold), float(low),
                                       float(high), settings.centroid))
        return found
