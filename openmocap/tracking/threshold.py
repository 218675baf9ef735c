"""Marker detection: threshold -> connected components -> area filter -> centroid.

The original program's method (thesis sections 3.4, 3.5 and 4.2), computed on
horizontal *runs* of bright pixels rather than on a label image, so that a frame
costs a few OpenCV passes plus numpy work proportional to the bright pixels:

1. ``cv2.threshold`` (to zero) writes the frame, read as one long line, into a
   scratch buffer, and ``cv2.findNonZero`` lists the bright pixels of that line:
   their flat indices ``row * width + x``, ascending. Consecutive indices form a
   run (split where a run would wrap from one row's end to the next's start).
2. A run touches the runs of the row above that overlap its column range
   widened by one pixel (8-connectivity): a consecutive range of runs whose
   first member ``np.searchsorted`` finds.
3. Touching runs are joined by a vectorized union-find over run indices:
   pointer jumping over "first run above" links, then, only where a run
   touches several runs above (a U closing), min-label propagation over those
   extra links.
4. Per-blob sums come from ``np.bincount`` over runs, from per-run sums made
   with one ``np.add.reduceat``; blobs outside the area limits are dropped and
   the rest get a centroid.

Cost: one threshold pass and one ``findNonZero`` over the frame, then numpy
work proportional to the bright pixels and runs, with no Python loop per pixel,
run or blob (``benchmarks/bench_detection.py`` prints the figures).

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

import threading

import cv2
import numpy as np

from openmocap.settings import DetectionSettings
from openmocap.tracking.base import Detector
from openmocap.types import POIs

CENTROIDS = ("weighted", "binary")

_WEIGHT_BITS = 20
"""Per-run sums of pixel weights and of weight * key are packed in one int64 (see
:func:`_run_sums`): the weight sum in the low bits."""

_buffers = threading.local()


def _check_image(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(
            f"image must be a (height, width) uint8 array, got shape {image.shape} "
            f"dtype {image.dtype}"
        )
    return np.ascontiguousarray(image)


def _check_options(threshold: int, centroid: str) -> int:
    """The threshold as a Python int, after checking it and the centroid name."""
    if centroid not in CENTROIDS:
        raise ValueError(f"centroid must be one of {CENTROIDS}, got {centroid!r}")
    if not 0 <= threshold <= 255:
        raise ValueError(f"threshold must be 0-255, got {threshold}")
    return int(threshold)


def _scratch(size: int) -> np.ndarray:
    """This thread's ``(1, size)`` uint8 scratch line."""
    cache = getattr(_buffers, "cache", None)
    if cache is None:
        cache = _buffers.cache = {}
    buffer = cache.get(size)
    if buffer is None:
        buffer = cache[size] = np.empty((1, size), dtype=np.uint8)
    return buffer


