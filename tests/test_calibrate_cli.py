"""``openmocap calibrate`` end to end on small rendered takes, and its bad-input errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import tomli_w

from openmocap.calibration.camera import Calibration, CameraModel
from openmocap.calibration.io import load_calibration, save_calibration
from openmocap.calibration.report import compare_to_truth
from openmocap.cli import main
from openmocap.motion.sources import Motion
from openmocap.reconstruction.triangulation import triangulate_pixels
from openmocap.synthetic.rig import look_at
from openmocap.synthetic.take import load_ground_truth, render_take
from openmocap.synthetic.wand import render_lframe_take, render_wand_take, walking_rig
from openmocap.types import MarkerTable


@pytest.fixture(scope="module")
def takes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 3-camera rig: a 4 s wand take and a 10-frame L-frame take, written as PNGs."""
    root = tmp_path_factory.mktemp("calibrate")
    rig = walking_rig(3, 0)
    return {
        "wand": render_wand_take(root / "wand", rig, 4.0),
        "floor": render_lframe_take(root / "floor", rig, 10),
    }


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str], output: Path) -> str:
    """Run the command, expect exit 2 and no output file, return the one-line error."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("openmocap: error: ") and "\n" not in err
    assert not output.exists() and not output.with_suffix(".png").exists()
    assert not list(output.parent.glob(f".{output.name}*"))  # no temporary left behind
    return err


def _blank(take: Path, camera: str, frames: int, dest: Path) -> Path:
    """A copy of ``take`` where ``camera``'s first ``frames`` images are black."""
    copy = Path(shutil.copytree(take, dest))
    black = np.zeros((480, 640), np.uint8)
    for path in sorted((copy / camera).glob("frame_*.png"))[:frames]:
        cv2.imwrite(str(path), black)
    return copy


def test_wand_and_floor_end_to_end(takes, tmp_path, capsys):
    out = tmp_path / "calibration.toml"
    assert main(["calibrate", str(takes["wand"]), "--floor", str(takes["floor"]), "-o",
                 str(out)]) == 0
    err = capsys.readouterr().err
    assert "RMS reprojection error" in err and "cam2" in err and "floor: L-frame" in err
    calibration = load_calibration(out)
    truth = load_calibration(takes["wand"] / "calibration.toml")
    assert calibration.names == truth.names
    assert calibration.metadata["error"] < 0.15
    # 4 s of wand cover a quarter of each image: millimetres, not the 20 s take's 0.2 mm.
    aligned = compare_to_truth(calibration, truth)
    assert aligned.centre_mm.max() < 10.0 and aligned.scale == pytest.approx(1.0, abs=2e-3)
    on_floor = compare_to_truth(calibration, truth, align=False)
    assert on_floor.centre_mm.max() < 25.0
    assert on_floor.orientation_deg.max() < 0.3
    figure = cv2.imread(str(out.with_suffix(".png")))
    assert figure is not None and figure.shape[1] >= 640


def test_without_floor_z_is_up_and_units_are_mm(takes, tmp_path):
    out = tmp_path / "c.toml"
    assert main(["calibrate", str(takes["wand"]), "-o", str(out), "--quiet",
                 "--frames", "200"]) == 0
    calibration = load_calibration(out)
    truth = load_calibration(takes["wand"] / "calibration.toml")
    assert calibration.units == "mm"
    comparison = compare_to_truth(calibration, truth)
    assert comparison.scale == pytest.approx(1.0, abs=0.002)
    assert np.degrees(np.arccos(comparison.rotation[2, 2])) < 5.0  # level within the mean tilt


def test_known_intrinsics_are_kept(takes, tmp_path):
    out = tmp_path / "c.toml"
    known = takes["wand"] / "calibration.toml"
    assert main(["calibrate", str(takes["wand"]), "--intrinsics", str(known), "-o", str(out),
                 "--quiet", "--frames", "200"]) == 0
    for est, true in zip(load_calibration(out).cameras, load_calibration(known).cameras,
                         strict=True):
        np.testing.assert_allclose(est.K, true.K)
        np.testing.assert_allclose(est.dist, true.dist)


def test_fewer_than_two_cameras_with_the_wand(takes, tmp_path, capsys):
    take = _blank(takes["wand"], "cam1", 60, tmp_path / "a")
    take = _blank(take, "cam2", 60, tmp_path / "b")
    out = tmp_path / "c.toml"
    err = _fails(["calibrate", str(take), "-o", str(out), "--frames", "60", "--quiet"], capsys,
                 out)
    assert "fewer than 2 cameras saw the wand" in err


