"""Thesis chapter 5, again: the original's experiments on rendered scenes, beside its numbers.

The thesis (``../shared/seed/000_fe41ffbaa65b7903.txt``, chapter 5) judged OpenMoCap
against NaturalPoint's Tracking Tools with five experiments. Each is rebuilt here on
a rendered scene whose truth is known, run through the public pipeline, and
reported beside the thesis's own values (quoted in :data:`THESIS`, with the table
or page they come from; no other number in the report is typed in by hand):

1. Table 5.3 / figure 5.1 (section 5.3.1): centroid stability of one static marker.
2. Tables 5.4 / 5.5 / figure 5.2 (section 5.3.2): a pendulum, tracked in 2D.
3. Tables 5.6-5.8 (sections 5.3.3-5.3.4): a 7-marker structure, two cameras and the
   differential-evolution calibration; then three cameras and the wand calibration.
4. Figures 5.8 / 5.9 (section 5.3.6): per-stage processing time, and detection time
   against the number of cameras.
5. A top-level table of every thesis figure, ours and the ratio.

Run::

    python benchmarks/thesis_chapter5.py --out report/ [--summary docs/thesis_chapter5_summary.md]
    python benchmarks/thesis_chapter5.py --out /tmp/r --quick      # the reduced smoke version

``--out`` receives ``report.md`` and the PNG figures; ``--summary`` also writes the
top-level table alone (the committed ``docs/thesis_chapter5_summary.md``). Figures
need matplotlib (the ``bench`` extra); without it the tables are still written.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import math
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from scipy import stats
from scipy.integrate import solve_ivp
from scipy.optimize import least_squares

from openmocap.calibration.camera import Calibration, CameraModel
from openmocap.calibration.io import save_calibration
from openmocap.cameras.base import Camera
from openmocap.core import Core
from openmocap.labels.labels_file import bind_labels, read_labels
from openmocap.output.trc import TRCWriter, read_trc
from openmocap.processing import process_take
from openmocap.settings import Settings, preset
from openmocap.synthetic.render import RenderStyle, render_markers
from openmocap.synthetic.rig import V100_FOCAL_PX, V100_SIZE, look_at
from openmocap.synthetic.scene import Scene, build_scene, prepare_motion
from openmocap.synthetic.take import first_frame_labels, render_take
from openmocap.tracking.alpha_beta import AlphaBetaTracker
from openmocap.tracking.threshold import ThresholdDetector
from openmocap.types import Frame, MarkerTable, POIs

# --------------------------------------------------------------------------------------
# The thesis's own numbers, quoted. Nothing else in the report is typed in by hand.
# --------------------------------------------------------------------------------------


def _upper(rows: Sequence[Sequence[float]]) -> np.ndarray:
    """A 7x7 symmetric matrix from the upper-triangle rows the thesis prints (tables 5.6-5.8)."""
    n = len(rows) + 1
    out = np.zeros((n, n))
    for i, row in enumerate(rows):
        out[i, i + 1 :] = row
    return out + out.T


THESIS = {
    # Table 5.1: the computer of the experiments.
    "cpu": "Intel Core 2 Quad Q6600 2,4GHz",
    "cores": 4,  # section 5.2.2: "Seu processador possui quatro núcleos"
    # Table 5.3: order statistics of one static marker's centroid over 1000 frames (sec. 5.3.1).
    # (P5, median, P95) of x and of y, sub-pixels.
    "t5_3_openmocap": {"x": (133.164, 133.167, 133.201), "y": (352.826, 352.838, 352.906)},
    "t5_3_camera": {"x": (133.136, 133.167, 133.201), "y": (352.826, 352.844, 352.856)},
    "t5_3_frames": 1000,  # "durante 40 segundos ou 1000 quadros"
    # Section 5.3.2: the pendulum.
    "pendulum_length_m": 1.0,  # "Uma linha de náilon, de aproximadamente 1m"
    "pendulum_camera_m": 1.5,  # "uma câmera foi colocada a uma distância de 1,5m do suporte"
    "pendulum_rest_x": 318.102,  # "A coordenada X do centróide do POI na imagem era 318,102"
    "pendulum_rate_hz": 50.0,  # "neste experimento a 50Hz"
    "pendulum_periods": 4,  # "uma série de quatro períodos foi capturada"
    "alpha": 1.0,  # "os parâmetros alfa e beta ... fixados em 1,0 e 0,8"
    "beta": 0.8,
    # Table 5.4: the circle fitted to Tracking Tools' trajectory, pixels.
    "t5_4": {"centre_x": 315.769, "centre_y": -186.891, "radius": 467.290},
    # Table 5.5: distance of OpenMoCap's centroids to that curve, pixels.
    "t5_5": {"min": 0.004, "max": 0.254, "median": 0.087, "p85": 0.125},
    # Table 5.6: Tracking Tools' inter-marker distances, metres (the thesis's ground truth).
    "t5_6": _upper([
        [0.075, 0.561, 0.590, 0.498, 0.448, 0.421],
        [0.530, 0.557, 0.521, 0.482, 0.440],
        [0.313, 0.378, 0.518, 0.435],
        [0.510, 0.474, 0.370],
        [0.281, 0.283],
        [0.106],
    ]),
    # Table 5.7: OpenMoCap's distances, in the arbitrary units of the DE calibration.
    "t5_7": _upper([
        [0.380, 2.876, 4.162, 2.571, 3.064, 2.883],
        [2.708, 4.028, 2.677, 3.192, 2.947],
        [3.142, 1.986, 3.297, 2.875],
        [4.069, 2.668, 2.176],
        [2.685, 2.606],
        [0.576],
    ]),
    # Table 5.8: the ratios 5.7 / 5.6, divided by the largest.
    "t5_8": _upper([
        [0.504, 0.510, 0.702, 0.514, 0.681, 0.682],
        [0.508, 0.719, 0.512, 0.659, 0.668],
        [1.000, 0.524, 0.634, 0.658],
        [0.794, 0.561, 0.585],
        [0.951, 0.916],
        [0.540],
    ]),
    "t5_8_median": 0.658,  # "A mediana calculada para os fatores desse exemplo é 0,658"
    "t5_8_q1": 0.524,  # "o primeiro e o terceiro quartis ... 0,524 e 0,702"
    "t5_8_q3": 0.702,
    "t5_8_max_diff": 0.134,  # "a diferença máxima da media é 0,134"
    "t5_8_max_error": 0.20,  # "o erro máximo nessa parcela de dados é de aproximadamente 20%"
    # Section 5.3.6 / figure 5.8: 175 frames of a 50 Hz session; the largest peak ~37 ms.
    "fig5_8_frames": 175,
    "fig5_8_rate_hz": 50.0,
    "fig5_8_peak_s": 0.037,  # "aproximadamente 37 milissegundos"
    # Figure 5.9: 20 markers, a variable number of cameras; up to the fourth camera the
    # mean grows about 2 ms per camera added ("cerca de 2 milissegundos").
    "fig5_9_markers": 20,
    "fig5_9_cameras": 8,
    "fig5_9_step_s": 0.002,
}


# --------------------------------------------------------------------------------------
# What the experiments share
# --------------------------------------------------------------------------------------

V100_STYLE = RenderStyle(peak=300.0)
"""Markers saturate the FLEX:V100 behind its IR filter (thesis figure 4.3 shows white
disks): 300 DN over the background, clipped at 255. The renderer's default peak (212 DN in
all) would never pass the thesis's threshold of 230 (table 5.2). The binary centroid's
jitter depends on how near the threshold the rim pixels fall, so section 1 also reports it
for other peaks (:data:`PEAK_SWEEP`). The rest (sensor noise, halo, bloom) is the renderer's."""
PEAK_SWEEP = (225.0, 243.0, 300.0, 500.0)
"""Marker peaks (DN over the background) of section 1's sensitivity table."""


@dataclass(frozen=True)
class Sizes:
    """How much of each experiment to run: the thesis's amounts, or a smoke-test cut."""

    centroid_frames: int = THESIS["t5_3_frames"]
    pendulum_periods: float = THESIS["pendulum_periods"]
    timing_frames: int = THESIS["fig5_8_frames"]
    scaling_cameras: tuple[int, ...] = tuple(range(1, THESIS["fig5_9_cameras"] + 1))
    scaling_frames: int = THESIS["fig5_8_frames"]
    structure_frames: int = 25
    wand_seconds: float = 20.0
    de_generations: int | None = None
    """None: the calibration module's default."""
    de_refine: bool = True
    """Also run the DE calibration with the module's least-squares polish."""


QUICK = Sizes(centroid_frames=120, pendulum_periods=0.6, timing_frames=30,
              scaling_cameras=(1, 2), scaling_frames=30, structure_frames=4, wand_seconds=6.0,
              de_generations=150, de_refine=False)


def pinhole_v100(name: str, rvec: np.ndarray | None = None, tvec: np.ndarray | None = None
                 ) -> CameraModel:
    """A FLEX:V100-like camera with no lens distortion (the thesis's assumption, sec. 4.4)."""
    w, h = V100_SIZE
    K = np.array([[V100_FOCAL_PX, 0.0, (w - 1) / 2], [0.0, V100_FOCAL_PX, (h - 1) / 2],
                  [0.0, 0.0, 1.0]])
    return CameraModel(name, V100_SIZE, K, np.zeros(5),
                       np.zeros(3) if rvec is None else rvec,
                       np.zeros(3) if tvec is None else tvec)


