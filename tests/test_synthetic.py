"""The synthetic rig: renderer, rig, occlusion, rendered takes and live synthetic cameras."""

from __future__ import annotations

import time
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from openmocap.calibration.io import load_calibration
from openmocap.cameras.synthetic import SyntheticCamera, synthetic_rig_cameras
from openmocap.errors import InputError
from openmocap.motion import Motion, default_motion, load_motion, resample
from openmocap.synthetic.occlusion import (
    hidden_by_capsules,
    hidden_by_cylinder,
    point_segment_distance,
    segment_distance,
)
from openmocap.synthetic.render import (
    Clutter,
    RenderStyle,
    disk_coverage,
    isolated_markers_scene,
    render_markers,
)
from openmocap.synthetic.rig import make_rig
from openmocap.synthetic.take import load_ground_truth, render_take
from openmocap.types import MarkerTable

QUIET = RenderStyle(noise_sigma=0.0)


def centroids(image: np.ndarray, xy: np.ndarray, radius: np.ndarray, floor: float,
              reach: float = 1.5) -> np.ndarray:
    """Intensity-weighted centroids of ``image - floor`` within ``radius + reach`` of each
    true position."""
    out = np.empty((len(xy), 2))
    for k, ((x, y), r) in enumerate(zip(xy, radius, strict=True)):
        half = int(np.ceil(r + reach))
        c0, r0 = int(round(x)) - half, int(round(y)) - half
        patch = image[r0 : r0 + 2 * half + 1, c0 : c0 + 2 * half + 1].astype(float)
        rows, cols = np.mgrid[r0 : r0 + patch.shape[0], c0 : c0 + patch.shape[1]]
        near = np.hypot(cols - x, rows - y) <= r + reach
        w = np.clip(patch - floor, 0, None) * near
        out[k] = [(w * cols).sum() / w.sum(), (w * rows).sum() / w.sum()]
    return out


def test_disk_coverage_is_exact() -> None:
    rng = np.random.default_rng(3)
    sub = (np.arange(200) + 0.5) / 200 - 0.5
    sx, sy = np.meshgrid(sub, sub)
    for r in (0.4, 1.3, 2.7, 6.0):
        centre = rng.uniform(-0.5, 0.5, 2)
        rows, cols = np.mgrid[-8:9, -8:9]
        cover = disk_coverage(cols - centre[0], rows - centre[1], r)
        assert cover.sum() == pytest.approx(np.pi * r * r, rel=1e-12)
        for i, j in rng.integers(0, 17, size=(12, 2)):
            dx, dy = cols[i, j] - centre[0] + sx, rows[i, j] - centre[1] + sy
            assert cover[i, j] == pytest.approx(np.mean(dx**2 + dy**2 <= r * r), abs=2e-3)


def test_isolated_markers_centroids_are_unbiased() -> None:
    rng = np.random.default_rng(7)
    image, xy, radius = isolated_markers_scene(rng, style=QUIET)
    assert image.dtype == np.uint8 and image.shape == (480, 640)
    errors = np.linalg.norm(centroids(image, xy, radius, QUIET.background, 5.0) - xy, axis=1)
    assert np.median(errors) < 0.01 and errors.max() < 0.03
    # With sensor noise and a threshold above the halo, as a detector sees it.
    image, xy, radius = isolated_markers_scene(rng)
    errors = np.linalg.norm(centroids(image, xy, radius, 60.0) - xy, axis=1)
    assert np.median(errors) < 0.05 and np.percentile(errors, 95) < 0.1


def test_render_levels_and_halo() -> None:
    rng = np.random.default_rng(0)
    style = RenderStyle()
    image = render_markers((640, 480), np.array([[100.0, 100.0]]), np.array([5.0]), rng, style)
    assert image[100, 100] == pytest.approx(style.background + style.peak * 1.06, abs=8)
    far = np.delete(image.ravel(), np.s_[90 * 640 : 111 * 640])
    assert abs(far.mean() - style.background) < 0.1 and abs(far.std() - style.noise_sigma) < 0.1
    quiet = render_markers((640, 480), np.array([[100.0, 100.0]]), np.array([5.0]), rng, QUIET)
    # The faint halo: 12 DN at the edge, a Gaussian of sd 1.2 px outside it.
    halo = quiet[100, 106:110].astype(float) - QUIET.background
    np.testing.assert_allclose(halo, 12 * np.exp(-0.5 * (np.arange(1, 5) / 1.2) ** 2), atol=0.5)
    empty = render_markers((64, 48), np.empty((0, 2)), np.empty(0), rng, QUIET)
    assert empty.shape == (48, 64) and (empty == QUIET.background).all()
    # Overlapping markers add up; markers off the edge are clipped, not wrapped.
    two = render_markers((64, 48), np.array([[10.0, 10], [10.0, 10], [63.4, 2]]),
                         np.array([3.0, 3.0, 4.0]), rng, QUIET)
    assert two[10, 10] == 255 and two[2, 0] == QUIET.background and two[2, 63] > 100


