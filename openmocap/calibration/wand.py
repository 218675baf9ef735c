"""Finding the calibration wand (SPEC section 6) among each camera's POIs, frame by frame.

The wand carries three collinear markers at 0, 180 and 500 mm along the
stick. In an image they are three POIs nearly on a line (lens distortion bends
it slightly), with the middle one at a fraction ``s`` of the way from one end
to the other. A perspective view moves ``s`` away from 180 / 500 = 0.36 when
the stick points along the line of sight (to about 0.30-0.42 for a 500 mm
wand tilted steeply 2-3 m away), so the fraction is matched with a tolerance;
the end nearer the middle marker is the wand's 0 mm end.

Every candidate triple of every frame is scored at once: the POIs of a
camera's frames are padded into one ``(F, P, 2)`` array (NaN beyond each
frame's count) and each ordered choice of two ends and a middle is tested
in one numpy pass.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import permutations

import cv2
import numpy as np

from openmocap.errors import InputError

MIDDLE_FRACTION = 180.0 / 500.0
"""Where the middle marker sits between the end markers (0 at the 0 mm end)."""


@dataclass
class WandSamples:
    """Where each camera saw the wand, frame by frame.

    Attributes
    ----------
    cameras : list of str, length C
    sizes : list of (width, height) px
    pixels : (C, F, 3, 2) float64
        The 0 mm, middle and far-end markers, distorted pixels; NaN where the
        camera did not see the whole wand in that frame.
    frames : (F,) int64
        The take's frame index of each sample.
    ratios : (C,) float64
        Per camera, the median middle-marker fraction of every three collinear
        POIs it saw (whether or not they matched): a wand with another spacing
        shows here.
    """

    cameras: list[str]
    sizes: list[tuple[int, int]]
    pixels: np.ndarray
    frames: np.ndarray
    ratios: np.ndarray

    @property
    def found(self) -> np.ndarray:
        """(C, F) bool: where each camera saw the wand."""
        return np.isfinite(self.pixels).all(axis=(2, 3))

    @property
    def counts(self) -> np.ndarray:
        """(C,) int: frames in which each camera saw the wand."""
        return self.found.sum(axis=1)


def pad_pois(xy: Sequence[np.ndarray]) -> np.ndarray:
    """Per-frame POI positions (each ``(n_i, 2)`` px) -> ``(F, max n_i, 2)``, NaN padded."""
    width = max((len(p) for p in xy), default=0)
    out = np.full((len(xy), width, 2), np.nan)
    for i, p in enumerate(xy):
        out[i, : len(p)] = p
    return out


def find_wand(
    xy: np.ndarray,
    *,
    middle_fraction: float = MIDDLE_FRACTION,
    fraction_tolerance: float = 0.075,
    line_tolerance: float = 0.02,
    min_length_px: float = 12.0,
    max_pois: int = 12,
    size: tuple[int, int] | None = None,
    border_px: float = 6.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Pick the wand's three markers in each frame.

    Parameters
    ----------
    xy : (F, P, 2) float64
        POI positions of F frames of one camera, px, NaN beyond each frame's
        POIs (see :func:`pad_pois`).
    middle_fraction : the middle marker's place between the ends (0.36).
    fraction_tolerance : accepted deviation of the observed fraction.
    line_tolerance : accepted distance of the middle POI from the line
        through the ends, as a fraction of the wand's length in the image
        (at least 1.5 px).
    min_length_px : shorter wand images (seen end-on) are refused.
    max_pois : frames with more POIs than this are skipped (not a wand take).
    size, border_px : with the image (width, height), a wand with a marker
        centre within ``border_px`` of the edge is refused: a marker cut by the
        edge has its centroid pulled inwards.

    Returns
    -------
    wand : (F, 3, 2) float64
        The 0 mm end, middle and far end, px; NaN where no unique triple fits.
    fraction : (F,) float64
        The middle fraction of the straightest three collinear POIs of each
        frame, matched or not (NaN where there are none).
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 3 or xy.shape[2] != 2:
        raise ValueError(f"xy must be (F, P, 2), got {xy.shape}")
    n_frames, n_pois = xy.shape[:2]
    wand = np.full((n_frames, 3, 2), np.nan)
    fraction = np.full(n_frames, np.nan)
    if n_pois < 3:
        return wand, fraction
    xy = xy[:, : max(max_pois, 3)]
    count = np.isfinite(xy).all(axis=2).sum(axis=1)
    triples = np.array(list(permutations(range(xy.shape[1]), 3)))
    triples = triples[triples[:, 0] < triples[:, 2]]  # each end pair once; the middle is [:, 1]
    a, m, b = (xy[:, triples[:, i]] for i in range(3))  # (F, T, 2)
    ab = b - a
    length2 = (ab**2).sum(axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = ((m - a) * ab).sum(axis=2) / length2
        off_line = np.abs(ab[..., 0] * (m - a)[..., 1] - ab[..., 1] * (m - a)[..., 0])
        off_line /= np.sqrt(length2)
        length = np.sqrt(length2)
        straight = (off_line <= np.maximum(line_tolerance * length, 1.5)) & (s > 0) & (s < 1)
        straight &= length >= min_length_px
    near = np.minimum(s, 1.0 - s)
    deviation = np.abs(near - middle_fraction)
    fits = straight & (deviation <= fraction_tolerance)
    fits &= (count <= max_pois)[:, None]

    score = np.where(straight, off_line / np.maximum(length, 1.0), np.inf)
    best_line = np.argmin(score, axis=1)
    rows = np.arange(n_frames)
    has_line = np.isfinite(score[rows, best_line])
    fraction[has_line] = near[rows, best_line][has_line]

    n_fit = fits.sum(axis=1)
    unique = n_fit == 1
    pick = np.argmax(fits, axis=1)
    if unique.any():
        f = np.flatnonzero(unique)
        k = pick[f]
        ends_swapped = s[f, k] > 0.5
        first = np.where(ends_swapped, triples[k, 2], triples[k, 0])
        last = np.where(ends_swapped, triples[k, 0], triples[k, 2])
        wand[f, 0] = xy[f, first]
        wand[f, 1] = xy[f, triples[k, 1]]
        wand[f, 2] = xy[f, last]
    if size is not None:
        w, h = size
        x, y = wand[..., 0], wand[..., 1]
        cut = ((x < border_px) | (x > w - 1 - border_px) | (y < border_px)
               | (y > h - 1 - border_px)).any(axis=1)
        wand[cut] = np.nan
    return wand, fraction


def drop_static(pois_xy: Sequence[np.ndarray], size: tuple[int, int],
                min_fraction: float = 0.2, min_frames: int = 50) -> list[np.ndarray]:
    """Each frame's POIs ``(n, 2)`` px without those that sit still over the take.

    A POI is static clutter (a reflection, a glint) when POIs fall within about
    a pixel of it in at least ``min_fraction`` of the frames (and ``min_frames``):
    a waved wand's markers do not stay put that long, but two of them and a
    glint can line up like a wand.
    """
    w, h = size
    if not len(pois_xy):
        return []
    counts = np.array([len(p) for p in pois_xy])
    if counts.sum() == 0:
        return list(pois_xy)
    xy = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in pois_xy])
    col = np.clip(np.rint(xy[:, 0]).astype(np.int64), 0, w - 1)
    row = np.clip(np.rint(xy[:, 1]).astype(np.int64), 0, h - 1)
    frame = np.repeat(np.arange(len(pois_xy)), counts)
    # One count per frame and pixel, then summed over each 3 x 3 neighbourhood.
    cells = np.unique(np.stack([frame, row * w + col]), axis=1)[1]
    hist = np.bincount(cells, minlength=w * h).reshape(h, w).astype(np.float32)
    hist = cv2.boxFilter(hist, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
    static = hist[row, col] >= max(min_frames, min_fraction * len(pois_xy))
    keep = np.split(~static, np.cumsum(counts)[:-1])
    return [np.asarray(p).reshape(-1, 2)[k] for p, k in zip(pois_xy, keep, strict=True)]


def wand_samples_from_pois(
    pois_xy: Sequence[Sequence[np.ndarray]],
    cameras: Sequence[str],
    sizes: Sequence[tuple[int, int]],
    *,
    middle_fraction: float = MIDDLE_FRACTION,
    frames: np.ndarray | None = None,
) -> WandSamples:
    """Wand samples from POIs: ``pois_xy[c][f]`` is camera c's ``(n, 2)`` POIs in frame f, px.

    Static POIs are dropped first (:func:`drop_static`), then the wand is found
    in each frame (:func:`find_wand`).
    """
    if len(pois_xy) != len(cameras) or len(sizes) != len(cameras):
        raise ValueError("pois_xy, cameras and sizes must have one entry per camera")
    n_frames = min((len(p) for p in pois_xy), default=0)
    pixels = np.full((len(cameras), n_frames, 3, 2), np.nan)
    ratios = np.full(len(cameras), np.nan)
    for c, per_frame in enumerate(pois_xy):
        moving = drop_static(per_frame[:n_frames], tuple(sizes[c]))
        wand, fraction = find_wand(pad_pois(moving), middle_fraction=middle_fraction,
                                   size=tuple(sizes[c]))
        pixels[c] = wand
        if np.isfinite(fraction).any():
            ratios[c] = float(np.nanmedian(fraction))
    index = np.arange(n_frames) if frames is None else np.asarray(frames, dtype=np.int64)
    return WandSamples(list(cameras), [tuple(s) for s in sizes], pixels, index, ratios)


def check_wand_samples(
    samples: WandSamples, where: str, *, middle_fraction: float = MIDDLE_FRACTION,
    min_frames: int = 20,
) -> None:
    """Raise :class:`InputError` for wand samples the calibration cannot use.

    Reports a wand whose middle marker sits elsewhere than ``middle_fraction``
    (another wand), fewer than two cameras, and names a camera that never (or
    in fewer than ``min_frames`` frames) saw the wand.
    """
    counts = samples.counts
    n_frames = samples.pixels.shape[1]
    ratios = samples.ratios[np.isfinite(samples.ratios)]
    if len(ratios) and abs(float(np.median(ratios)) - middle_fraction) > 0.04:
        r = float(np.median(ratios))
        raise InputError(
            where,
            f"the wand's middle marker sits at {r:.2f} of its length, not {middle_fraction:.2f} "
            "(markers at 0, 180 and 500 mm): a different wand?",
        )
    if len(samples.cameras) < 2:
        raise InputError(where, "wand calibration needs at least 2 cameras, the take has "
                         f"{len(samples.cameras)}")
    seen = counts >= min_frames
    if seen.sum() < 2:
        found = ", ".join(f"{c} {n}" for c, n in zip(samples.cameras, counts, strict=True))
        raise InputError(where, f"fewer than 2 cameras saw the wand in {min_frames} frames or "
                         f"more (frames with the wand: {found}; is this a wand take?)")
    for name, n, ok in zip(samples.cameras, counts, seen, strict=True):
        if n == 0:
            raise InputError(f"camera {name}", f"never sees the wand (0 of {n_frames} frames)")
        if not ok:
            raise InputError(f"camera {name}", f"sees the wand in only {n} of {n_frames} frames "
                             f"(at least {min_frames} are needed)")