def side_by_side(target: np.ndarray, distance: float, baseline: float, height: float,
                 azimuth_deg: float = 0.0, names: Sequence[str] = ("cam0", "cam1")
                 ) -> list[CameraModel]:
    """Pinhole V100s ``baseline`` mm apart in a row, ``distance`` mm from ``target`` (horizontally,
    towards ``azimuth_deg`` from +X), at ``height`` mm, each looking at ``target``."""
    a = math.radians(azimuth_deg)
    out = np.array([math.cos(a), math.sin(a), 0.0])
    along = np.array([-math.sin(a), math.cos(a), 0.0])
    offsets = (np.arange(len(names)) - (len(names) - 1) / 2) * baseline
    cameras = []
    for name, offset in zip(names, offsets, strict=True):
        centre = target + distance * out + offset * along
        centre[2] = height
        cameras.append(pinhole_v100(name, *look_at(centre, target)))
    return cameras


def back_project(camera: CameraModel, pixel: Sequence[float], depth: float) -> np.ndarray:
    """(3,) the world point at ``depth`` mm along the optical axis that images at ``pixel``."""
    ray = np.append(camera.undistort(np.array([pixel]))[0], 1.0)
    return camera.R.T @ (ray * depth - camera.tvec)


def nearest_poi(pois: POIs, xy: np.ndarray) -> np.ndarray:
    """(2,) the POI nearest ``xy`` (NaN when there is none)."""
    if len(pois) == 0:
        return np.full(2, np.nan)
    return pois.xy[np.argmin(np.linalg.norm(pois.xy - xy, axis=1))]


def order_stats(values: np.ndarray, q: Sequence[float]) -> np.ndarray:
    return np.nanpercentile(values, q)


def ratio(ours: float, thesis: float) -> float:
    return ours / thesis if thesis else float("nan")


# --------------------------------------------------------------------------------------
# 1. Table 5.3 and figure 5.1: centroid stability (section 5.3.1)
# --------------------------------------------------------------------------------------

STATIC_DEPTH_MM = 1500.0
"""Not in the thesis: the marker is put as far as the pendulum's camera (sec. 5.3.2)."""

METHODS = {
    # The original's detector, with table 5.2's settings (the "thesis" preset).
    "binary": "thesis",
    # This project's defaults: intensity-weighted centroid above a lower threshold.
    "weighted": "default",
}


@dataclass
class CentroidResult:
    true_xy: np.ndarray  # (2,) px
    xy: dict[str, np.ndarray]  # method -> (n, 2) px, NaN where not found
    shapiro_p: dict[str, tuple[float, float]]

    def spread(self, method: str) -> np.ndarray:
        """(2,) px: P95 - P5 of x and y."""
        low, high = np.nanpercentile(self.xy[method], [5, 95], axis=0)
        return high - low

    def error(self, method: str) -> np.ndarray:
        """(n,) px: distance of each centroid to the true projection."""
        return np.linalg.norm(self.xy[method] - self.true_xy, axis=1)


def centroid_stability(n_frames: int, style: RenderStyle = V100_STYLE, seed: int = 53
                       ) -> CentroidResult:
    """One static marker, one camera on a tripod, ``n_frames`` frames with sensor noise.

    Section 5.3.1: a marker on a stand, a fixed camera, 1000 frames; order statistics
    of the centroid (the Shapiro-Wilk test rejected normality). The marker is placed
    where the thesis's centroid was (the medians of table 5.3).
    """
    camera = pinhole_v100("cam0")
    target = [THESIS["t5_3_openmocap"]["x"][1], THESIS["t5_3_openmocap"]["y"][1]]
    xyz = back_project(camera, target, STATIC_DEPTH_MM)
    true_xy = camera.project(xyz)[0]
    radius = style.radius_px(camera.K[0, 0], camera.depth(xyz))
    detectors = {m: ThresholdDetector(preset(p).detection) for m, p in METHODS.items()}
    rng = np.random.default_rng(seed)
    xy = {m: np.full((n_frames, 2), np.nan) for m in METHODS}
    for i in range(n_frames):
        image = render_markers(camera.size, true_xy[None], radius, rng, style)
        for m, detector in detectors.items():
            xy[m][i] = nearest_poi(detector.detect(image), true_xy)
    shapiro_p = {m: tuple(_shapiro(v[:, k]) for k in (0, 1)) for m, v in xy.items()}
    return CentroidResult(true_xy, xy, shapiro_p)


def _shapiro(values: np.ndarray) -> float:
    """Shapiro-Wilk p-value (the thesis's normality test); NaN for a constant sample."""
    values = values[np.isfinite(values)]
    if len(values) < 3 or np.ptp(values) == 0:
        return float("nan")
    return float(stats.shapiro(values).pvalue)


# --------------------------------------------------------------------------------------
# 2. Tables 5.4, 5.5 and figure 5.2: the pendulum (section 5.3.2)
# --------------------------------------------------------------------------------------

GRAVITY_MM_S2 = 9806.65
PENDULUM_AMPLITUDE_DEG = 15.0
"""Not in the thesis, which gives no amplitude: a swing of +-15 degrees (+-133 px)."""


@dataclass
class PendulumResult:
    true_centre: np.ndarray  # (2,) px, the pivot's image
    true_radius: float  # px
    true_xy: np.ndarray  # (F, 2) px
    tracked: dict[str, np.ndarray]  # method -> (F, 2) px, NaN where not measured
    circle: dict[str, tuple[float, float, float]]  # method -> fitted (cx, cy, r)
    rate: float
    period: float  # s

    def to_true_arc(self, method: str) -> np.ndarray:
        """(k,) px: each measured centroid's distance to the true arc."""
        xy = self.tracked[method]
        xy = xy[np.isfinite(xy).all(axis=1)]
        return np.abs(np.linalg.norm(xy - self.true_centre, axis=1) - self.true_radius)

    def to_fitted(self, method: str) -> np.ndarray:
        """(k,) px: each measured centroid's distance to the circle fitted to them."""
        xy = self.tracked[method]
        xy = xy[np.isfinite(xy).all(axis=1)]
        cx, cy, r = self.circle[method]
        return np.abs(np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) - r)


def pendulum_angles(length_mm: float, amplitude_rad: float, times: np.ndarray) -> np.ndarray:
    """theta(t), rad, of a frictionless simple pendulum released from rest at ``amplitude``."""
    g_over_l = GRAVITY_MM_S2 / length_mm
    solution = solve_ivp(lambda t, s: [s[1], -g_over_l * np.sin(s[0])], (0.0, float(times[-1])),
                         [amplitude_rad, 0.0], t_eval=times, rtol=1e-11, atol=1e-12,
                         method="DOP853")
    return solution.y[0]


def pendulum_period(length_mm: float, amplitude_rad: float) -> float:
    """Exact period, s: ``4 sqrt(L/g) K(sin^2(theta0 / 2))``."""
    from scipy.special import ellipk

    m = math.sin(amplitude_rad / 2) ** 2
    return 4.0 * math.sqrt(length_mm / GRAVITY_MM_S2) * float(ellipk(m))


def fit_circle(xy: np.ndarray) -> tuple[float, float, float]:
    """(cx, cy, r) px: the circle nearest ``xy`` (n, 2) in the geometric least-squares sense.

    Started from the algebraic (Kasa) fit, then refined on the radial distances.
    """
    x, y = xy[:, 0], xy[:, 1]
    A = np.column_stack([x, y, np.ones_like(x)])
    d, e, f = np.linalg.lstsq(A, -(x * x + y * y), rcond=None)[0]
    cx, cy = -d / 2, -e / 2
    start = [cx, cy, math.sqrt(max(cx * cx + cy * cy - f, 0.0))]
    fit = least_squares(lambda p: np.hypot(x - p[0], y - p[1]) - p[2], start, xtol=1e-14,
                        ftol=1e-14, gtol=1e-14)
    return float(fit.x[0]), float(fit.x[1]), float(fit.x[2])