def test_clutter() -> None:
    avoid = np.column_stack([np.linspace(100, 500, 400), np.linspace(100, 380, 400)])
    clutter = Clutter.random((640, 480), seed=5, avoid=avoid)
    image = render_markers((640, 480), np.empty((0, 2)), np.empty(0),
                           np.random.default_rng(0), QUIET, clutter)
    n, labels, stats, _ = cv2.connectedComponentsWithStats((image > 80).astype(np.uint8), 8)
    areas = sorted(stats[1:, cv2.CC_STAT_AREA])
    assert areas[-1] > 1536  # the reflection: more than the default detector's largest blob
    assert (image == 255).sum() > 1536
    assert areas[:4] == [1, 1, 1, 1]  # hot pixels
    assert any(10 <= a <= 40 for a in areas)  # the marker-sized glint
    assert n - 1 == 6
    rows, cols = np.nonzero(clutter.mask)
    gaps = np.hypot(cols[:, None] - avoid[None, :, 0], rows[:, None] - avoid[None, :, 1])
    assert gaps.min() > 5
    again = Clutter.random((640, 480), seed=5, avoid=avoid)
    np.testing.assert_array_equal(again.index, clutter.index)


def test_rig_sees_every_marker_with_margin() -> None:
    motion = default_motion()
    calibration = make_rig(5, motion.xyz, seed=2)
    assert calibration.names == [f"cam{i}" for i in range(5)] and calibration.units == "mm"
    points = motion.xyz.reshape(-1, 3)
    centre = (points.min(axis=0) + points.max(axis=0)) / 2
    for cam in calibration.cameras:
        assert cam.size == (640, 480)
        assert cam.K[0, 0] == cam.K[1, 1] and abs(cam.K[0, 0] - 769) < 10
        assert abs(cam.K[0, 2] - 319.5) <= 4 and abs(cam.K[1, 2] - 239.5) <= 4
        assert -0.1 <= cam.dist[0] <= -0.05 and 0 <= cam.dist[1] <= 0.02
        assert abs(cam.center[2] - 2300) <= 100
        assert (cam.depth(points) > 1000).all()
        assert cam.in_image(cam.project(points), margin=16).all()
        # Looking at the motion: its centre projects near the principal point.
        assert np.linalg.norm(cam.project(centre[None])[0] - cam.K[:2, 2]) < 40
    azimuths = sorted(np.degrees(np.arctan2(*(c.center[:2] - centre[:2])[::-1])) % 360
                      for c in calibration.cameras)
    spacing = np.diff(azimuths + [azimuths[0] + 360])
    assert (spacing > 72 - 25).all() and (spacing < 72 + 25).all()
    with pytest.raises(ValueError):
        make_rig(0, motion.xyz)


def test_segment_distances() -> None:
    rng = np.random.default_rng(0)
    u = np.linspace(0, 1, 401)
    for _ in range(50):
        p0, p1, q0, q1 = rng.normal(size=(4, 3))
        brute = np.linalg.norm((p0 + u[:, None] * (p1 - p0))[:, None]
                               - (q0 + u[:, None] * (q1 - q0))[None], axis=-1).min()
        d = segment_distance(p0, p1, q0, q1)
        assert d <= brute + 1e-12 and brute - d < 1e-2
        assert segment_distance(p0, p0, q0, q1) == pytest.approx(point_segment_distance(p0, q0, q1))
    # Parallel segments.
    assert segment_distance(np.zeros(3), np.array([1.0, 0, 0]), np.array([0.5, 1, 0]),
                            np.array([3.0, 1, 0])) == pytest.approx(1.0)


def test_capsule_occlusion() -> None:
    camera = np.array([0.0, -3000.0, 1000.0])
    # A bone from (-200, 0, 1000) to (200, 0, 1000); markers behind it, beside it, in front.
    markers = np.array([[[-200.0, 0, 1000], [200.0, 0, 1000], [0.0, 300, 1000],
                         [600.0, 300, 1000], [0.0, -300, 1000], [0.0, 40, 1000]]])
    bones = np.array([[0, 1]])
    hidden = hidden_by_capsules(camera, markers, bones, radius=60.0)
    # Its own bone never hides a marker, nor one that contains it.
    assert hidden[0].tolist() == [False, False, True, False, False, False]
    assert not hidden_by_capsules(camera, markers, np.zeros((0, 2), int)).any()