def test_a_camera_that_never_sees_the_wand_is_named(takes, tmp_path, capsys):
    take = _blank(takes["wand"], "cam2", 60, tmp_path / "a")
    out = tmp_path / "c.toml"
    err = _fails(["calibrate", str(take), "-o", str(out), "--frames", "60", "--quiet"], capsys,
                 out)
    assert "camera cam2: never sees the wand" in err


def test_a_wand_of_another_spacing_is_refused(tmp_path, capsys):
    take = render_wand_take(tmp_path / "odd", walking_rig(2, 0), 1.0,
                            offsets=(0.0, 250.0, 500.0), clutter=False)
    out = tmp_path / "c.toml"
    err = _fails(["calibrate", str(take), "-o", str(out), "--quiet"], capsys, out)
    assert "middle marker sits at 0.4" in err or "middle marker sits at 0.5" in err
    assert "not 0.36" in err


def test_a_wrong_wand_length_shows_on_the_floor(takes, tmp_path, capsys):
    out = tmp_path / "c.toml"
    err = _fails(["calibrate", str(takes["wand"]), "--floor", str(takes["floor"]),
                  "--wand-length", "600", "-o", str(out), "--frames", "200", "--quiet"],
                 capsys, out)
    assert "arms of 4" in err and "--wand-length" in err


def test_an_l_frame_that_is_not_an_l(takes, tmp_path, capsys):
    rig = load_calibration(takes["wand"] / "calibration.toml")
    floor = render_lframe_take(tmp_path / "floor", rig, 5, long_arm=300.0, short_arm=300.0)
    out = tmp_path / "c.toml"
    err = _fails(["calibrate", str(takes["wand"]), "--floor", str(floor), "-o", str(out),
                  "--frames", "200", "--quiet"], capsys, out)
    assert str(floor) in err and "not the L-frame" in err


@pytest.mark.parametrize(
    ("extra", "message"),
    [(["--method", "de"], "--labels"), (["--wand-length", "-5"], "--wand-length"),
     (["--frames", "0"], "--frames")],
)
def test_bad_options(takes, tmp_path, capsys, extra, message):
    out = tmp_path / "c.toml"
    err = _fails(["calibrate", str(takes["wand"]), "-o", str(out), "--quiet", *extra], capsys,
                 out)
    assert message in err


def test_a_missing_take_or_output_folder(tmp_path, capsys):
    out = tmp_path / "c.toml"
    assert "take folder not found" in _fails(["calibrate", str(tmp_path / "none"), "-o",
                                              str(out)], capsys, out)
    assert main(["calibrate", str(tmp_path), "-o", str(tmp_path / "no" / "c.toml")]) == 2


# ---------------------------------------------------------------------------------------------
# The original's method and the chessboard helper


def _two_cameras() -> Calibration:
    K = [[769.0, 0, 319.5], [0, 769.0, 239.5], [0, 0, 1]]
    cameras = []
    for i, (azimuth, aim, roll) in enumerate(((-10.0, -200.0, 0.0), (10.0, 100.0, 2.0))):
        a = np.radians(azimuth)
        centre = np.array([0.0, 0.0, 900.0]) + 3800.0 * np.array([np.cos(a), np.sin(a), 0.25])
        rvec, tvec = look_at(centre, [0.0, 0.0, 900.0 + aim], roll)
        cameras.append(CameraModel(f"cam{i}", (640, 480), K, np.zeros(5), rvec, tvec))
    return Calibration(cameras)


def test_differential_evolution_from_labels(tmp_path):
    grid = np.array([[x, y, z] for x in (-700, 0, 700) for y in (-450, 450) for z in (300, 1500)],
                    dtype=np.float64)
    markers = grid + np.random.default_rng(0).uniform(-120, 120, grid.shape)
    still = Motion(MarkerTable([f"M{i:02d}" for i in range(12)],
                               np.repeat(markers[None], 10, axis=0), 100.0))
    take = render_take(tmp_path / "still", still, calibration=_two_cameras(), clutter=False,
                       occlusion=False)
    out = tmp_path / "de.toml"
    assert main(["calibrate", str(take), "--method", "de", "--labels",
                 str(take / "labels.toml"), "--average", "10", "--translation-range", "2000",
                 "-o", str(out), "--quiet"]) == 0
    calibration = load_calibration(out)
    assert calibration.metadata["scale"] == "arbitrary"
    truth = load_ground_truth(take)
    xyz, _, _ = triangulate_pixels(calibration, truth.pixels[:, 0])
    i, j = np.triu_indices(12, 1)
    ratio = np.linalg.norm(xyz[i] - xyz[j], axis=1) / np.linalg.norm(markers[i] - markers[j],
                                                                      axis=1)
    assert np.abs(ratio / np.median(ratio) - 1).max() < 0.02