def pendulum(periods: float, seed: int = 52) -> PendulumResult:
    """A marker on a 1 m pendulum, filmed 1.5 m away at 50 Hz, detected and tracked in 2D.

    Section 5.3.2: the camera faces the pendulum's plane, about in the middle of the
    trajectory (the resting marker imaged at x = 318.102); table 5.2's detection; the
    alpha-beta tracker with alpha = 1.0, beta = 0.8. The pivot is placed where table 5.4's
    fitted centre was in y. With a pinhole camera facing the plane, the true path in the
    image is exactly a circle: the pivot's image, radius ``f L / distance``.
    """
    camera = pinhole_v100("cam0")
    length = THESIS["pendulum_length_m"] * 1000.0
    distance = THESIS["pendulum_camera_m"] * 1000.0
    rate = THESIS["pendulum_rate_hz"]
    f = camera.K[0, 0]
    rest_x = THESIS["pendulum_rest_x"]
    pivot = back_project(camera, [rest_x, THESIS["t5_4"]["centre_y"]], distance)
    amplitude = math.radians(PENDULUM_AMPLITUDE_DEG)
    period = pendulum_period(length, amplitude)
    n_frames = max(int(math.ceil(periods * period * rate)), 3)
    theta = pendulum_angles(length, amplitude, np.arange(n_frames) / rate)
    # Camera frame = world frame: x right, y down, z along the optical axis.
    xyz = pivot + length * np.column_stack([np.sin(theta), np.cos(theta), np.zeros_like(theta)])
    true_xy = camera.project(xyz)
    centre = camera.project(pivot[None])[0]
    true_radius = f * length / distance
    arc = np.abs(np.linalg.norm(true_xy - centre, axis=1) - true_radius)
    assert arc.max() < 1e-6, "the pendulum's image is not the circle the comment says"
    radius = V100_STYLE.radius_px(f, camera.depth(xyz))

    tracking = preset("thesis").tracking
    tracking = replace(tracking, alpha=THESIS["alpha"], beta=THESIS["beta"])
    detectors = {m: ThresholdDetector(preset(p).detection) for m, p in METHODS.items()}
    trackers = {}
    for m in METHODS:
        trackers[m] = AlphaBetaTracker(tracking, camera.size)
        # The user's click in the first frame, as labels.toml gives it (section 4.3).
        trackers[m].start(["pendulum"], true_xy[:1], 1.0 / rate)
    rng = np.random.default_rng(seed)
    tracked = {m: np.full((n_frames, 2), np.nan) for m in METHODS}
    for i in range(n_frames):
        image = render_markers(camera.size, true_xy[i : i + 1], radius[i : i + 1], rng,
                               V100_STYLE)
        for m in METHODS:
            state = trackers[m].update(detectors[m].detect(image))
            if state.measured[0]:
                tracked[m][i] = state.xy[0]
    circle = {m: fit_circle(v[np.isfinite(v).all(axis=1)]) for m, v in tracked.items()}
    return PendulumResult(centre, true_radius, true_xy, tracked, circle, rate, period)


# --------------------------------------------------------------------------------------
# 3. Tables 5.6-5.8: the 3D structure (sections 5.3.3, 5.3.4)
# --------------------------------------------------------------------------------------


def structure_points() -> np.ndarray:
    """(7, 3) mm: seven markers whose distances are table 5.6's, measured by Tracking Tools.

    Section 5.3.4: two markers on a box, two on another, three on an L-shaped stand.
    The thesis gives only their distances; table 5.6 fits seven points in 3D to within
    a fraction of a millimetre (classical scaling, then least squares on the distances).
    The widest spread is laid horizontal, the narrowest vertical (boxes on a floor).
    """
    D = THESIS["t5_6"] * 1000.0
    n = len(D)
    J = np.eye(n) - 1.0 / n
    w, V = np.linalg.eigh(-0.5 * J @ (D * D) @ J)
    start = V[:, -3:] * np.sqrt(np.maximum(w[-3:], 0.0))
    iu = np.triu_indices(n, 1)

    def residual(p: np.ndarray) -> np.ndarray:
        P = p.reshape(n, 3)
        return (np.linalg.norm(P[:, None] - P[None], axis=2) - D)[iu]

    P = least_squares(residual, start.ravel(), xtol=1e-12).x.reshape(n, 3)
    P -= P.mean(axis=0)
    _, _, axes = np.linalg.svd(P, full_matrices=False)
    P = P @ axes.T  # columns: widest, middle, narrowest spread
    return P + np.array([0.0, 0.0, 500.0])


def distance_matrix(xyz: np.ndarray) -> np.ndarray:
    return np.linalg.norm(xyz[:, None] - xyz[None], axis=2)


