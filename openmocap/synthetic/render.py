"""Images of retro-reflective markers as an infrared camera sees them.

What the renderer assumes (and so what a detector may rely on):

- A marker's image is a uniformly bright disk centred on the projection of
  the marker's centre. Its radius is the sphere's, ``f * (diameter / 2) /
  depth`` px (the slight elongation off-axis is ignored), grown in
  quadrature by ``bloom_px`` for lens blur and bloom, so that a marker 6 m
  away still lights a few pixels, as on a real camera. Pixel
  ``image[r, c]`` covers the square ``[c - 0.5, c + 0.5] x [r - 0.5, r + 0.5]``
  and receives ``peak`` times the exact fraction of that square the disk
  covers (area coverage, computed in closed form), so the intensity-weighted
  centroid of an isolated disk is its centre to better than 0.01 px.
- Around the disk a faint halo (lens flare) falls off as a Gaussian of the
  distance outside the disk edge: ``halo_fraction * peak`` at and under the
  disk, standard deviation ``halo_radius`` px outside it. With the default
  style it stays far below the detection threshold and is radially
  symmetric, so it does not bias a centroid.
- Everything sits on a flat ``background`` with additive Gaussian sensor
  noise of ``noise_sigma`` DN, then is rounded and clipped to 0-255. The
  default peak (200 DN over a 12 DN background) does not saturate, so
  intensity weighting stays linear. Overlapping markers add up.
- There is no motion blur, vignetting or defocus.

Noise comes from a bank of pre-drawn noise frames read at random offsets,
so a frame costs no fresh normal deviates.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np


@dataclass(frozen=True)
class RenderStyle:
    """How markers and the sensor look. Intensities in digital numbers (DN, 0-255)."""

    background: float = 12.0
    """Level of an unlit pixel."""
    noise_sigma: float = 2.0
    """Standard deviation of the additive Gaussian sensor noise."""
    peak: float = 200.0
    """What a pixel fully covered by a marker adds to the background."""
    halo_fraction: float = 0.06
    """Halo level under and at the edge of the disk, as a fraction of ``peak``."""
    halo_radius: float = 1.2
    """Standard deviation (px) of the halo's Gaussian fall-off outside the disk."""
    marker_diameter: float = 14.0
    """Marker diameter, mm (what the radius in pixels is computed from)."""
    bloom_px: float = 1.0
    """Lens blur and sensor bloom: the drawn radius is the geometric one grown in
    quadrature by this (px), so a far marker still lights a few pixels."""

    def radius_px(self, focal_px: float | np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Drawn marker radius (px) at ``depth`` (mm along the optical axis)."""
        geometric = np.asarray(focal_px) * (self.marker_diameter / 2.0) / np.asarray(depth)
        return np.hypot(geometric, self.bloom_px)

    @property
    def reach(self) -> float:
        """How far (px) outside a disk's edge its halo still adds light."""
        return 3.0 * self.halo_radius if self.halo_fraction > 0 else 0.0


@dataclass
class Clutter:
    """Static light that is not a marker, the same in every frame of one camera.

    Attributes
    ----------
    size : (width, height) px
    index : (k,) int64 flat pixel indices (``r * width + c``) that receive light
    value : (k,) float32 DN added at ``index``
    hot : (h,) int64 flat indices of hot pixels, always 255
    """

    size: tuple[int, int]
    index: np.ndarray
    value: np.ndarray
    hot: np.ndarray

    @classmethod
    def random(
        cls,
        size: tuple[int, int],
        seed: int,
        avoid: np.ndarray | None = None,
        *,
        style: RenderStyle | None = None,
        reflection_area: float = 3500.0,
        n_hot: int = 4,
        glint_radius: float = 2.5,
    ) -> Clutter:
        """One large reflection, ``n_hot`` hot pixels and one marker-sized glint.

        The reflection is a saturated irregular blob of about
        ``reflection_area`` px (larger than any marker's image, more than the
        default detector's largest blob); the glint is a static disk drawn as
        a marker of ``glint_radius`` px. They are placed away from the
        ``avoid`` pixels ``(n, 2)`` (e.g. every position a marker takes).
        """
        style = style or RenderStyle()
        w, h = size
        rng = np.random.default_rng(seed)
        blocked = np.zeros((h, w), np.uint8)
        if avoid is not None and len(avoid):
            xy = np.round(np.asarray(avoid, dtype=np.float64).reshape(-1, 2)).astype(np.int64)
            ok = (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
            blocked[xy[ok, 1], xy[ok, 0]] = 1
        scale = 1.2 * np.sqrt(reflection_area / np.pi)
        cx, cy = _free_spot(blocked, rng, clearance=1.6 * scale + 8, border=1.6 * scale)
        index, value = _reflection(size, (cx, cy), reflection_area, rng)
        blocked.reshape(-1)[index] = 1
        gx, gy = _free_spot(blocked, rng, clearance=glint_radius + style.reach + 12,
                            border=glint_radius + style.reach + 4)
        g_index, g_value = marker_light(size, np.array([[gx, gy]]), np.array([glint_radius]),
                                        style)
        blocked.reshape(-1)[g_index] = 1
        hot = []
        for _ in range(n_hot):
            hx, hy = _free_spot(blocked, rng, clearance=4, border=2)
            hot.append(int(round(hy)) * w + int(round(hx)))
            blocked.reshape(-1)[hot[-1]] = 1
        index = np.concatenate([index, g_index])
        value = np.concatenate([value, g_value.astype(np.float32)])
        return cls((w, h), index, value, np.array(hot, dtype=np.int64))

    @property
    def mask(self) -> np.ndarray:
        """(height, width) bool: the pixels clutter lights (hot pixels included)."""
        w, h = self.size
        m = np.zeros(w * h, bool)
        m[self.index[self.value >= 1.0]] = True
        m[self.hot] = True
        return m.reshape(h, w)


def _free_spot(
    blocked: np.ndarray, rng: np.random.Generator, clearance: float, border: float
) -> tuple[float, float]:
    """A random (x, y) at least ``clearance`` px from blocked pixels and ``border`` from the edge.

    Falls back to the freest spot when none is that clear.
    """
    h, w = blocked.shape
    if blocked.any():
        dist = cv2.distanceTransform((blocked == 0).astype(np.uint8), cv2.DIST_L2, 5)
    else:
        dist = np.full((h, w), np.inf, np.float32)
    b = int(np.ceil(border))
    inner = np.full((h, w), -1.0, np.float32)
    if 2 * b < h and 2 * b < w:
        inner[b : h - b, b : w - b] = dist[b : h - b, b : w - b]
    else:
        inner = dist.astype(np.float32)
    ys, xs = np.nonzero(inner >= clearance)
    if len(ys):
        k = rng.integers(len(ys))
        return float(xs[k]), float(ys[k])
    y, x = np.unravel_index(int(np.argmax(inner)), inner.shape)
    return float(x), float(y)


def _reflection(
    size: tuple[int, int], centre: tuple[float, float], area: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A saturated blob of about ``area`` px: the union of a few random ellipses, soft-edged."""
    n = 6
    angles = rng.uniform(0, 2 * np.pi, n)
    shape = (rng.uniform(0.0, 0.55, n), rng.uniform(0.45, 0.8, n), rng.uniform(0.3, 0.6, n),
             rng.uniform(0, np.pi, n))
    scale = np.sqrt(area / np.pi)
    index, level = _ellipses(size, centre, scale, angles, *shape)
    # The union's area varies with the draw: scale it once to the requested area.
    scale *= np.sqrt(area / max(np.count_nonzero(level >= 255), 1))
    return _ellipses(size, centre, scale, angles, *shape)


def _ellipses(size: tuple[int, int], centre: tuple[float, float], scale: float,
              angles: np.ndarray, reach: np.ndarray, a: np.ndarray, b: np.ndarray,
              tilt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w, h = size
    cx = centre[0] + reach * scale * np.cos(angles)
    cy = centre[1] + reach * scale * np.sin(angles)
    half = int(np.ceil(1.6 * scale))
    x0, y0 = int(round(centre[0])) - half, int(round(centre[1])) - half
    y1, x1 = min(y0 + 2 * half + 1, h), min(x0 + 2 * half + 1, w)
    ys, xs = np.mgrid[max(y0, 0) : y1, max(x0, 0) : x1]
    dx = xs[..., None] - cx
    dy = ys[..., None] - cy
    u = dx * np.cos(tilt) + dy * np.sin(tilt)
    v = -dx * np.sin(tilt) + dy * np.cos(tilt)
    inside = (1.0 - (u / (a * scale)) ** 2 - (v / (b * scale)) ** 2).max(axis=-1)
    level = np.clip(inside / 0.12, 0.0, 1.0) * 300.0
    keep = level > 0
    return (ys[keep] * w + xs[keep]).astype(np.int64), level[keep].astype(np.float32)


def _primitive(u: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Odd part of the area under the half-chord: ``integral_0^u sqrt(r^2 - t^2) dt``."""
    return 0.5 * (u * np.sqrt(np.maximum(r * r - u * u, 0.0)) + r * r * np.arcsin(u / r))


def _quadrant_area(a: np.ndarray, b: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Area of the disk of radius ``r`` at the origin where ``x <= a`` and ``y <= b``."""
    a = np.clip(a, -r, r)
    b = np.clip(b, -r, r)
    w = np.sqrt(np.maximum(r * r - b * b, 0.0))
    inner = np.clip(a, -w, w)
    qw = _primitive(w, r)
    area = _primitive(inner, r) + qw + b * (inner + w)
    upper = b > 0
    if upper.any():
        extra = (2.0 * _primitive(np.minimum(a, -w), r) + 2.0 * _primitive(np.maximum(a, w), r)
                 - 2.0 * qw + 0.5 * np.pi * r * r)
        area = np.where(upper, area + extra, area)
    return area


def disk_coverage(dx: np.ndarray, dy: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Exact fraction of the unit pixel square centred at ``(dx, dy)`` inside a disk.

    ``dx, dy`` are the pixel centre's offsets from the disk centre, ``r`` the
    disk radius (all px, broadcastable).
    """
    dx, dy, r = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (dx, dy, r)))
    out = np.zeros(dx.shape)
    ax, ay = np.abs(dx), np.abs(dy)
    near = np.hypot(np.maximum(ax - 0.5, 0.0), np.maximum(ay - 0.5, 0.0))
    far = np.hypot(ax + 0.5, ay + 0.5)
    out[far <= r] = 1.0
    edge = (near < r) & (far > r)
    if edge.any():
        x, y, rr = dx[edge], dy[edge], r[edge]
        out[edge] = (
            _quadrant_area(x + 0.5, y + 0.5, rr) - _quadrant_area(x - 0.5, y + 0.5, rr)
            - _quadrant_area(x + 0.5, y - 0.5, rr) + _quadrant_area(x - 0.5, y - 0.5, rr)
        )
    return np.clip(out, 0.0, 1.0)


def marker_light(
    size: tuple[int, int], xy: np.ndarray, radius: np.ndarray, style: RenderStyle
) -> tuple[np.ndarray, np.ndarray]:
    """The light (DN) markers add to an image, as flat pixel indices and values.

    Parameters
    ----------
    size : (width, height) px
    xy : (n, 2) float64 marker centres, px
    radius : (n,) float64 disk radii, px

    Returns
    -------
    index : (k,) int64 flat indices ``r * width + c`` (repeats where markers overlap)
    value : (k,) float64 DN to add at each
    """
    w, h = size
    xy = np.asarray(xy, dtype=np.float64)
    radius = np.asarray(radius, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or radius.shape != (len(xy),):
        raise ValueError(f"xy must be (n, 2) and radius (n,), got {xy.shape} and {radius.shape}")
    if not (np.isfinite(xy).all() and np.isfinite(radius).all() and (radius >= 0).all()):
        raise ValueError("xy and radius must be finite, radius >= 0")
    if len(xy) == 0:
        return np.empty(0, np.int64), np.empty(0)
    half = np.ceil(radius + style.reach + 0.5).astype(np.int64)
    width = 2 * half + 1
    counts = width * width
    owner = np.repeat(np.arange(len(xy)), counts)
    local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    row, col = np.divmod(local, width[owner])
    left = np.round(xy[:, 0]).astype(np.int64) - half
    top = np.round(xy[:, 1]).astype(np.int64) - half
    px = left[owner] + col
    py = top[owner] + row
    if np.any((left < 0) | (top < 0) | (left + width > w) | (top + width > h)):
        inside = (px >= 0) & (px < w) & (py >= 0) & (py < h)
        owner, px, py = owner[inside], px[inside], py[inside]
    dx = px - xy[owner, 0]
    dy = py - xy[owner, 1]
    r = radius[owner]
    d = np.hypot(dx, dy)
    if style.halo_fraction > 0:
        outside = np.maximum(d - r, 0.0) * (1.0 / style.halo_radius)
        value = (style.peak * style.halo_fraction) * np.exp(-0.5 * outside * outside)
    else:
        value = np.zeros(len(d))
    # Only pixels within half a diagonal of the disk can overlap it.
    core = np.flatnonzero(d < r + 0.7072)
    value[core] += style.peak * disk_coverage(dx[core], dy[core], r[core])
    keep = value > 1e-3
    return (py[keep] * w + px[keep]), value[keep]


@lru_cache(maxsize=8)
def _noise_bank(n_pixels: int, background: float, sigma: float) -> np.ndarray:
    """(3 n_pixels,) uint8 background plus noise; any n_pixels-long slice is one noise frame."""
    rng = np.random.default_rng(0x0CA9)
    bank = background + sigma * rng.standard_normal(3 * n_pixels, dtype=np.float32)
    bank = np.clip(np.rint(bank), 0, 255).astype(np.uint8)
    bank.flags.writeable = False
    return bank


def render_markers(
    size: tuple[int, int],
    xy: np.ndarray,
    radius: np.ndarray,
    rng: np.random.Generator,
    style: RenderStyle = RenderStyle(),  # noqa: B008 - frozen dataclass
    clutter: Clutter | None = None,
) -> np.ndarray:
    """One camera image of markers (see the module docstring for the model).

    Parameters
    ----------
    size : (width, height) px
    xy : (n, 2) float64 marker centres, px (pixel centres at integers)
    radius : (n,) float64 disk radii, px
    rng : numpy Generator, picks the noise frame
    style : RenderStyle
    clutter : Clutter, optional, static light added under the markers

    Returns
    -------
    (height, width) uint8
    """
    index, value = pixel_light(size, xy, radius, style)
    return render_light(size, index, value, rng, style, clutter)


def pixel_light(
    size: tuple[int, int], xy: np.ndarray, radius: np.ndarray, style: RenderStyle
) -> tuple[np.ndarray, np.ndarray]:
    """The light of :func:`marker_light`, summed per pixel, without what cannot change a pixel.

    Light under 0.5 DN never changes a rounded pixel, so it is left out:
    :func:`render_light` with these gives exactly :func:`render_markers`' image.

    Returns
    -------
    index : (k,) int64 distinct flat pixel indices, ascending
    value : (k,) float64 DN to add at each (>= 0.5)
    """
    index, value = marker_light(size, xy, radius, style)
    if len(index) == 0:
        return index, value
    unique, inverse = np.unique(index, return_inverse=True)
    total = np.bincount(inverse, weights=value)  # each pixel's light, summed in index order
    keep = total >= 0.5
    return unique[keep], total[keep]


def render_light(
    size: tuple[int, int],
    index: np.ndarray,
    value: np.ndarray,
    rng: np.random.Generator,
    style: RenderStyle = RenderStyle(),  # noqa: B008 - frozen dataclass
    clutter: Clutter | None = None,
) -> np.ndarray:
    """:func:`render_markers` from the markers' light already summed (:func:`pixel_light`):
    the same image for the same ``rng``, at a fraction of the cost (a live camera keeps each
    frame's light and renders it again on every loop of its motion).

    Returns
    -------
    (height, width) uint8
    """
    w, h = size
    n = w * h
    bank = _noise_bank(n, float(style.background), float(style.noise_sigma))
    start = int(rng.integers(0, len(bank) - n + 1))
    out = bank[start : start + n].copy()
    if clutter is not None:
        if clutter.size != (w, h):
            raise ValueError(f"clutter is for size {clutter.size}, the image is {(w, h)}")
        out[clutter.index] = np.clip(out[clutter.index] + clutter.value, 0, 255).astype(np.uint8)
    if len(index):
        out[index] = np.clip(np.rint(out[index] + value), 0, 255).astype(np.uint8)
    if clutter is not None and len(clutter.hot):
        out[clutter.hot] = 255
    return out.reshape(h, w)


def isolated_markers_scene(
    rng: np.random.Generator,
    size: tuple[int, int] = (640, 480),
    n: int = 40,
    diameter_px: tuple[float, float] = (3.0, 20.0),
    style: RenderStyle = RenderStyle(),  # noqa: B008 - frozen dataclass
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An image of ``n`` isolated markers for centroid-accuracy tests.

    Diameters are uniform in ``diameter_px``; centres are uniform sub-pixel
    positions inside distinct cells of a grid, so no two markers (halo
    included) come within 4 px of each other or of the image border.

    Returns
    -------
    image : (height, width) uint8
    xy : (n, 2) float64 true centres, px
    radius : (n,) float64 true radii, px
    """
    w, h = size
    radius = rng.uniform(diameter_px[0], diameter_px[1], n) / 2.0
    cell = int(np.ceil(2 * (diameter_px[1] / 2.0 + style.reach) + 8))
    cols, rows = w // cell, h // cell
    if cols * rows < n:
        raise ValueError(f"{n} markers up to {diameter_px[1]} px across do not fit in {size}")
    cells = rng.choice(cols * rows, size=n, replace=False)
    slack = cell / 2.0 - radius - style.reach - 4.0
    cx = (cells % cols + 0.5) * cell + rng.uniform(-1, 1, n) * slack
    cy = (cells // cols + 0.5) * cell + rng.uniform(-1, 1, n) * slack
    xy = np.column_stack([cx, cy])
    return render_markers(size, xy, radius, rng, style), xy, radius