def _chessboard_take(folder: Path, K: np.ndarray, dist: np.ndarray, views: int = 16) -> Path:
    """A one-camera take of a 9 x 6 (inner corners) chessboard of 30 mm squares at various
    poses, drawn through ``K`` and ``dist`` with 2 x 2 supersampling."""
    w, h, square = 640, 480, 30.0
    rng = np.random.default_rng(0)
    ys, xs = np.mgrid[0:h * 2, 0:w * 2]
    pixels = np.column_stack([(xs.ravel() - 0.5) / 2, (ys.ravel() - 0.5) / 2])
    ideal = cv2.undistortPoints(pixels.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    (folder / "cam0").mkdir(parents=True)
    for v in range(views):
        rvec = np.array([np.pi, 0.0, 0.0]) + rng.uniform(-0.45, 0.45, 3)
        R = cv2.Rodrigues(rvec)[0]
        t = np.array([-135.0, -90.0, 900.0]) + rng.uniform(-120, 120, 3)
        H = np.column_stack([R[:, 0], R[:, 1], t])  # board (X, Y, 1) -> normalised image
        board = np.linalg.solve(H, np.column_stack([ideal, np.ones(len(ideal))]).T)
        X, Y = board[0] / board[2] / square + 1, board[1] / board[2] / square + 1
        inside = (X >= 0) & (X < 10) & (Y >= 0) & (Y < 7)
        dark = ((np.floor(X) + np.floor(Y)) % 2 == 0) & inside
        image = np.where(dark, 30.0, 220.0).reshape(h * 2, w * 2)
        image = image.reshape(h, 2, w, 2).mean(axis=(1, 3))
        cv2.imwrite(str(folder / "cam0" / f"frame_{v:06d}.png"), image.astype(np.uint8))
    (folder / "take.toml").write_text(tomli_w.dumps({"rate": 10.0, "cameras": ["cam0"]}))
    return folder


def test_chessboard_intrinsics(tmp_path):
    K = np.array([[770.0, 0, 322.0], [0, 770.0, 238.0], [0, 0, 1]])
    dist = np.array([-0.08, 0.01, 0, 0, 0])
    take = _chessboard_take(tmp_path / "board", K, dist)
    out = tmp_path / "intrinsics.toml"
    assert main(["calibrate", str(take), "--method", "chessboard", "--board", "9x6",
                 "--square", "30", "-o", str(out), "--quiet"]) == 0
    camera = load_calibration(out).cameras[0]
    assert camera.K[0, 0] == pytest.approx(770.0, rel=0.005)
    np.testing.assert_allclose(camera.K[:2, 2], [322.0, 238.0], atol=3.0)
    assert camera.dist[0] == pytest.approx(-0.08, abs=0.02)


# ---------------------------------------------------------------------------------------------
# An unusable result: a one-line warning, exit status 3, nothing written without --force


def _unusable(argv: list[str], capsys: pytest.CaptureFixture[str], output: Path) -> str:
    """Run the command, expect exit 3 and no output file, return the one-line warning."""
    assert main(argv) == 3
    err = capsys.readouterr().err
    warning = err.strip().splitlines()[-1]
    assert warning.startswith("openmocap: warning: ") and "not written" in warning
    assert not output.exists() and not output.with_suffix(".png").exists()
    assert not list(output.parent.glob(f".{output.name}*"))
    return err


@pytest.fixture(scope="module")
def facing(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``openmocap render --cameras 2``: the two cameras face each other across the walk,
    where a shared focal length cannot be found from two views; the take's labels."""
    return render_take(tmp_path_factory.mktemp("facing") / "take", n_cameras=2, n_frames=2)


def test_de_that_the_labels_cannot_determine_exits_3(facing, tmp_path, capsys):
    out = tmp_path / "de.toml"
    argv = ["calibrate", str(facing), "--method", "de", "--labels", str(facing / "labels.toml"),
            "-o", str(out)]
    err = _unusable(argv, capsys, out)
    warning = err.strip().splitlines()[-1]
    assert "--force" in warning
    assert any(cause in warning for cause in ("search bound", "behind", "do not determine",
                                              "reproject"))
    assert "wave" not in err  # no wand in this method
    # --force writes it, and the warning and the exit status stay.
    assert main([*argv, "--force", "--quiet"]) == 3
    assert "openmocap: warning: " in capsys.readouterr().err
    load_calibration(out)


def test_wand_with_wrong_intrinsics_exits_3(takes, tmp_path, capsys):
    rig = walking_rig(3, 0)
    for camera in rig.cameras:
        camera.K[:2, :2] *= 1.25  # another lens's focal length, held fixed
    wrong = tmp_path / "intrinsics.toml"
    save_calibration(rig, wrong)
    out = tmp_path / "calibration.toml"
    err = _unusable(["calibrate", str(takes["wand"]), "--intrinsics", str(wrong), "-o", str(out),
                     "--quiet"], capsys, out)
    assert "reprojects by more than" in err and "intrinsics" in err


CALIBRATOR_PLUGIN = '''
import numpy as np

from openmocap.calibration.base import Calibrator
from openmocap.calibration.camera import Calibration, CameraModel
from openmocap.calibration.differential_evolution import DECalibrator, DEParameters

SEEN = []


class TwoViews(Calibrator):
    """A researcher's calibrator: the original's differential evolution, its own settings."""

    def calibrate(self, observations, names, sizes):
        SEEN.append((np.asarray(observations).shape, list(names), list(sizes)))
        return DECalibrator(DEParameters(translation_range=2000.0)).calibrate(
            observations, names, sizes)


class Blind(Calibrator):
    """A calibrator that returns cameras it never looked for: all at the origin, turned."""

    def calibrate(self, observations, names, sizes):
        K = np.array([[800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]])
        return Calibration([CameraModel(n, s, K, np.zeros(5), np.array([0.0, 0.3 * k, 0.0]),
                                        np.array([0.0, 0.0, 3000.0]))
                            for k, (n, s) in enumerate(zip(names, sizes))])
'''


@pytest.fixture(scope="module")
def still(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    """Twelve static markers filmed by two cameras 20 degrees apart, labelled."""
    grid = np.array([[x, y, z] for x in (-700, 0, 700) for y in (-450, 450) for z in (300, 1500)],
                    dtype=np.float64)
    markers = grid + np.random.default_rng(0).uniform(-120, 120, grid.shape)
    motion = Motion(MarkerTable([f"M{i:02d}" for i in range(12)],
                                np.repeat(markers[None], 10, axis=0), 100.0))
    take = render_take(tmp_path_factory.mktemp("still") / "still", motion,
                       calibration=_two_cameras(), clutter=False, occlusion=False)
    return take, markers


def test_a_calibrator_from_outside_the_package(still, tmp_path, capsys):
    take, markers = still
    plugin = tmp_path / "lab" / "my_calibrator.py"
    plugin.parent.mkdir()
    plugin.write_text(CALIBRATOR_PLUGIN)
    out = tmp_path / "mine.toml"
    assert main(["calibrate", str(take), "--method", f"{plugin}:TwoViews", "--labels",
                 str(take / "labels.toml"), "--average", "10", "-o", str(out)]) == 0
    assert f"calibration ({plugin}:TwoViews): RMS reprojection error" in capsys.readouterr().err
    calibration = load_calibration(out)
    xyz, _, _ = triangulate_pixels(calibration, load_ground_truth(take).pixels[:, 0])
    i, j = np.triu_indices(12, 1)
    ratio = np.linalg.norm(xyz[i] - xyz[j], axis=1) / np.linalg.norm(markers[i] - markers[j],
                                                                      axis=1)
    assert np.abs(ratio / np.median(ratio) - 1).max() < 0.02
    # A calibrator's result that does not fit what the cameras saw is not written.
    bad = tmp_path / "blind.toml"
    err = _unusable(["calibrate", str(take), "--method", f"{plugin}:Blind", "--labels",
                     str(take / "labels.toml"), "-o", str(bad)], capsys, bad)
    assert "reproject" in err.strip().splitlines()[-1] or "behind" in err


def test_a_calibrator_plugin_needs_labels_and_a_real_class(still, tmp_path, capsys):
    take, _ = still
    out = tmp_path / "x.toml"
    assert main(["calibrate", str(take), "--method", "nonesuch.cal:Mine", "--labels",
                 str(take / "labels.toml"), "-o", str(out)]) == 2
    assert "--method" in capsys.readouterr().err
    plugin = tmp_path / "cal.py"
    plugin.write_text(CALIBRATOR_PLUGIN)
    assert main(["calibrate", str(take), "--method", f"{plugin}:TwoViews", "-o",
                 str(out)]) == 2
    assert "--labels" in capsys.readouterr().err and not out.exists()