def normalised_ratios(ours: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Table 5.8's measure: ratio of each distance to the truth's, divided by the largest."""
    iu = np.triu_indices(len(truth), 1)
    r = np.zeros_like(truth)
    r[iu] = ours[iu] / truth[iu]
    r /= r[iu].max()
    return r + r.T


def align_similarity(points: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``points`` (n, 3) moved by the rotation, translation and scale that best fit ``target``
    (least squares, Umeyama 1991), so that structures in other frames and units compare."""
    mp, mt = points.mean(axis=0), target.mean(axis=0)
    P, T = points - mp, target - mt
    U, S, Vt = np.linalg.svd(T.T @ P)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    scale = float(np.trace(np.diag(S) @ D) / (P * P).sum())
    return scale * P @ (U @ D @ Vt).T + mt


def ratio_spread(r: np.ndarray) -> dict[str, float]:
    """Section 5.3.4's reading of table 5.8: median, quartiles, and the larger gap from the
    median to a quartile relative to the median ("erro máximo ... aproximadamente 20%")."""
    values = r[np.triu_indices(len(r), 1)]
    q1, median, q3 = np.percentile(values, [25, 50, 75])
    gap = max(median - q1, q3 - median)
    return {"median": float(median), "q1": float(q1), "q3": float(q3), "gap": float(gap),
            "error": float(gap / median)}


@dataclass
class StructureResult:
    available: bool
    missing: list[str] = field(default_factory=list)
    truth: np.ndarray | None = None  # (7, 3) mm
    de_xyz: dict[bool, np.ndarray] = field(default_factory=dict)
    """refined? -> (7, 3), in the DE calibration's arbitrary units."""
    de_info: dict[object, object] = field(default_factory=dict)
    wand_xyz: np.ndarray | None = None  # (7, 3) mm
    wand_info: dict[str, object] = field(default_factory=dict)


CALIBRATION_MODULES = ("openmocap.calibration.differential_evolution",
                       "openmocap.calibration.bundle", "openmocap.calibration.wand")
STRUCTURE_RATE = 50.0
STRUCTURE_CAMERAS = {"distance": 2000.0, "baseline": 500.0, "height": 1200.0,
                     "azimuth_deg": -60.0}
"""Not in the thesis, which says only that its calibration works "when the two cameras are
practically in one plane and their relative rotation is small" (sec. 5.3.3): two cameras
0.5 m apart, 2 m from the structure, both aimed at its centre (14 degrees between them),
from a side where every camera sees the seven markers apart (at least 17 px)."""
THIRD_CAMERA_TURN_DEG = 60.0
"""The third camera (Tracking Tools needs three, sec. 5.3.4): as far, 60 degrees round."""
WAND_VOLUME_HALF = np.array([350.0, 350.0, 250.0])
"""Half-size of the box, mm, around the structure's centre where the wand is waved."""


def structure(sizes: Sizes, workdir: Path, seed: int = 54) -> StructureResult:
    """Section 5.3.4: 7 static markers; two cameras, calibrated by differential evolution from
    those 7 correspondences alone, then reconstruction; the same scene with a third camera
    and the wand calibration (metric).

    Both runs go through ``process_take`` on rendered takes; the DE run with the original's
    settings (table 5.2, and no reprojection-error cut: the original had none), the wand
    run with the defaults. Each marker's position is its median over the take's frames.
    """
    missing = [m for m in CALIBRATION_MODULES if importlib.util.find_spec(m) is None]
    if missing:
        return StructureResult(False, missing)
    from openmocap.calibration.bundle import calibrate_wand
    from openmocap.calibration.wand import wand_samples_from_pois
    from openmocap.synthetic.wand import wand_scene

    truth = structure_points()
    names = [f"P{i + 1}" for i in range(len(truth))]
    centre = truth.mean(axis=0)
    pair = side_by_side(centre, **STRUCTURE_CAMERAS)
    turned = dict(STRUCTURE_CAMERAS, baseline=0.0,
                  azimuth_deg=STRUCTURE_CAMERAS["azimuth_deg"] + THIRD_CAMERA_TURN_DEG)
    third = side_by_side(centre, **turned, names=("cam2",))
    table = MarkerTable(names, np.repeat(truth[None], sizes.structure_frames, axis=0),
                        STRUCTURE_RATE)

    def take(name: str, rig: list[CameraModel]) -> Path:
        return render_take(workdir / name, table, rate=STRUCTURE_RATE, seed=seed,
                           style=V100_STYLE, clutter=False, occlusion=False,
                           calibration=Calibration(rig))

    # Two cameras, differential evolution on the 7 correspondences (sec. 4.4, 5.3.4).
    thesis = preset("thesis")
    thesis.reconstruction.max_residual_px = math.inf
    take2 = take("structure2", pair)
    pixels = frame0_correspondences(take2, names, thesis)
    de_xyz, de_info = {}, {}
    for refine in (False, True) if sizes.de_refine else (False,):
        calibration, de_info[refine] = de_calibrate(
            pixels, [c.size for c in pair], sizes, [c.name for c in pair], refine=refine)
        de_xyz[refine] = median_positions(take2, calibration, thesis, names,
                                          workdir / f"de_{'refined' if refine else 'alone'}")
    de_info["true_rotation_deg"] = float(np.degrees(np.linalg.norm(
        cv2.Rodrigues(pair[1].R @ pair[0].R.T)[0])))
    de_info["true_focal_px"] = float(pair[0].K[0, 0])

    # Three cameras, the wand (SPEC section 6), metric.
    rig3 = pair + third
    volume = (centre - WAND_VOLUME_HALF, centre + WAND_VOLUME_HALF)
    wand = wand_scene(Calibration(rig3), sizes.wand_seconds, STRUCTURE_RATE, seed=seed,
                      volume=volume, style=V100_STYLE, clutter=False)
    pois = wand.detect(ThresholdDetector(Settings().detection), stream=7)
    samples = wand_samples_from_pois(pois, [c.name for c in rig3], [c.size for c in rig3])
    start = time.perf_counter()
    wand_calibration, wand_report = calibrate_wand(samples)
    wand_info = {"seconds": time.perf_counter() - start, "rms_px": wand_report.rms_px,
                 "samples": int((samples.found.sum(axis=0) >= 2).sum()),
                 "frames": wand.n_frames}
    take3 = take("structure3", rig3)
    wand_xyz = median_positions(take3, wand_calibration, Settings(), names, workdir / "wand")
    return StructureResult(True, [], truth, de_xyz, de_info, wand_xyz, wand_info)


def frame0_correspondences(take_path: Path, names: list[str], settings: Settings) -> np.ndarray:
    """(C, M, 2) px: the POIs of frame 0 that the take's labels name (the user's clicks,
    sec. 4.3), per camera, in ``names`` order; NaN where a label found no POI."""
    from openmocap.cameras.playback import PlaybackCamera
    from openmocap.take import open_take

    take = open_take(take_path)
    clicks = read_labels(take.labels_path)
    detector = ThresholdDetector(settings.detection)
    out = np.full((len(take.cameras), len(names), 2), np.nan)
    for k, name in enumerate(take.cameras):
        with PlaybackCamera(take, name, 1) as camera:
            frame = camera.grab()
        pois = detector.detect(frame.image)
        gate = settings.tracking.gate_px(*camera.size)
        for label, row in bind_labels(clicks.get(name, {}), pois.xy, gate).items():
            out[k, names.index(label)] = pois.xy[row]
    return out


def median_positions(take_path: Path, calibration: Calibration, settings: Settings,
                     names: list[str], stem: Path) -> np.ndarray:
    """(M, 3): ``process_take`` with ``calibration``; each marker's median over the frames."""
    calibration_path = stem.with_suffix(".toml")
    save_calibration(calibration, calibration_path)
    result = process_take(take_path, stem.with_suffix(".trc"), calibration=calibration_path,
                          settings=settings)
    markers = read_trc(result.output)
    xyz = markers.xyz[:, [markers.names.index(n) for n in names]]
    seen = np.isfinite(xyz).all(axis=2).any(axis=0)
    out = np.full((len(names), 3), np.nan)
    out[seen] = np.nanmedian(xyz[:, seen], axis=0)
    return out


def de_calibrate(pixels: np.ndarray, sizes_px: list[tuple[int, int]], sizes: Sizes,
                 names: list[str], *, refine: bool) -> tuple[Calibration, dict[str, object]]:
    """The original's two-camera differential-evolution calibration (sec. 4.4) from the
    labelled pairs ``pixels`` (2, M, 2) px; the calibration and what to report of it.

    The dialog's fields (population, generations, F, Cr, bounds) are the module's defaults;
    the thesis does not give the values it used. ``refine=False`` is the original (DE
    alone); True adds the module's least-squares polish.
    """
    from openmocap.calibration.differential_evolution import (
        DEParameters,
        calibrate_two_cameras,
        rotation_between_deg,
    )

    parameters = DEParameters(refine=refine)
    if sizes.de_generations is not None:
        parameters.generations = sizes.de_generations
    both = np.isfinite(pixels).all(axis=(0, 2))
    start = time.perf_counter()
    calibration, report = calibrate_two_cameras(pixels[0, both], pixels[1, both],
                                                (sizes_px[0], sizes_px[1]),
                                                (names[0], names[1]), parameters)
    return calibration, {
        "seconds": time.perf_counter() - start, "rms_px": report.rms_px,
        "focal_px": float(calibration.cameras[0].K[0, 0]),
        "rotation_deg": rotation_between_deg(calibration), "pairs": int(both.sum()),
        "individuals": parameters.individuals, "generations": parameters.generations,
        "mutation": parameters.mutation, "recombination": parameters.recombination,
        "focal_bounds": (parameters.min_focal_px, parameters.max_focal_px),
        "max_rotation_deg": parameters.max_rotation_deg,
        "translation_range": parameters.translation_range,
    }


# --------------------------------------------------------------------------------------
# 4. Figures 5.8 and 5.9: processing time (section 5.3.6)
# --------------------------------------------------------------------------------------


class PacedCamera(Camera):
    """Frames rendered beforehand, handed out as a live camera does: frame i not before
    ``epoch + i / rate``. Records when each frame was released and when the camera's
    thread came back for the next one (the end of that frame's detection)."""

    def __init__(self, name: str, images: list[np.ndarray], rate: float, n_frames: int,
                 epoch: list[float]) -> None:
        self.name = name
        self.size = (int(images[0].shape[1]), int(images[0].shape[0]))
        self.rate = rate
        self.images = images
        self.n_frames = n_frames
        self.epoch = epoch
        self.released = np.full(n_frames, np.nan)
        self.done = np.full(n_frames, np.nan)
        self._i = 0

    def __len__(self) -> int:
        return self.n_frames

    def open(self) -> None:
        self._i = 0

    def grab(self) -> Frame | None:
        i = self._i
        now = time.perf_counter()
        if i > 0:
            self.done[i - 1] = now
        if i >= self.n_frames:
            return None
        wait = self.epoch[0] + i / self.rate - now
        if wait > 0:
            time.sleep(wait)
        self.released[i] = time.perf_counter()
        self._i += 1
        return Frame(self.name, i, i / self.rate, self.images[i % len(self.images)])


@dataclass
class TimedRun:
    """Per-frame seconds of one paced run of the pipeline (``Core.run``'s own clocks)."""

    detect: np.ndarray  # (C, F) per camera
    track: np.ndarray  # (F,)
    reconstruct: np.ndarray  # (F,)
    write: np.ndarray  # (F,)
    latency: np.ndarray  # (F,) release of the frame -> its markers written
    detected: np.ndarray  # (F',) release -> the last camera done detecting (F' >= F - 1)
    n_labelled: int  # markers labelled in frame 0 (the scene's markers)
    n_names: int  # names at the end of the run (the default mode adds a name per new track)
    reconstructed: float  # fraction of the labelled markers' frames reconstructed

    @property
    def total(self) -> np.ndarray:
        return self.detect.sum(axis=0) + self.track + self.reconstruct + self.write


def timed_run(scene: Scene, n_frames: int, out: Path, unique_frames: int | None = None,
              seed: int = 0) -> TimedRun:
    """Run ``Core`` on ``scene``'s cameras delivering frames at the scene's rate.

    Stage times come from the pipeline's own :class:`StageTimes`: each camera thread's
    totals read when it grabs frame i (so covering frames before i), the capture
    thread's after it writes frame i. ``unique_frames`` renders only that many frames
    per camera and cycles them (for a static scene: only the noise differs).
    """
    rate = float(scene.motion.rate)
    n_render = min(n_frames, unique_frames or n_frames, scene.n_frames)
    epoch = [0.0]
    cameras = []
    for k, name in enumerate(scene.calibration.names):
        rng = np.random.default_rng([seed, k])
        images = [scene.render(k, i, rng) for i in range(n_render)]
        cameras.append(PacedCamera(name, images, rate, n_frames, epoch))
    labels = {cam: {n: (xy[0], xy[1]) for n, xy in table.items()}
              for cam, table in first_frame_labels(scene).items()}
    core = Core(cameras, scene.calibration, labels, Settings())
    labelled = list(core.names)
    index = {c.name: k for k, c in enumerate(cameras)}
    camera_totals = np.zeros((len(cameras), n_frames))
    capture_totals = np.zeros((3, n_frames))
    finished = np.full(n_frames, np.nan)
    reconstructed = []

    def on_grab(frame: Frame) -> None:
        k = index[frame.camera]
        camera_totals[k, frame.index] = core.videos[k].times.detect

    def on_frame(i: int, markers, views) -> None:  # noqa: ANN001 - FrameCallback
        t = core.capture.times
        capture_totals[:, i] = (t.track, t.reconstruct, t.write)
        finished[i] = time.perf_counter()
        rows = [markers.names.index(name) for name in labelled]
        reconstructed.append(np.isfinite(markers.xyz[rows]).all(axis=1).mean())

    writer = TRCWriter(out, core.names, rate, scene.calibration.units)
    epoch[0] = time.perf_counter() + 0.25  # every thread is up by then
    summary = core.run([writer], on_frame, on_grab=on_grab)
    n = summary.frames
    # Camera totals are read before each frame, the capture thread's after it.
    final = np.array([[v.times.detect] for v in core.videos])
    detect = np.diff(np.concatenate([camera_totals[:, :n], final], axis=1), axis=1)
    per_capture = np.diff(capture_totals[:, :n], axis=1, prepend=0.0)
    released = np.stack([c.released[:n] for c in cameras]).min(axis=0)
    # A camera thread that sees the stop signal does not come back after its last frame.
    done = np.stack([c.done[:n] for c in cameras])
    complete = np.isfinite(done).all(axis=0)
    return TimedRun(detect, per_capture[0], per_capture[1], per_capture[2],
                    finished[:n] - released, done[:, complete].max(axis=0) - released[complete],
                    len(labelled), len(summary.names), float(np.mean(reconstructed)))


WALK_CAMERAS = {"distance": 4500.0, "baseline": 500.0, "height": 1500.0, "azimuth_deg": 90.0}
"""Not in the thesis: two cameras side by side (what its calibration needs, sec. 5.3.3),
4.5 m in front of the walk's centre, facing the way the subject walks towards them."""


def stage_timing(n_frames: int, workdir: Path, seed: int = 58) -> tuple[TimedRun, Scene]:
    """Figure 5.8: per-stage time over 175 frames of a 50 Hz capture of a person.

    Sections 5.3.5-5.3.6: a person's simple movements, two cameras (the original's
    limit, sec. 4.4), 50 frames per second. Here: the packaged walk, two cameras side
    by side, this project's default settings, frames delivered at 50 Hz.
    """
    rate = THESIS["fig5_8_rate_hz"]
    walk = prepare_motion(None, rate, n_frames)
    xyz = walk.xyz[np.isfinite(walk.xyz).all(axis=2)]
    centre = (xyz.min(axis=0) + xyz.max(axis=0)) / 2
    rig = Calibration(side_by_side(centre, **WALK_CAMERAS))
    scene = build_scene(walk, n_frames=n_frames, rate=rate, seed=seed, calibration=rig)
    return timed_run(scene, n_frames, workdir / "fig5_8.trc", seed=seed), scene


def twenty_markers(n: int, seed: int, spacing: float = 150.0) -> np.ndarray:
    """(n, 3) mm: static markers scattered in a 1.5 m box, no two nearer than ``spacing``."""
    rng = np.random.default_rng(seed)
    points: list[np.ndarray] = []
    while len(points) < n:
        p = rng.uniform([-750.0, -750.0, 250.0], [750.0, 750.0, 1750.0])
        if all(np.linalg.norm(p - q) >= spacing for q in points):
            points.append(p)
    return np.array(points)


def camera_scaling(cameras: Sequence[int], n_frames: int, workdir: Path, seed: int = 59
                   ) -> dict[int, TimedRun]:
    """Figure 5.9: detection time against the number of cameras, 20 markers in the scene.

    Section 5.3.6: "uma quantidade fixa de 20 marcadores foi colocada em uma cena
    observada por um número variável de câmeras"; one thread per camera. Here: 20
    static markers, 1-8 cameras around them, frames delivered at 50 Hz.
    """
    rate = THESIS["fig5_8_rate_hz"]
    xyz = twenty_markers(THESIS["fig5_9_markers"], seed)
    names = [f"M{i:02d}" for i in range(len(xyz))]
    table = MarkerTable(names, np.repeat(xyz[None], n_frames, axis=0), rate)
    out = {}
    for n in cameras:
        scene = build_scene(table, n_cameras=n, rate=rate, seed=seed, clutter=False,
                            occlusion=False)
        out[n] = timed_run(scene, n_frames, workdir / f"fig5_9_{n}.trc", unique_frames=25,
                           seed=seed)
    return out


# --------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------


def machine() -> dict[str, object]:
    """Cores, CPU model (from /proc/cpuinfo, as table 5.1 gives the Q6600), load, versions."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count() or 1,
            "load": os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3,
            "python": platform.python_version(), "numpy": np.__version__,
            "opencv": cv2.__version__, "os": f"{platform.system()} {platform.release()}"}


def fmt(value: float, digits: int = 3) -> str:
    if value is None or not np.isfinite(value):
        return "n/a"
    return f"{value:.{digits}f}"


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines)


@dataclass
class SummaryRow:
    figure: str
    quantity: str
    thesis: float
    thesis_method: float = float("nan")
    default: float = float("nan")
    digits: int = 3

    def cells(self) -> list[str]:
        d = self.digits
        return [self.figure, self.quantity, fmt(self.thesis, d),
                fmt(self.thesis_method, d), fmt(ratio(self.thesis_method, self.thesis), 2),
                fmt(self.default, d), fmt(ratio(self.default, self.thesis), 2)]


SUMMARY_HEADER = ["thesis", "quantity", "thesis value (quoted)", "ours, thesis settings",
                  "ratio", "ours, default settings", "ratio"]


class Report:
    """Markdown sections, figures and the summary rows, built as the experiments run."""

    def __init__(self, out: Path, figures: bool) -> None:
        self.out = out
        self.sections: list[str] = []
        self.summary: list[SummaryRow] = []
        self.plt = _pyplot() if figures else None

    def add(self, text: str) -> None:
        self.sections.append(text.strip() + "\n")

    def figure(self, name: str, draw: Callable[[object], None], caption: str) -> None:
        """Draw with ``draw(plt)`` into ``name`` and link it; a note when there is no matplotlib."""
        if self.plt is None:
            self.add(f"*{caption}: not drawn (matplotlib is not installed).*")
            return
        draw(self.plt)
        self.plt.savefig(self.out / name, dpi=110, bbox_inches="tight")
        self.plt.close("all")
        self.add(f"![{caption}]({name})\n\n*{caption}*")


def _pyplot():  # noqa: ANN202 - matplotlib.pyplot, or None without matplotlib
    if importlib.util.find_spec("matplotlib") is None:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def report_centroids(rep: Report, res: CentroidResult, sweep: dict[float, CentroidResult]
                     ) -> None:
    q = (5, 50, 95)
    names = {"binary": "binary centroid, table 5.2 settings (the original's)",
             "weighted": "weighted centroid, default settings"}
    ours = {m: {a: order_stats(res.xy[m][:, k], q) for k, a in enumerate("xy")} for m in METHODS}
    rows = []
    for k, axis in enumerate("xy"):
        for j, label in enumerate(("Percentil 5", "Mediana", "Percentil 95")):
            rows.append([f"{label} de {axis.upper()}", fmt(THESIS["t5_3_openmocap"][axis][j]),
                         fmt(THESIS["t5_3_camera"][axis][j]), fmt(ours["binary"][axis][j]),
                         fmt(ours["weighted"][axis][j]), fmt(res.true_xy[k])])
    spread = {m: dict(zip("xy", res.spread(m).tolist(), strict=True)) for m in METHODS}
    thesis_spread = {src: {a: THESIS[src][a][2] - THESIS[src][a][0] for a in "xy"}
                     for src in ("t5_3_openmocap", "t5_3_camera")}
    for axis in "xy":
        rows.append([f"P95 - P5 of {axis.upper()}", fmt(thesis_spread["t5_3_openmocap"][axis]),
                     fmt(thesis_spread["t5_3_camera"][axis]), fmt(spread["binary"][axis]),
                     fmt(spread["weighted"][axis]), ""])
    error = {m: res.error(m) for m in METHODS}
    bias = {m: np.nanmedian(res.xy[m], axis=0) - res.true_xy for m in METHODS}
    for label, values in (("median error to the true projection", "median"),
                          ("95th percentile error", "p95")):
        rows.append([label, "not measurable", "not measurable",
                     *(fmt(np.nanmedian(error[m]) if values == "median"
                           else np.nanpercentile(error[m], 95)) for m in METHODS), "0"])
    rows.append(["bias of the median (x, y)", "", "",
                 *(f"{fmt(bias[m][0])}, {fmt(bias[m][1])}" for m in METHODS), ""])
    rows.append(["Shapiro-Wilk p (x, y)", "< 0.05 (normality rejected)", "< 0.05", *(
        f"{fmt(res.shapiro_p[m][0], 3)}, {fmt(res.shapiro_p[m][1], 3)}" for m in METHODS), ""])
    found = {m: np.isfinite(res.xy[m]).all(axis=1).mean() for m in METHODS}
    n = len(res.xy["binary"])
    rep.add(f"""
## 1. Table 5.3 — centroid stability (section 5.3.1)

One static 14 mm marker {fmt(STATIC_DEPTH_MM / 1000, 1)} m from one fixed camera (pinhole,
640×480, f = {fmt(V100_FOCAL_PX, 0)} px), placed so that it images where the thesis's
centroid was; {n} frames of the renderer's sensor noise (σ = {fmt(V100_STYLE.noise_sigma, 1)}
DN). The same frames go to the original's binary centroid with table 5.2's settings and to
this project's default. The thesis's columns are OpenMoCap and the camera's own hardware
(Tracking Tools); on a real camera the true position is unknown, here it is the projection.
Found in {fmt(100 * found['binary'], 1)} % / {fmt(100 * found['weighted'], 1)} % of the frames.
""")
    rep.add(table(["sub-pixels", "thesis: OpenMoCap (quoted)", "thesis: camera (quoted)",
                   "ours: binary, table 5.2", "ours: weighted, default", "truth"], rows))
    rep.add(f"Methods: {'; '.join(f'{m} = {names[m]}' for m in METHODS)}.")
    sweep_rows = [[fmt(peak, 0), *(fmt(v) for m in METHODS for v in (
        *r.spread(m), np.nanmedian(r.error(m))))] for peak, r in sweep.items()]
    rep.add("How the jitter depends on the marker's brightness (the same scene, "
            f"{len(next(iter(sweep.values())).xy['binary'])} frames each; this report's "
            f"scenes use {fmt(V100_STYLE.peak, 0)} DN). The binary centroid moves by whole "
            "rim pixels, so its spread depends on how many rim pixels sit within the noise of "
            "the threshold:\n\n" + table(
                ["marker peak (DN)", "binary: P95−P5 x", "binary: P95−P5 y",
                 "binary: median error", "weighted: P95−P5 x", "weighted: P95−P5 y",
                 "weighted: median error"], sweep_rows))

    def draw(plt: object) -> None:
        frames = np.arange(min(50, n))
        fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        for ax, m in zip(axes, METHODS, strict=True):
            ax.plot(frames, res.xy[m][frames, 0], "o-", ms=3, lw=1, label=names[m])
            ax.axhline(res.true_xy[0], color="k", ls="--", lw=0.8, label="true x")
            ax.set_ylabel("x (px)")
            ax.ticklabel_format(axis="y", useOffset=False)
            ax.legend(loc="upper right", fontsize=8)
        axes[-1].set_xlabel("frame")
        fig.suptitle("X of a static marker's centroid over 50 frames (cf. thesis figure 5.1)")

    rep.figure("fig5_1_centroid_x.png", draw, "Figure 5.1 — x of the centroid over 50 frames")
    for axis in "xy":
        rep.summary.append(SummaryRow("Table 5.3", f"P95 − P5 of {axis} (px), static marker",
                                      thesis_spread["t5_3_openmocap"][axis],
                                      spread["binary"][axis], spread["weighted"][axis]))
    rep.summary.append(SummaryRow("Table 5.3", "median centroid error to the truth (px)",
                                  float("nan"), float(np.nanmedian(error["binary"])),
                                  float(np.nanmedian(error["weighted"]))))


def report_pendulum(rep: Report, res: PendulumResult) -> None:
    t54 = THESIS["t5_4"]
    rows = []
    for key, label, truth in (("centre_x", "Coordenada X do Centro", res.true_centre[0]),
                              ("centre_y", "Coordenada Y do Centro", res.true_centre[1]),
                              ("radius", "Comprimento do Pêndulo", res.true_radius)):
        j = ("centre_x", "centre_y", "radius").index(key)
        rows.append([label, fmt(t54[key]), *(fmt(res.circle[m][j]) for m in METHODS),
                     fmt(truth)])
    rep.add(f"""