def test_cylinder_occlusion() -> None:
    ring = np.array([[np.cos(a) * 150, np.sin(a) * 150, z]
                     for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)
                     for z in (200.0, 1000.0)])
    top = np.array([[0.0, 0.0, 1700.0], [100.0, 100.0, 1690.0]])
    markers = np.vstack([ring, top])[None]
    camera = np.array([4000.0, 0.0, 1200.0])
    hidden = hidden_by_cylinder(camera, markers)[0]
    facing = ring[:, 0] > 1.0
    assert not hidden[:24][facing].any() and hidden[:24][ring[:, 0] < -40].all()
    assert not hidden[24:].any()  # the top markers are visible over the top
    with_gap = markers.copy()
    with_gap[0, 0] = np.nan
    assert not hidden_by_cylinder(camera, with_gap)[0, 0]


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return render_take(tmp_path_factory.mktemp("synthetic") / "walk", n_cameras=3, n_frames=10,
                       seed=4)


def test_take_layout(take: Path) -> None:
    meta = tomllib.loads((take / "take.toml").read_text())
    assert meta == {"rate": 100.0, "cameras": ["cam0", "cam1", "cam2"]}
    calibration = load_calibration(take / "calibration.toml")
    assert calibration.names == meta["cameras"] and calibration.units == "mm"
    for name in meta["cameras"]:
        frames = sorted((take / name).iterdir())
        assert [f.name for f in frames] == [f"frame_{i:06d}.png" for i in range(10)]
        image = cv2.imread(str(frames[3]), cv2.IMREAD_UNCHANGED)
        assert image.dtype == np.uint8 and image.shape == (480, 640)
    assert not [p for p in take.parent.iterdir() if p.name.startswith(".")]
    truth = load_ground_truth(take)
    n_markers = len(truth.names)
    assert truth.cameras == meta["cameras"] and truth.rate == 100.0
    assert truth.xyz.shape == (10, n_markers, 3)
    assert truth.pixels.shape == (3, 10, n_markers, 2)
    assert truth.visible.shape == truth.radius.shape == truth.drawn.shape == (3, 10, n_markers)
    assert truth.visible.mean() > 0.5 and (truth.visible <= truth.drawn).all()
    for k, cam in enumerate(calibration.cameras):
        projected = cv2.projectPoints(truth.xyz.reshape(-1, 3), cam.rvec, cam.tvec, cam.K,
                                      cam.dist)[0].reshape(10, n_markers, 2)
        np.testing.assert_allclose(truth.pixels[k], projected, atol=1e-6)
    labels = tomllib.loads((take / "labels.toml").read_text())
    assert sorted(labels) == meta["cameras"]
    for k, name in enumerate(meta["cameras"]):
        expected = {truth.names[m]: truth.pixels[k, 0, m].tolist()
                    for m in np.flatnonzero(truth.visible[k, 0])}
        assert sorted(labels[name]) == sorted(expected)
        for marker, xy in expected.items():
            np.testing.assert_allclose(labels[name][marker], xy, atol=1e-9)


def test_rendered_centroids_match_the_projections(take: Path) -> None:
    truth = load_ground_truth(take)
    errors = []
    for k, cam in enumerate(truth.cameras):
        for frame in (0, 9):
            image = cv2.imread(str(take / cam / f"frame_{frame:06d}.png"), cv2.IMREAD_GRAYSCALE)
            seen = truth.visible[k, frame]
            xy = truth.pixels[k, frame, seen]
            errors.append(np.linalg.norm(
                centroids(image, xy, truth.radius[k, frame, seen], 40.0) - xy, axis=1))
            hidden = truth.pixels[k, frame, ~truth.drawn[k, frame]]
            assert all(image[int(round(y)), int(round(x))] < 40 for x, y in hidden
                       if 0 <= x < 639 and 0 <= y < 479)
    errors = np.concatenate(errors)
    assert np.median(errors) < 0.06 and np.percentile(errors, 95) < 0.2


def test_bvh_take_has_some_occlusion(take: Path) -> None:
    truth = load_ground_truth(take)
    assert len(truth.bones) == len(truth.names) - 1
    hidden = truth.hidden
    assert 0.02 < hidden.mean() < 0.35
    assert hidden.any(axis=(1, 2)).sum() >= 2  # in more than one camera
    assert (~hidden).all(axis=(0, 1)).sum() >= len(truth.names) // 3  # most markers never hidden
    assert not (truth.drawn & hidden).any()