def _bright_keys(image: np.ndarray, threshold: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices ``row * w + x`` (int64, ascending) of the pixels > threshold, and
    the thresholded image as a ``(1, h * w)`` line (valid until this thread's next call)."""
    line = _scratch(image.size)
    if threshold >= 255 or image.size == 0:
        return np.empty(0, dtype=np.int64), line
    # To-zero keeps every pixel > threshold (so >= 1, non-zero) and zeroes the rest.
    cv2.threshold(image.reshape(1, -1), threshold, 0, cv2.THRESH_TOZERO, dst=line)
    points = cv2.findNonZero(line)
    if points is None:
        return np.empty(0, dtype=np.int64), line
    # The (x, y = 0) int32 pairs of a one-row image, read as little-endian int64, are x.
    if np.little_endian:
        return points.reshape(-1).view(np.int64), line
    return points.reshape(-1, 2)[:, 0].astype(np.int64), line


def _runs_of_keys(
    keys: np.ndarray, line: np.ndarray, width: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split ascending flat indices into runs: consecutive indices within one row.

    Returns the index into ``keys`` of each run's first pixel, the run's first
    flat index and its length.
    """
    count = len(keys)
    is_start = np.empty(count + 1, dtype=bool)
    is_start[0] = is_start[count] = True
    np.not_equal(keys[1:] - keys[:-1], 1, out=is_start[1:count])
    image = line.reshape(-1, width)
    if len(image) > 1 and np.minimum(image[:-1, -1], image[1:, 0]).any():
        # Some run would continue from a row's last pixel onto the next row's first.
        is_start[:count] |= keys % width == 0
    bounds = np.flatnonzero(is_start)
    first = bounds[:-1]
    return first, keys[first], bounds[1:] - first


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
    keys, line = _bright_keys(image, threshold)
    if len(keys) == 0:
        return np.empty((0, 3), dtype=np.int32)
    _, start, length = _runs_of_keys(keys, line, image.shape[1])
    row, x = np.divmod(start, image.shape[1])
    return np.stack((row, x, x + length), axis=1).astype(np.int32)


def _roots(parent: np.ndarray) -> np.ndarray:
    """Roots of a forest given as parent indices, each parent <= its child."""
    # Pointer jumping; five jumps settle chains of 32 runs (blobs 32 rows tall) unchecked.
    for _ in range(5):
        parent = parent[parent]
    while True:
        grand = parent[parent]
        if (grand == parent).all():
            return grand
        parent = grand[grand]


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
    root : (n,) intp
        For each run, the index of its component's first run in raster order.
    """
    n = len(start)
    end = start + length
    # The runs of the row above touching run b are those ending at or after its start (last
    # pixel >= x_start - 1) and starting at or before its end (first pixel <= x_end): a
    # consecutive range from `first`, which is at most b itself.
    first = np.searchsorted(end, start - stride)
    reach = end - stride
    index = np.arange(n)
    root = _roots(np.where(start.take(first) <= reach, first, index))
    if (start.take(np.minimum(first + 1, n - 1)) <= reach).any():
        root = _merge(root, first, np.searchsorted(start, reach, side="right"))
    return root


def _merge(root: np.ndarray, first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """Join the trees that a run touching several runs above connects.

    Run b touches runs ``first[b]`` to ``last[b] - 1`` of the row above; ``root``
    are the roots of the forest that only joined each run to ``first[b]``.
    """
    runs = np.flatnonzero(last - first > 1)
    left = first[runs]
    links = last[runs] - left - 1  # run b joins (first + j, first + j + 1), j < links
    if links.max() > 1:
        left = np.repeat(left, links) + (
            np.arange(links.sum()) - np.repeat(np.cumsum(links) - links, links)
        )
    a, b = root[left], root[left + 1]
    # Min-label propagation over these links between roots; a label never exceeds its index.
    label = np.arange(len(root))
    while True:
        la, lb = label[a], label[b]
        if np.array_equal(la, lb):
            # Each component's label is its smallest root: its first run in raster order.
            return label[root]
        low = np.minimum(la, lb)
        np.minimum.at(label, la, low)
        np.minimum.at(label, lb, low)
        label = label[label]


def _run_sums(
    line: np.ndarray, keys: np.ndarray, first: np.ndarray, threshold: int, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-run sums of the weight ``value - threshold`` and of weight * key.

    ``first`` indexes each run's first key; a run has fewer than ``width`` pixels.
    """
    weight = line.take(keys)
    weight -= threshold
    # Packed: sum of weight * (key << 20 | 1), the weight sum below bit 20, needs
    # width * 255 < 2**20 and the weight * key sums of one run below 2**43.
    if width * 255 < (1 << _WEIGHT_BITS) and 255.0 * width * line.shape[1] < 2.0**43:
        packed = keys << _WEIGHT_BITS
        packed |= 1
        np.multiply(weight, packed, out=packed)
        packed = np.add.reduceat(packed, first)
        return packed & ((1 << _WEIGHT_BITS) - 1), packed >> _WEIGHT_BITS
    weight = weight.astype(np.float64)
    return np.add.reduceat(weight, first), np.add.reduceat(weight * keys, first)


def _measure(
    root: np.ndarray,
    length: np.ndarray,
    row: np.ndarray,
    weight: np.ndarray,
    weight_key: np.ndarray,
    stride: int,
    min_area: float,
    max_area: float,
) -> POIs:
    """Blob areas and centroids from per-run sums; ``key = row * stride + x``."""
    n = len(root)
    area = np.bincount(root, length, n)
    # Non-root indices have area 0, so a minimum of 1 drops them.
    keep = (area >= max(min_area, 1)) & (area <= max_area)
    total = np.bincount(root, weight, n)[keep]
    sum_y = np.bincount(root, weight * row, n)[keep]
    xy = np.empty((len(total), 2))
    xy[:, 0] = (np.bincount(root, weight_key, n)[keep] - stride * sum_y) / total
    xy[:, 1] = sum_y / total
    return POIs(xy, area[keep].astype(np.int64))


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
    keys, line = _bright_keys(image, threshold)
    if len(keys) == 0:
        return POIs.empty()
    width = image.shape[1]
    first, start, length = _runs_of_keys(keys, line, width)
    row = start // width
    # Labelling needs a stride wider than the image so rows do not touch end to start.
    root = label_runs(start + row, length, width + 1)
    if centroid == "weighted":
        weight, weight_key = _run_sums(line, keys, first, threshold, width)
    else:
        weight = length
        weight_key = (start + 0.5 * (length - 1)) * length
    return _measure(root, length, row, weight, weight_key, width, min_area_px, max_area_px)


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
    runs = runs.astype(np.int64)
    if weights is not None:
        weights = np.asarray(weights, dtype=np.float64)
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
        start, row, x_start, length = start[order], row[order], x_start[order], length[order]
        runs = runs[order]
        weights = None if weights is None else weights[order]
    if np.any(start[1:] < start[:-1] + length[:-1]):
        raise ValueError("runs overlap")
    root = label_runs(start, length, stride)
    if centroid == "binary":
        weight = length.astype(np.float64)
        weight_x = (x_start + 0.5 * (length - 1)) * length
    elif image is not None:
        weight, weight_x = _run_weights_from_image(_check_image(image), runs, threshold)
    elif weights.ndim == 2:
        weight, weight_x = weights[:, 0], weights[:, 1]
    else:
        weight, weight_x = weights, weights * (x_start + 0.5 * (length - 1))
    weight_key = weight_x + weight * (row * stride)
    return _measure(root, length, row, weight, weight_key, stride, min_area, max_area)


def _run_weights_from_image(
    image: np.ndarray, runs: np.ndarray, threshold: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-run sums of ``max(image - threshold, 0)`` and of that times x."""
    h, w = image.shape
    row, x_start, x_end = runs.T
    if row.max() >= h or x_end.max() > w:
        raise ValueError(f"runs fall outside the {w}x{h} image")
    length = x_end - x_start
    first = np.cumsum(length) - length
    run_of_pixel = np.repeat(np.arange(len(runs)), length)
    x = x_start[run_of_pixel] + (np.arange(int(length.sum())) - first[run_of_pixel])
    weight = np.maximum(image[row[run_of_pixel], x].astype(np.float64) - threshold, 0.0)
    return np.add.reduceat(weight, first), np.add.reduceat(weight * x, first)


class ThresholdDetector(Detector):
    """The original program's detector, with a sub-pixel centroid by default.

    Uses ``settings.threshold``, ``settings.area_limits`` (percent of the image
    area) and ``settings.centroid``.
    """

    def __init__(self, settings: DetectionSettings | None = None) -> None:
        super().__init__(settings)
        _check_options(self.settings.threshold, self.settings.centroid)

    def detect(self, image: np.ndarray) -> POIs:
        image = _check_image(image)
        h, w = image.shape
        low, high = self.settings.area_limits(w, h)
        return detect_blobs(image, self.settings.threshold, low, high, self.settings.centroid)