## 2. Tables 5.4 and 5.5 — pendulum tracking (section 5.3.2)

A marker on a {fmt(THESIS['pendulum_length_m'], 1)} m frictionless pendulum swinging
±{fmt(PENDULUM_AMPLITUDE_DEG, 0)}° (period {fmt(res.period, 3)} s) in a plane facing the camera
{fmt(THESIS['pendulum_camera_m'], 1)} m away; {len(res.true_xy)} frames at
{fmt(res.rate, 0)} Hz ({fmt(len(res.true_xy) / res.rate / res.period, 2)} periods); detection
as table 5.2 (binary) or our default (weighted), then the alpha-beta tracker with α =
{THESIS['alpha']}, β = {THESIS['beta']}. A circle is fitted to each tracked trajectory, as the
thesis fitted one to Tracking Tools' four periods (table 5.4). The thesis's resting marker
imaged at x = {THESIS['pendulum_rest_x']}; the pivot is put at that x and at table 5.4's
centre y, so the thesis's fit and ours describe nearly the same circle (its radius differs:
{fmt(V100_FOCAL_PX, 0)} px focal length here).
""")
    rep.add("**Table 5.4** — the fitted circle, pixels\n\n" + table(
        ["parameter", "thesis: Tracking Tools' fit (quoted)", "ours: binary, table 5.2",
         "ours: weighted, default", "truth"], rows))
    stats_rows = []
    ours_arc = {m: res.to_true_arc(m) for m in METHODS}
    ours_fit = {m: res.to_fitted(m) for m in METHODS}

    def four(d: np.ndarray) -> list[float]:
        return [float(d.min()), float(d.max()), float(np.median(d)), float(np.percentile(d, 85))]

    t55 = THESIS["t5_5"]
    keys = ("min", "max", "median", "p85")
    labels = ("Mínimo", "Máximo", "Mediana", "Percentil 85")
    arc_stats = {m: four(ours_arc[m]) for m in METHODS}
    fit_stats = {m: four(ours_fit[m]) for m in METHODS}
    for j, (key, label) in enumerate(zip(keys, labels, strict=True)):
        stats_rows.append([label, fmt(t55[key]), *(fmt(arc_stats[m][j]) for m in METHODS),
                           *(fmt(fit_stats[m][j]) for m in METHODS)])
    measured = {m: np.isfinite(res.tracked[m]).all(axis=1).mean() for m in METHODS}
    rep.add("**Table 5.5** — distance of the tracked centroids to the arc, pixels\n\n" + table(
        ["error", "thesis: to TT's fitted curve (quoted)", "ours binary: to true arc",
         "ours weighted: to true arc", "ours binary: to own fit", "ours weighted: to own fit"],
        stats_rows))
    rep.add(f"The tracker held the marker in {fmt(100 * measured['binary'], 1)} % (binary) and "
            f"{fmt(100 * measured['weighted'], 1)} % (weighted) of the frames.")

    def draw(plt: object) -> None:
        fig, ax = plt.subplots(figsize=(8, 4))
        # About one second of the trajectory, as the thesis's figure shows.
        n = min(len(res.true_xy), int(round(res.rate)))
        a = np.linspace(-1.05, 1.05, 400) * math.radians(PENDULUM_AMPLITUDE_DEG)
        for m, style in zip(METHODS, ("-", ":"), strict=True):
            cx, cy, r = res.circle[m]
            ax.plot(cx + r * np.sin(a), cy + r * np.cos(a), style, lw=1,
                    label=f"circle fitted to the {m} trajectory")
        ax.plot(res.tracked["binary"][:n, 0], res.tracked["binary"][:n, 1], "o", ms=3,
                label="tracked centroids (binary, table 5.2), first second")
        ax.invert_yaxis()
        ax.set_xlabel("x (px)")
        ax.set_ylabel("y (px)")
        ax.legend(fontsize=8)
        ax.set_title("Pendulum trajectory over the fitted arc (cf. thesis figure 5.2)")

    rep.figure("fig5_2_pendulum.png", draw, "Figure 5.2 — tracked trajectory over the fitted arc")
    rep.summary.append(SummaryRow("Table 5.4", "fitted centre x (px)", t54["centre_x"],
                                  res.circle["binary"][0], res.circle["weighted"][0]))
    rep.summary.append(SummaryRow("Table 5.4", "fitted centre y (px)", t54["centre_y"],
                                  res.circle["binary"][1], res.circle["weighted"][1]))
    rep.summary.append(SummaryRow("Table 5.4", "fitted radius (px)", t54["radius"],
                                  res.circle["binary"][2], res.circle["weighted"][2]))
    for j, (key, label) in enumerate(zip(keys, labels, strict=True)):
        rep.summary.append(SummaryRow("Table 5.5", f"{label.lower()}: distance to the arc (px)",
                                      t55[key], arc_stats["binary"][j],
                                      arc_stats["weighted"][j]))


def _at_bound(value: float, bounds: tuple[float, float]) -> str:
    """A sentence when the DE's focal length ended on (within 1 % of) one of its bounds."""
    low, high = bounds
    for bound, name in ((low, "lower"), (high, "upper")):
        if abs(value - bound) <= 0.01 * (high - low):
            return f" The focal length found ran to the {name} bound of its range."
    return ""