def test_marker_names_that_need_quoting(tmp_path: Path) -> None:
    motion = resample(default_motion(), 100.0).frames(0, 3)
    names = [f"{n}.x" if i % 3 == 0 else f"{n} y" if i % 3 == 1 else f"{n}:\"z\""
             for i, n in enumerate(motion.names)]
    odd = MarkerTable(names, motion.xyz, motion.rate)
    take = render_take(tmp_path / "odd", motion=odd, n_cameras=2, clutter=False)
    labels = tomllib.loads((take / "labels.toml").read_text())
    found = set(labels["cam0"]) | set(labels["cam1"])
    assert found and found <= set(names)
    assert {n for n in found if " " in n or "." in n or ":" in n} == found


def test_c3d_take_uses_the_body_cylinder(fixtures: Path, tmp_path: Path) -> None:
    path = fixtures / "opensim" / "test_walking.c3d"
    take = render_take(tmp_path / "c3d", motion=path, n_cameras=4, n_frames=3, clutter=False)
    truth = load_ground_truth(take)
    assert truth.names == load_motion(path).names
    assert truth.bones.shape == (0, 2)
    assert 0.1 < truth.hidden.mean() < 0.7
    assert truth.visible.any(axis=(0, 1)).mean() > 0.5


def test_bad_input_leaves_nothing(tmp_path: Path) -> None:
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT a\n{\nOFFSET 0 0\n")
    with pytest.raises(InputError, match="bad.bvh: line 4"):
        render_take(tmp_path / "t1", motion=bad)
    with pytest.raises(InputError, match="not found"):
        render_take(tmp_path / "t2", motion=tmp_path / "none.c3d")
    with pytest.raises(InputError, match="n_cameras"):
        render_take(tmp_path / "t3", n_cameras=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.bvh"]
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    with pytest.raises(InputError, match="not empty"):
        render_take(tmp_path / "full", n_frames=1)


def test_failed_render_removes_its_temporary_folder(tmp_path: Path) -> None:
    def stop(done: int, total: int) -> None:
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        render_take(tmp_path / "take", n_cameras=1, n_frames=4, progress=stop)
    assert list(tmp_path.iterdir()) == []


def test_overwrite_replaces_a_take(tmp_path: Path) -> None:
    first = render_take(tmp_path / "take", n_cameras=1, n_frames=2)
    calls: list[tuple[int, int]] = []
    render_take(first, n_cameras=2, n_frames=3, overwrite=True,
                progress=lambda d, t: calls.append((d, t)))
    assert calls == [(1, 3), (2, 3), (3, 3)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["take"]
    assert len(list((first / "cam1").iterdir())) == 3


def test_synthetic_cameras_render_the_take_views() -> None:
    cameras, calibration = synthetic_rig_cameras(2, n_frames=5, realtime=False, loop=False,
                                                 style=QUIET, clutter=False)
    assert [c.name for c in cameras] == calibration.names
    frames = []
    with cameras[0] as camera:
        while (frame := camera.grab()) is not None:
            frames.append(frame)
    assert [f.index for f in frames] == list(range(5)) and len(cameras[0]) == 5
    assert frames[3].timestamp == pytest.approx(0.03) and frames[3].camera == "cam0"
    assert frames[0].image.shape == (480, 640) and frames[0].image.dtype == np.uint8
    scene = cameras[0].scene
    seen = scene.views.visible[0, 2]
    xy = scene.views.pixels[0, 2, seen]
    found = centroids(frames[2].image, xy, scene.views.radius[0, 2, seen], QUIET.background)
    assert np.median(np.linalg.norm(found - xy, axis=1)) < 0.03


def test_a_looping_camera_starts_again() -> None:
    model = make_rig(1, default_motion().xyz).cameras[0]
    camera = SyntheticCamera(model, rate=50.0, realtime=False, n_frames=4, style=QUIET,
                             loop_mode="wrap")
    images = [camera.grab() for _ in range(6)]
    assert [f.index for f in images] == list(range(6))
    np.testing.assert_array_equal(images[4].image, images[0].image)
    assert not np.array_equal(images[1].image, images[0].image)
    with pytest.raises(TypeError):
        len(camera)
    assert isinstance(camera.scene.motion, Motion) and camera.scene.motion.rate == 50.0


def test_a_live_camera_starts_filming_when_first_grabbed_not_when_opened() -> None:
    # Opening a live synthetic camera takes a while (its frames' marker light): a rig opened
    # camera by camera must still film in step, so none may count the time before its
    # first grab as frames already due.
    first, second = synthetic_rig_cameras(2, realtime=True, n_frames=40)[0]
    first.open()
    time.sleep(0.3)  # the second camera's opening
    second.open()
    for camera in (first, second):
        start = time.perf_counter()
        frames = [camera.grab() for _ in range(6)]
        elapsed = time.perf_counter() - start
        assert [f.index for f in frames] == list(range(6))
        assert elapsed >= 5 / camera.rate - 0.005  # paced from its first frame, no burst
        camera.close()