def matrix_table(M: np.ndarray, digits: int = 3) -> str:
    """The upper triangle of a 7x7 matrix, laid out as the thesis's tables 5.6-5.8."""
    n = len(M)
    rows = [[str(i + 1), *([""] * (i + 1)), *(fmt(M[i, j], digits) for j in range(i + 1, n))]
            for i in range(n - 1)]
    return table(["", *(str(j + 1) for j in range(n))], rows)


def report_structure(rep: Report, res: StructureResult) -> None:
    rep.add("## 3. Tables 5.6–5.8 — 3D structure (sections 5.3.3 and 5.3.4)")
    if not res.available:
        rep.add("Not run: the calibration modules it needs are not in this checkout: "
                + ", ".join(f"`{m}`" for m in res.missing) + ".")
        return
    truth = distance_matrix(res.truth)
    iu = np.triu_indices(len(truth), 1)
    fit_mm = np.abs(truth - 1000.0 * THESIS["t5_6"])[iu].max()
    alone, refined = res.de_xyz[False], res.de_xyz.get(True)
    de, de_refined = res.de_info[False], res.de_info.get(True)
    cams = STRUCTURE_CAMERAS
    rep.add(f"""
Seven static markers placed so that their distances are those of table 5.6 (Tracking Tools'
measurement of the thesis's scene: two markers on each of two boxes, three on an L-shaped
stand); the seven points fit table 5.6 to within {fmt(fit_mm, 2)} mm. Two pinhole cameras
{fmt(cams['baseline'] / 1000, 1)} m apart, {fmt(cams['distance'] / 1000, 1)} m away, both aimed at
the structure ({fmt(res.de_info['true_rotation_deg'], 1)}° between them: "practically in one
plane, small relative rotation", sec. 5.3.3), {len(res.truth)} markers, table 5.2's
detection. The differential-evolution calibration (`openmocap.calibration.differential_evolution`,
the original's method, sec. 4.4) gets only the {de['pairs']} correspondences of frame 0, as
in the thesis; then `process_take` reconstructs the take (no reprojection-error cut, as the
original) and each marker is its median over the frames. The DE's dialog fields are the
module's defaults (the thesis does not give its values): {de['individuals']} individuals,
{de['generations']} generations, F = {de['mutation']}, Cr = {de['recombination']}, focal length
{fmt(de['focal_bounds'][0], 0)}–{fmt(de['focal_bounds'][1], 0)} px, rotation up to
{fmt(de['max_rotation_deg'], 0)}°, translation within ±{fmt(de['translation_range'], 0)} units.
{de['pairs']} pairs give {4 * de['pairs']} image coordinates for {6 + 3 * de['pairs']} unknowns
(focal length, rotation, direction of the translation, and the points): the problem is barely
determined, which is what section 5.3.3 blames ("o número limitado de correspondências").{
    _at_bound(de['focal_px'], de['focal_bounds'])}
""")
    rows = [["focal length (px)", fmt(res.de_info["true_focal_px"], 1), fmt(de["focal_px"], 1)],
            ["rotation between the cameras (°)", fmt(res.de_info["true_rotation_deg"], 2),
             fmt(de["rotation_deg"], 2)],
            ["RMS reprojection error of the 7 pairs (px)", "", fmt(de["rms_px"], 3)],
            ["time (s)", "", fmt(de["seconds"], 1)]]
    header = ["calibration", "truth", "DE alone (the original)"]
    if de_refined is not None:
        header.append("DE + least-squares polish")
        for row, key, digits in zip(rows, ("focal_px", "rotation_deg", "rms_px", "seconds"),
                                    (1, 2, 3, 1), strict=True):
            row.append(fmt(de_refined[key], digits))
    rep.add(table(header, rows))
    rep.add("**Table 5.6** — distances between the markers of the scene, metres (the truth "
            "here; Tracking Tools' measurement in the thesis)\n\n"
            + matrix_table(truth / 1000.0))
    de_d = distance_matrix(alone)
    rep.add("**Table 5.7** — distances in the two-camera DE reconstruction (arbitrary units, "
            "as the thesis's)\n\n" + matrix_table(de_d))
    ratios = normalised_ratios(de_d, truth)
    rep.add("**Table 5.8** — ratio of each distance to the truth's, divided by the largest "
            "ratio\n\n" + matrix_table(ratios))
    thesis_recomputed = ratio_spread(normalised_ratios(THESIS["t5_7"], THESIS["t5_6"]))
    spreads = {"thesis (quoted)": {
        "median": THESIS["t5_8_median"], "q1": THESIS["t5_8_q1"], "q3": THESIS["t5_8_q3"],
        "gap": THESIS["t5_8_max_diff"], "error": THESIS["t5_8_max_diff"] / THESIS["t5_8_median"]},
        "thesis, recomputed from its tables 5.6 and 5.7": thesis_recomputed,
        "ours: DE alone, 2 cameras": ratio_spread(ratios)}
    if refined is not None:
        spreads["ours: DE + polish, 2 cameras"] = ratio_spread(
            normalised_ratios(distance_matrix(refined), truth))
    wand_d = distance_matrix(res.wand_xyz)
    spreads["ours: wand, 3 cameras"] = ratio_spread(normalised_ratios(wand_d, truth))
    rep.add("Reading table 5.8 as section 5.3.4 does (median of the 21 factors, quartiles, and "
            "the larger gap from the median to a quartile over the median, \"about 20 %\" in "
            "the thesis):\n\n" + table(
                ["", "median", "Q1", "Q3", "largest gap to a quartile", "gap / median"],
                [[k, fmt(v["median"]), fmt(v["q1"]), fmt(v["q3"]), fmt(v["gap"]),
                  f"{fmt(100 * v['error'], 1)} %"] for k, v in spreads.items()]))
    w = res.wand_info
    error = (wand_d - truth)[iu]
    rep.add(f"""
**With a third camera and the wand calibration** (what Tracking Tools had: three cameras
and a full calibration, sec. 5.3.4). The third camera stands as far away,
{fmt(THIRD_CAMERA_TURN_DEG, 0)}° round; a 500 mm wand (SPEC section 6) is waved for
{fmt(w['frames'] / STRUCTURE_RATE, 0)} s around the structure, detected with the default
settings, and `calibrate_wand` (`openmocap.calibration.bundle`) calibrates the three cameras
from {w['samples']} wand samples in {fmt(w['seconds'], 1)} s (RMS reprojection error
{fmt(w['rms_px'], 3)} px); the structure's take is then processed with the defaults.
Distances in millimetres, and their errors against the truth:
""")
    rep.add("Distances, mm\n\n" + matrix_table(wand_d, 1))
    rep.add("Error (ours − truth), mm\n\n" + matrix_table(wand_d - truth, 2))
    rep.add(f"Median |error| {fmt(np.median(np.abs(error)), 2)} mm, largest "
            f"{fmt(np.abs(error).max(), 2)} mm, over the {len(error)} distances.")
    shapes = {"DE alone, 2 cameras": alone, "wand, 3 cameras": res.wand_xyz}
    if refined is not None:
        shapes["DE + polish, 2 cameras"] = refined
    aligned = {k: align_similarity(v, res.truth) for k, v in shapes.items()}
    rms = {k: float(np.sqrt(((v - res.truth) ** 2).sum(axis=1).mean())) for k, v in aligned.items()}
    rep.add("Each reconstruction moved, turned and scaled onto the truth (least squares): RMS "
            "distance of the markers to their true places, " + ", ".join(
                f"{k} {fmt(v, 1)} mm" for k, v in rms.items()) + ".")

    def draw(plt: object) -> None:
        fig = plt.figure(figsize=(6, 5))
        ax = fig.add_subplot(projection="3d")
        ax.scatter(*res.truth.T, c="k", s=30, label="truth")
        for (name, xyz), marker in zip(aligned.items(), "^xs", strict=False):
            ax.scatter(*xyz.T, marker=marker, s=30, label=f"{name} (aligned)")
        for i, point in enumerate(res.truth):
            ax.text(*point, f" {i + 1}", fontsize=8)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        ax.legend(fontsize=8)
        ax.set_title("The 7-marker structure (cf. thesis figure 5.4)")

    rep.figure("fig5_4_structure.png", draw,
               "Figure 5.4 — the reconstructed structures, aligned on the truth")
    thesis = spreads["thesis (quoted)"]
    ours_de, ours_wand = spreads["ours: DE alone, 2 cameras"], spreads["ours: wand, 3 cameras"]
    rep.summary.append(SummaryRow("Table 5.8", "median normalised distance ratio, 1 = exact "
                                  "(ours: DE 2 cameras / wand 3 cameras)", thesis["median"],
                                  ours_de["median"], ours_wand["median"]))
    rep.summary.append(SummaryRow("Table 5.8", "quartile gap / median, % (\"~20 %\"; same)",
                                  100 * thesis["error"], 100 * ours_de["error"],
                                  100 * ours_wand["error"], digits=1))
    rep.summary.append(SummaryRow("Table 5.6", "median |distance error|, mm, wand, 3 cameras",
                                  float("nan"), default=float(np.median(np.abs(error))),
                                  digits=2))


def _box(plt: object, ax: object, data: list[np.ndarray], labels: list[str]) -> None:
    ax.boxplot(data, showmeans=True, whis=(5, 95), showfliers=True,
               meanprops={"marker": "s", "markerfacecolor": "k", "markersize": 4},
               flierprops={"markersize": 2})
    ax.set_xticks(range(1, len(labels) + 1), labels)


def report_timing(rep: Report, fig58: TimedRun, scene: Scene, scaling: dict[int, TimedRun],
                  host: dict[str, object]) -> None:
    ms = 1000.0
    total = fig58.total
    detect = fig58.detect.sum(axis=0)
    rate = float(scene.motion.rate)
    budget = 1.0 / rate
    share = float(detect.sum() / total.sum())
    rows = [[name, fmt(ms * np.median(v), 3), fmt(ms * np.percentile(v, 95), 3),
             fmt(ms * v.max(), 3), fmt(100 * v.sum() / total.sum(), 1)]
            for name, v in (("detection (both cameras)", detect), ("tracking", fig58.track),
                            ("reconstruction", fig58.reconstruct), ("output", fig58.write),
                            ("total", total))]
    rows.append(["frame released → markers written", fmt(ms * np.median(fig58.latency), 3),
                 fmt(ms * np.percentile(fig58.latency, 95), 3), fmt(ms * fig58.latency.max(), 3),
                 ""])
    load = host["load"]
    timing_load = host["load_timing"]
    default_mode = getattr(Settings().reconstruction, "mode", None)
    mode = "" if default_mode is None else f" (reconstruction mode `{default_mode}`)"
    rep.add(f"""
## 4. Figures 5.8 and 5.9 — processing time (section 5.3.6)

Measured on this machine: {host['cpu']}, {host['cores']} cores (the thesis: {THESIS['cpu']},
{THESIS['cores']} cores). Load average when the report started: {fmt(load[0], 2)},
{fmt(load[1], 2)}, {fmt(load[2], 2)} (1, 5, 15 min) on {host['cores']} cores{
    '; other work was running, so these times are noisy' if load[0] > 0.5 else ''}.

**Figure 5.8.** {len(total)} frames of the packaged walk ({fig58.n_labelled} markers, labelled
in frame 0) seen by {len(fig58.detect)} cameras side by side, delivered at {fmt(rate, 0)} Hz as
a live capture does, through `Core.run` with the default settings{mode}; the stage times are
the pipeline's own clocks (`StageTimes`), taken frame by frame; "grab", the wait for the next
frame, is left out. {fmt(100 * fig58.reconstructed, 1)} % of the labelled markers' frames were
reconstructed; the run ended with {fig58.n_names} marker names. At
{fmt(rate, 0)} Hz a frame has {fmt(ms * budget, 0)} ms; {int((total > budget).sum())} frames
took longer. Load average when these runs started: {fmt(timing_load[0], 2)} (1 min).
""")
    rep.add(table(["stage, ms per frame", "median", "95th percentile", "max", "% of total"],
                  rows))

    def draw58(plt: object) -> None:
        fig, ax = plt.subplots(figsize=(8, 4))
        frames = np.arange(len(total))
        parts = [detect, fig58.track, fig58.reconstruct, fig58.write]
        ax.stackplot(frames, *(ms * p for p in parts),
                     labels=["detection", "tracking", "reconstruction", "output"])
        ax.plot(frames, ms * total, "k-", lw=0.6, label="total")
        ax.set_xlabel("frame")
        ax.set_ylabel("ms")
        ax.set_xlim(0, len(total) - 1)
        ax.legend(loc="upper right", fontsize=8)
        ax.set_title("Per-stage processing time per frame (cf. thesis figure 5.8)")

    rep.figure("fig5_8_stage_time.png", draw58, "Figure 5.8 — per-stage time per frame, stacked")

    counts = sorted(scaling)
    rows = []
    for n in counts:
        run = scaling[n]
        q1, q3 = np.percentile(run.detected, [25, 75])
        rows.append([str(n), fmt(ms * run.detected.mean()), fmt(ms * np.median(run.detected)),
                     fmt(ms * (q3 - q1)), fmt(ms * run.detect.mean()),
                     fmt(100 * run.reconstructed, 1), str(run.n_names)])
    rep.add(f"""
**Figure 5.9.** {THESIS['fig5_9_markers']} static markers, {', '.join(map(str, counts))}
cameras around them (one thread per camera, as in the original), {len(scaling[counts[0]].track)}
frames each at {fmt(rate, 0)} Hz, default settings. "Rig" is the wall time from a frame's release
until every camera has its POIs; "per camera" is each camera thread's own detection time;
"% reconstructed" counts the labelled markers' frames.
""")
    rep.add(table(["cameras", "rig: mean ms", "rig: median ms", "rig: IQR ms",
                   "per camera: mean ms", "% reconstructed", "names at the end"], rows))

    def draw59(plt: object) -> None:
        fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=False)
        _box(plt, axes[0], [ms * scaling[n].detected for n in counts], [str(n) for n in counts])
        axes[0].set_title("rig: frame released → all cameras' POIs")
        _box(plt, axes[1], [ms * scaling[n].detect.ravel() for n in counts],
             [str(n) for n in counts])
        axes[1].set_title("per camera thread: detection")
        for ax in axes:
            ax.set_xlabel("cameras")
            ax.set_ylabel("ms (log scale)")
            ax.set_yscale("log")
        fig.suptitle("POI detection time against the number of cameras (cf. thesis figure 5.9);"
                     " boxes: quartiles, whiskers: 5-95 %, squares: means", fontsize=9)

    rep.figure("fig5_9_cameras.png", draw59, "Figure 5.9 — detection time against cameras")
    rep.summary.append(SummaryRow("Figure 5.8", "largest per-frame total (ms)",
                                  ms * THESIS["fig5_8_peak_s"], default=ms * float(total.max())))
    rep.summary.append(SummaryRow("Figure 5.8", "detection's share of the total (%)",
                                  float("nan"), default=100 * share, digits=1))
    upto = [n for n in counts if n <= 4]
    if len(upto) >= 2:
        lo, hi = upto[0], upto[-1]
        step = (scaling[hi].detected.mean() - scaling[lo].detected.mean()) / (hi - lo)
        rep.summary.append(SummaryRow(
            "Figure 5.9", f"mean rig detection time added per camera, {lo}→{hi} cameras (ms)",
            ms * THESIS["fig5_9_step_s"], default=ms * float(step)))


def write_report(rep: Report, host: dict[str, object], args_line: str, seconds: float,
                 summary_path: Path | None) -> None:
    summary = summary_markdown(rep, host, args_line)
    head = f"""
# Thesis chapter 5, again

The experiments of the thesis's chapter 5, on rendered scenes whose truth is known,
run through this project's pipeline by `benchmarks/thesis_chapter5.py`. Thesis values are
quoted from its tables and text; "ratio" is ours / thesis. Where a row's experiment is
a different physical scene (the thesis filmed real objects), the ratio says how alike the
answers are, not which is better.

Generated {datetime.datetime.now().isoformat(timespec='seconds')} by `{args_line}` in
{fmt(seconds, 0)} s.

| | thesis (table 5.1, quoted) | this run |
|---|---|---|
| processor | {THESIS['cpu']} | {host['cpu']} |
| cores | {THESIS['cores']} | {host['cores']} |
| load average at start (1, 5, 15 min) | | {', '.join(fmt(v, 2) for v in host['load'])} |
| software | | Python {host['python']}, NumPy {host['numpy']}, OpenCV {host['opencv']}, \
{host['os']} |

The detection settings of table 5.2 (quoted: threshold 230, areas 0.005 %–0.400 % of the
image) are this project's `thesis` preset: threshold {preset('thesis').detection.threshold},
areas {preset('thesis').detection.min_area_pct} %–{preset('thesis').detection.max_area_pct} %,
binary centroid. "Default settings" are `Settings()`: threshold
{Settings().detection.threshold}, weighted centroid.
"""
    text = head.strip() + "\n\n" + summary + "\n" + "\n".join(rep.sections)
    (rep.out / "report.md").write_text(text)
    if summary_path is not None:
        summary_path.parent.mkdir(parents=True, exist_ok=True)
        summary_path.write_text(
            "# Thesis chapter 5, again: summary\n\n"
            f"Written by `{args_line}`; do not edit by hand. The full report (tables, figures,"
            " scenes) is `report.md` in the `--out` folder.\n\n" + summary)


def summary_markdown(rep: Report, host: dict[str, object], args_line: str) -> str:
    load = host["load"]
    return ("## Summary: the thesis's figures and ours\n\n"
            + table(SUMMARY_HEADER, [r.cells() for r in rep.summary])
            + f"\n\nMachine: {host['cpu']}, {host['cores']} cores, load average "
            f"{fmt(load[0], 2)} at the start (the thesis: {THESIS['cpu']}, "
            f"{THESIS['cores']} cores). \"Thesis settings\" = table 5.2's detection (binary "
            "centroid, threshold 230) and the original's tracker; \"default\" = this "
            "project's defaults. n/a: not measured by one side.\n")


# --------------------------------------------------------------------------------------


def run(out: Path, sizes: Sizes, *, figures: bool = True, summary: Path | None = None,
        args_line: str = "python benchmarks/thesis_chapter5.py",
        log: Callable[[str], None] = print) -> Path:
    """Run every experiment and write ``out/report.md`` (and the figures); its path."""
    start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    host = machine()
    rep = Report(out, figures)
    with tempfile.TemporaryDirectory(prefix="thesis_ch5_") as tmp:
        work = Path(tmp)
        log("1/4 centroid stability (table 5.3)")
        sweep = {peak: centroid_stability(sizes.centroid_frames, replace(V100_STYLE, peak=peak))
                 for peak in PEAK_SWEEP}
        report_centroids(rep, centroid_stability(sizes.centroid_frames), sweep)
        log("2/4 pendulum (tables 5.4, 5.5)")
        report_pendulum(rep, pendulum(sizes.pendulum_periods))
        log("3/4 3D structure (tables 5.6-5.8)")
        report_structure(rep, structure(sizes, work))
        log("4/4 processing time (figures 5.8, 5.9)")
        host["load_timing"] = machine()["load"]
        fig58, scene = stage_timing(sizes.timing_frames, work)
        scaling = camera_scaling(sizes.scaling_cameras, sizes.scaling_frames, work)
        report_timing(rep, fig58, scene, scaling, host)
    write_report(rep, host, args_line, time.perf_counter() - start, summary)
    return out / "report.md"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for report.md and PNGs")
    parser.add_argument("--summary", type=Path, help="also write the summary table here")
    parser.add_argument("--quick", action="store_true", help="a reduced run (smoke test)")
    parser.add_argument("--no-figures", action="store_true", help="tables only")
    args = parser.parse_args(argv)
    line = "python benchmarks/thesis_chapter5.py " + " ".join(
        sys.argv[1:] if argv is None else list(argv))
    path = run(args.out, QUICK if args.quick else Sizes(), figures=not args.no_figures,
               summary=args.summary, args_line=line.strip())
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
